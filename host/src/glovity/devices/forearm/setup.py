"""First-time setup of one XL330 servo: find it at any baud, give it its id and the bus baud.

A new XL330-M288-T answers as id 1 at 57 600 bps (Baud Rate code 1); the
forearm driver (bus.py) wants ids 1..4 at 1 Mbps (or up to 4 Mbps). With ONE
servo on the bus, `ServoSetup.setup(target_id, target_baud)`:

1. scans the seven XL330 bauds (devices.md 2.3: codes 0..6 = 9600, 57600,
   115200, 1 M, 2 M, 3 M, 4 M) with a broadcast ping, or with unicast pings of
   `scan_ids` (faster when the ids are known: about 34 ms per id that does not
   answer, the SDK's reply timeout, against about 0.8 s per baud for a
   broadcast ping, 4.4 s at 9600, because the SDK's broadcastPing always waits
   for 252 possible replies);
2. refuses zero servos, more than one servo, or a model other than 1200;
3. Torque Enable (64) = 0, then ID (7), then Baud Rate (8): both are EEPROM
   items, writable only with torque off; the id first because after the Baud
   Rate write the servo answers only at the new baud;
4. re-opens the port at the new baud and verifies with a ping of the new id
   and a read-back of the ID and Baud Rate registers.

Which id the status packet of an ID write carries (old or new) is UNCONFIRMED
for XL330 firmware; dynamixel-sdk discards a status whose id differs from the
request's and reports a timeout, so a failed ID-write reply is followed by a
ping of the new id, which decides.

No printing here: results are returned (`ScanResult`, `SetupResult`) and
problems raised as DeviceError / DeviceNotFound naming port, id, baud and fix.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from collections.abc import Iterable, Sequence

from glovity.devices.forearm import protocol2 as p2
from glovity.devices.forearm import xl330
from glovity.errors import ConfigError, DeviceError, DeviceNotFound

log = logging.getLogger(__name__)

SCAN_BAUDS: tuple[int, ...] = tuple(xl330.BAUD_CODES[c] for c in sorted(xl330.BAUD_CODES))  # code 0..6
FACTORY_ID = 1
FACTORY_BAUD = 57_600
MODEL_NAMES = {xl330.MODEL_NUMBER: "XL330-M288"}
VERIFY_ATTEMPTS = 3
VERIFY_RETRY_S = 0.05


@dataclass(frozen=True)
class FoundServo:
    servo_id: int
    model_number: int
    firmware_version: int | None
    baud: int

    @property
    def model_name(self) -> str:
        return MODEL_NAMES.get(self.model_number, f"model {self.model_number}")

    def as_dict(self) -> dict:
        return {
            "id": self.servo_id,
            "model": self.model_number,
            "model_name": self.model_name,
            "firmware": self.firmware_version,
            "baud": self.baud,
            "baud_code": xl330.BAUD_TO_CODE.get(self.baud),
        }


@dataclass
class ScanResult:
    port: str
    bauds: tuple[int, ...]
    scan_ids: tuple[int, ...] | None  # None: broadcast ping
    servos: list[FoundServo]
    duration_s: float
    warnings: list[str] = field(default_factory=list)

    def how(self) -> str:
        if self.scan_ids is None:
            return "a broadcast ping"
        return f"pings of ids {describe_ids(self.scan_ids)}"


@dataclass
class SetupResult:
    port: str
    found: FoundServo
    target_id: int
    target_baud: int
    dry_run: bool
    steps: list[str]  # what was (or, on a dry run, would be) done, in order
    written: list[tuple[int, int, int]] = field(default_factory=list)  # (id, address, value) writes sent
    verified: FoundServo | None = None
    scan: ScanResult | None = None

    @property
    def changed(self) -> bool:
        return bool(self.written) and not self.dry_run

    def as_dict(self) -> dict:
        return {
            "port": self.port,
            "found": self.found.as_dict(),
            "target_id": self.target_id,
            "target_baud": self.target_baud,
            "dry_run": self.dry_run,
            "steps": self.steps,
            "written": [{"id": i, "address": a, "value": v} for i, a, v in self.written],
            "verified": None if self.verified is None else self.verified.as_dict(),
        }


def describe_ids(ids: Sequence[int]) -> str:
    ids = sorted(set(ids))
    if len(ids) > 2 and ids == list(range(ids[0], ids[-1] + 1)):
        return f"{ids[0]}..{ids[-1]}"
    return ", ".join(str(i) for i in ids)


def _and_list(parts: list[str]) -> str:
    return parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " and " + parts[-1]


def describe_servos(servos: Iterable[FoundServo]) -> str:
    """'servos 1 and 2 at 57600 bps', 'servo 1 at 57600 bps and servo 3 at 1000000 bps'."""
    by_baud: dict[int, list[int]] = {}
    for s in servos:
        by_baud.setdefault(s.baud, []).append(s.servo_id)
    parts = []
    for baud, ids in by_baud.items():
        ids = sorted(ids)
        noun = "servo" if len(ids) == 1 else "servos"
        parts.append(f"{noun} {_and_list([str(i) for i in ids])} at {baud} bps")
    return _and_list(parts)


def validate_target(target_id: int, target_baud: int) -> None:
    if not 0 <= target_id <= p2.MAX_ID:
        raise ConfigError(f"id: {target_id} is not a servo id (0..{p2.MAX_ID}; the forearm uses 1..4)")
    if target_baud not in xl330.BAUD_TO_CODE:
        raise ConfigError(
            f"baud: {target_baud} is not an XL330 baud rate (valid: {', '.join(str(b) for b in SCAN_BAUDS)})"
        )


class ServoSetup:
    """Scan the bus and re-address one servo. No I/O until connect(); use as a context manager.

    `scan_ids=None` scans with a broadcast ping (finds any id); a list pings those ids only.
    `bauds` are the bauds scanned (default all seven XL330 bauds).
    """

    def __init__(
        self,
        port: str | None = None,
        scan_ids: Sequence[int] | None = None,
        bauds: Sequence[int] = SCAN_BAUDS,
        rx_timeout_floor_ms: float | None = None,
    ) -> None:
        self.port = port
        self.scan_ids = None if scan_ids is None else tuple(sorted(set(int(i) for i in scan_ids)))
        if self.scan_ids is not None and (not self.scan_ids or not all(0 <= i <= p2.MAX_ID for i in self.scan_ids)):
            raise ConfigError(f"scan_ids: need ids in 0..{p2.MAX_ID}, got {scan_ids}")
        bad = [b for b in bauds if b not in xl330.BAUD_TO_CODE]
        if bad or not bauds:
            raise ConfigError(f"bauds: {bad or 'none'} not XL330 baud rates (valid: {', '.join(map(str, SCAN_BAUDS))})")
        self.bauds = tuple(bauds)
        self.rx_timeout_floor_ms = rx_timeout_floor_ms
        self._sdk = None
        self._ph = None
        self._pk = None
        self._baud: int | None = None

    # -- lifecycle ----------------------------------------------------------
    def connect(self) -> ServoSetup:
        if self._ph is not None:
            return self
        import dynamixel_sdk as sdk

        from glovity.devices.forearm.bus import open_port_handler

        self._sdk = sdk
        self.port, ph = open_port_handler(sdk, self.port, self.rx_timeout_floor_ms, "servo setup")
        self._ph, self._pk = ph, sdk.PacketHandler(2.0)
        self._baud = ph.getBaudRate()
        return self

    def close(self) -> None:
        if self._ph is not None:
            try:
                self._ph.closePort()
            except Exception:  # pragma: no cover - best effort
                pass
            self._ph = None

    def __enter__(self) -> ServoSetup:
        return self.connect()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- bus helpers ----------------------------------------------------------
    def _require(self) -> None:
        if self._ph is None:
            raise DeviceError("servo setup: not connected; call connect() first")

    def _set_baud(self, baud: int) -> None:
        if self._baud == baud:
            return
        if not self._ph.setBaudRate(baud):
            raise DeviceError(
                f"servo setup: {self.port} refused baud {baud} (dynamixel-sdk accepts "
                f"{', '.join(map(str, SCAN_BAUDS))} among the XL330 bauds)"
            )
        self._baud = baud

    def _firmware(self, sid: int) -> int | None:
        value, res, err = self._pk.read1ByteTxRx(self._ph, sid, 6)  # Firmware Version
        return value if res == self._sdk.COMM_SUCCESS and not err & 0x7F else None

    def _ping(self, sid: int) -> FoundServo | None:
        model, res, _err = self._pk.ping(self._ph, sid)
        if res != self._sdk.COMM_SUCCESS:
            return None
        return FoundServo(sid, model, self._firmware(sid), self._baud)

    def _scan_baud(self, baud: int, warnings: list[str]) -> list[FoundServo]:
        self._set_baud(baud)
        if self.scan_ids is not None:
            return [f for f in (self._ping(sid) for sid in self.scan_ids) if f is not None]
        data, res = self._pk.broadcastPing(self._ph)
        if res not in (self._sdk.COMM_SUCCESS, self._sdk.COMM_RX_TIMEOUT):
            msg = (
                f"{self.port} at {baud} bps: broadcast ping reply was {self._pk.getTxRxResult(res)} "
                f"(servos seen: {sorted(data) or 'none'}); replies may have collided: two servos with one id?"
            )
            warnings.append(msg)
            log.warning(msg)
        return [FoundServo(sid, int(mf[0]), int(mf[1]), baud) for sid, mf in sorted(data.items())]

    # -- scan -------------------------------------------------------------------
    def scan(self) -> ScanResult:
        """Every servo that answers, at every baud in `bauds`."""
        self._require()
        t0 = time.monotonic()
        warnings: list[str] = []
        found: list[FoundServo] = []
        for baud in self.bauds:
            hits = self._scan_baud(baud, warnings)
            log.debug("%s at %d bps: %s", self.port, baud, [h.servo_id for h in hits])
            found.extend(hits)
        return ScanResult(self.port, self.bauds, self.scan_ids, found, time.monotonic() - t0, warnings)

    def _where(self, scan: ScanResult) -> str:
        return f"{self.port} ({scan.how()} at {', '.join(str(b) for b in scan.bauds)} bps)"

    def find_single(self, scan: ScanResult | None = None) -> tuple[FoundServo, ScanResult]:
        """The one XL330-M288 on the bus, or a DeviceError saying what is wrong and what to do."""
        scan = scan or self.scan()
        if not scan.servos:
            widen = (
                ""
                if scan.scan_ids is None
                else " If the servo may have another id, scan without --scan-ids (broadcast ping, any id)."
            )
            raise DeviceNotFound(
                f"servo setup: no servo answered on {self._where(scan)}. Fix: connect ONE servo to the U2D2 "
                "(3-pin TTL cable, either connector), power it (5 V; its LED flashes once at power-on), check "
                f"that {self.port} is the U2D2, and retry.{widen}"
            )
        if len(scan.servos) > 1:
            raise DeviceError(
                f"servo setup on {self.port}: found {describe_servos(scan.servos)}: connect only the servo "
                "you want to set up (unplug the others from the bus), then retry"
            )
        s = scan.servos[0]
        if s.model_number != xl330.MODEL_NUMBER:
            raise DeviceError(
                f"servo setup on {self.port}: servo {s.servo_id} at {s.baud} bps is {s.model_name}, not an "
                f"XL330-M288 (model number {xl330.MODEL_NUMBER}); this command sets up only the forearm's "
                "XL330-M288-T servos, whose control table it writes. Connect an XL330-M288-T"
            )
        return s, scan

    # -- setup ------------------------------------------------------------------
    def plan(self, found: FoundServo, target_id: int, target_baud: int) -> list[str]:
        validate_target(target_id, target_baud)
        sid, baud = found.servo_id, found.baud
        if sid == target_id and baud == target_baud:
            return [f"servo {sid} at {baud} bps already has id {target_id} and baud {target_baud}: nothing to write"]
        steps = [
            f"open {self.port} at {baud} bps",
            f"write Torque Enable (64) = 0 to servo {sid} (EEPROM items are writable only with torque off)",
        ]
        if sid != target_id:
            steps.append(f"write ID (7) = {target_id} to servo {sid}; it answers as {target_id} from then on")
        if baud != target_baud:
            steps.append(
                f"write Baud Rate (8) = {xl330.BAUD_TO_CODE[target_baud]} ({target_baud} bps) to servo "
                f"{target_id}; it answers only at {target_baud} bps from then on"
            )
            steps.append(f"re-open {self.port} at {target_baud} bps")
        steps.append(f"ping servo {target_id} at {target_baud} bps and read back ID and Baud Rate")
        return steps

    def setup(
        self, target_id: int, target_baud: int = 1_000_000, dry_run: bool = False, scan: ScanResult | None = None
    ) -> SetupResult:
        """Scan, check, and (unless dry_run) write ID then Baud Rate and verify; see the module docstring."""
        validate_target(target_id, target_baud)
        self._require()
        found, scan = self.find_single(scan)
        steps = self.plan(found, target_id, target_baud)
        result = SetupResult(self.port, found, target_id, target_baud, dry_run, steps, scan=scan)
        if dry_run:
            return result
        if found.servo_id == target_id and found.baud == target_baud:
            result.verified = self._verify(target_id, target_baud, found)
            return result
        self._apply(found, target_id, target_baud, result)
        result.verified = self._verify(target_id, target_baud, found)
        return result

    def _write1(
        self, sid: int, address: int, value: int, what: str, result: SetupResult, reply_optional: bool = False
    ) -> bool:
        """One 1-byte write; False if (and only if) reply_optional and no matching status came back."""
        res, err = self._pk.write1ByteTxRx(self._ph, sid, address, value)
        result.written.append((sid, address, value))
        if res != self._sdk.COMM_SUCCESS:
            if reply_optional and res in (self._sdk.COMM_RX_TIMEOUT, self._sdk.COMM_RX_CORRUPT):
                return False
            raise DeviceError(
                f"servo setup on {self.port}: {what} (address {address} = {value}) to servo {sid} at {self._baud} bps "
                f"failed: {self._pk.getTxRxResult(res)}. Check the cable and the 5 V supply, then run "
                "`glovity wrench setup-servo --scan` to see where the servo is now"
            )
        if err & p2.ERR_ALERT:
            log.warning(
                "%s: servo %d reports a hardware error (Alert bit); setup goes on, but reboot or "
                "power-cycle it before use",
                self.port,
                sid,
            )
        if err & 0x7F:
            raise DeviceError(
                f"servo setup on {self.port}: servo {sid} at {self._baud} bps refused {what} (address {address} = "
                f"{value}): {p2.error_text(err & 0x7F)}. Fix: power-cycle the servo (torque comes up off) and retry"
            )
        return True

    def _apply(self, found: FoundServo, target_id: int, target_baud: int, result: SetupResult) -> None:
        sid = found.servo_id
        self._set_baud(found.baud)
        self._write1(sid, xl330.ADDR_TORQUE_ENABLE, 0, "torque off", result)
        if sid != target_id:
            acked = self._write1(sid, xl330.ADDR_ID, target_id, "ID write", result, reply_optional=True)
            if not acked:
                # The status may carry the new id (the SDK drops it as a reply from the wrong servo).
                if self._ping(target_id) is None:
                    raise DeviceError(
                        f"servo setup on {self.port}: the ID write ({sid} -> {target_id}) at {found.baud} bps got no "
                        f"reply and servo {target_id} does not answer a ping. Run `glovity wrench setup-servo --scan` "
                        "to see where the servo is now, then retry"
                    )
                log.info("%s: ID write acknowledged by a ping of the new id %d", self.port, target_id)
            sid = target_id
        if found.baud != target_baud:
            code = xl330.BAUD_TO_CODE[target_baud]
            # The status comes at the old baud; if it is lost, the verification at the new baud decides.
            if not self._write1(sid, xl330.ADDR_BAUD_RATE, code, "Baud Rate write", result, reply_optional=True):
                log.warning(
                    "%s: no status for the Baud Rate write to servo %d; verifying at %d bps",
                    self.port,
                    sid,
                    target_baud,
                )
            self._set_baud(target_baud)

    def _verify(self, target_id: int, target_baud: int, found: FoundServo) -> FoundServo:
        self._set_baud(target_baud)
        got = None
        for _attempt in range(VERIFY_ATTEMPTS):
            got = self._ping(target_id)
            if got is not None:
                break
            time.sleep(VERIFY_RETRY_S)
        if got is None:
            raise DeviceError(
                f"servo setup on {self.port}: after the writes, servo {target_id} does not answer at {target_baud} bps "
                f"(it was servo {found.servo_id} at {found.baud} bps). Run `glovity wrench setup-servo --scan` to "
                "find it, then run setup-servo again"
            )
        checks = {
            "ID": (xl330.ADDR_ID, target_id),
            "Baud Rate": (xl330.ADDR_BAUD_RATE, xl330.BAUD_TO_CODE[target_baud]),
        }
        for name, (address, want) in checks.items():
            value, res, err = self._pk.read1ByteTxRx(self._ph, target_id, address)
            if res != self._sdk.COMM_SUCCESS or err & 0x7F or value != want:
                why = self._pk.getTxRxResult(res) if res != self._sdk.COMM_SUCCESS else f"read {value}"
                raise DeviceError(
                    f"servo setup on {self.port}: servo {target_id} at {target_baud} bps: {name} register "
                    f"(address {address}) should be {want}, {why}. Run setup-servo again"
                )
        if got.model_number != xl330.MODEL_NUMBER:
            raise DeviceError(
                f"servo setup on {self.port}: servo {target_id} at {target_baud} bps now reports "
                f"{got.model_name}; another servo answers at that id. Connect only one servo"
            )
        return got
