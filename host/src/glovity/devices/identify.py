"""Who answers on a port: read-only identification of each Glovity device.

Each probe opens the port exclusively (`devices.ports`: a port another program holds is reported with
that program's PID, and nothing is sent), asks the device for its identity with requests that only
read, and closes the port. Nothing here moves a motor, starts a stream, writes a register or changes
a setting:

| device  | request (read only) | identity |
|---|---|---|
| glove   | PING (the reply is VERSION) | glove id, protocol major.minor, firmware version; another protocol major is a problem |
| FT300   | listen first (a running stream identifies it, and is left running); else Modbus FC03 of register 500 ('F'), 500..502 and 510..513 | firmware, serial number |
| forearm | Protocol 2.0 PING of each servo id, READ of Firmware Version (6) and Hardware Error Status (70) | model 1200 (XL330-M288) per id, firmware, error bits |
| RH56    | READ of ERROR (1606) and TEMP (1618) | answers on its id; error bits |
| UR5e    | dashboard queries (PolyscopeVersion, get serial number, robotmode, safetystatus, is in remote control); a TCP connect to RTDE 30004 | software version, serial, modes |

`identify(role, port)` runs one; `probe_port(port, roles)` tries the roles in turn and returns the first
that answers (`glovity ports --probe`). Each returns an `Identity`: `answered`, `what` (one line),
`details`, and when something is wrong `problem` and `fix` (one line each).
"""

from __future__ import annotations

import logging
import socket
import time
from dataclasses import dataclass, field

from glovity.errors import DeviceBusy, DeviceNotFound

log = logging.getLogger(__name__)

ROLES = ("glove", "forearm", "ft300", "rh56")
ADDR_FIRMWARE_VERSION = 6  # XL330 control table, EEPROM, read-only (devices/forearm/xl330.py "firmware_version")


@dataclass
class Identity:
    role: str
    port: str
    answered: bool
    what: str = ""
    details: dict = field(default_factory=dict)
    problem: str | None = None
    fix: str | None = None

    def as_dict(self) -> dict:
        return {
            "role": self.role,
            "port": self.port,
            "answered": self.answered,
            "what": self.what,
            "details": self.details,
            "problem": self.problem,
            "fix": self.fix,
        }


def _open(port: str, device: str, **kwargs):
    from glovity.devices.ports import open_serial

    return open_serial(port, device, **kwargs)


def _open_failed(role: str, port: str, exc: BaseException) -> Identity:
    if isinstance(exc, DeviceBusy):
        holders = ", ".join(f"PID {p} ({c})" for p, c in exc.holders) or "another process"
        return Identity(
            role,
            port,
            False,
            problem=f"{port} is in use by {holders}",
            fix="stop that program (or wait for it to exit), then run the check again; nothing was sent to the port",
            details={"holders": [list(h) for h in exc.holders]},
        )
    return Identity(role, port, False, problem=str(exc), fix=_open_fix(port))


def _open_fix(port: str) -> str:
    return (
        f"check that {port} exists (`glovity ports`), the cable, and your permissions "
        "(sudo usermod -aG dialout $USER, then log out and in)"
    )


def _read_for(ser, duration_s: float) -> bytes:
    out = bytearray()
    deadline = time.monotonic() + duration_s
    while time.monotonic() < deadline:
        out += ser.read(max(1, ser.in_waiting))
    return bytes(out)


# -- glove ----------------------------------------------------------------------------------------------


def identify_glove(port: str, timeout_s: float = 1.0) -> Identity:
    """PING -> VERSION: glove id, protocol and firmware versions (against this host's protocol)."""
    from glovity.protocol import codec

    try:
        ser = _open(port, "glove", baudrate=115200, timeout=0.02, write_timeout=1.0)
    except (DeviceBusy, DeviceNotFound) as exc:
        return _open_failed("glove", port, exc)
    host = f"{codec.PROTO_MAJOR}.{codec.PROTO_MINOR}"
    dec = codec.StreamDecoder()
    states = 0
    token = int(time.monotonic() * 1000) & 0xFFFF
    try:
        ser.reset_input_buffer()
        deadline = time.monotonic() + timeout_s
        next_ping = 0.0
        while time.monotonic() < deadline:
            now = time.monotonic()
            if now >= next_ping:  # a PING lost in a reboot's REPL banner is sent again
                ser.write(codec.encode_command("PING", 0, {"token": token}))
                next_ping = now + 0.25
            for d in dec.feed(ser.read(max(1, ser.in_waiting))):
                if d.msg.name == "STATE":
                    states += 1
                elif d.msg.name == "VERSION" and d.values[0] == token:
                    v = d.as_dict()
                    proto = (v["proto_major"], v["proto_minor"])
                    fw = f"{v['fw_major']}.{v['fw_minor']}.{v['fw_patch']}"
                    details = {"glove_id": v["glove_id"], "protocol": f"{proto[0]}.{proto[1]}", "firmware": fw}
                    details["host_protocol"] = host
                    ident = Identity(
                        "glove", port, True, f"glove {v['glove_id']}: protocol {proto[0]}.{proto[1]}, firmware {fw}"
                    )
                    ident.details = details
                    if proto[1] < codec.PROTO_MINOR:
                        ident.details["note"] = (
                            f"the glove speaks {proto[0]}.{proto[1]}, older than this host's {host}: it works, "
                            f"without the fields added since; `make deploy PORT={port}` updates it"
                        )
                    return ident
            if dec.last_version_error:
                break
    except OSError as exc:
        return Identity("glove", port, False, problem=f"glove on {port}: I/O failed: {exc}", fix=_open_fix(port))
    finally:
        ser.close()
    if dec.last_version_error:
        return Identity(
            "glove",
            port,
            True,
            "a glove speaking another protocol major",
            details={"host_protocol": host, "error": dec.last_version_error},
            problem=f"glove on {port}: {dec.last_version_error} (this host speaks {host})",
            fix=f"re-deploy the firmware from this checkout: make deploy PORT={port}",
        )
    what = f"{states} STATE frames but no reply to PING" if states else "no Glovity frame"
    return Identity(
        "glove",
        port,
        False,
        what,
        details={"state_frames": states, "dropped": dec.dropped},
        problem=f"glove on {port}: no VERSION reply to PING within {timeout_s:g} s ({what})",
        fix=(
            f"is the Glovity firmware deployed and running? `make deploy PORT={port}`; "
            f"`make repl PORT={port}` shows what the board prints"
        ),
    )


# -- FT300 ----------------------------------------------------------------------------------------------


# Identification is not on a control path: a reply may come late (a loaded host, a twin in another
# process) and still be an answer, so the probes wait longer and ask again before saying "no reply".
ATTEMPTS = 3


def identify_ft300(
    port: str, slave_id: int = 9, baud: int = 19200, reply_timeout_s: float = 0.5, attempts: int = ATTEMPTS
) -> Identity:
    """A running stream identifies the FT300 (left running: stopping it would be a write); else Modbus reads."""
    from glovity.devices.ft300 import codec

    try:
        ser = _open(port, "Robotiq FT300", baudrate=baud, bytesize=8, parity="N", stopbits=1, timeout=0.01)
    except (DeviceBusy, DeviceNotFound) as exc:
        return _open_failed("ft300", port, exc)
    try:
        ser.reset_input_buffer()
        heard = _read_for(ser, 0.06)
        if heard:
            probe = codec.StreamParser()
            probe.feed(heard + _read_for(ser, 0.03))
            if probe.frames:
                return Identity(
                    "ft300",
                    port,
                    True,
                    f"Robotiq FT300 streaming ({len(probe.frames)} valid frames in 90 ms)",
                    details={"streaming": True},
                )
            return Identity(
                "ft300",
                port,
                False,
                f"{len(heard)} bytes that are not FT300 frames",
                problem=f"{port}: bytes arrive that are not FT300 stream frames ({baud} 8N1); nothing was sent",
                fix="this is likely another device's adapter: pass the FT300's port, or run `glovity ports --assign`",
            )

        def read(address: int, count: int) -> list[int]:
            req = codec.read_holding_request(address, count, slave_id)
            for _ in range(attempts):
                ser.reset_input_buffer()
                ser.write(req)
                buf = bytearray()
                deadline = time.monotonic() + reply_timeout_s
                want = codec.read_reply_len(count)
                while time.monotonic() < deadline and len(buf) < want:
                    buf += ser.read(max(1, ser.in_waiting))
                    if len(buf) >= codec.EXCEPTION_REPLY_LEN and buf[1] & 0x80:
                        break
                if buf:
                    return codec.parse_read_reply(bytes(buf), count, slave_id)
            raise TimeoutError(f"no reply to a read of register {address}")

        try:
            r500 = read(codec.REG_FIRMWARE, 1)[0]
        except (TimeoutError, codec.CodecError) as exc:
            return Identity(
                "ft300",
                port,
                False,
                problem=f"{port}: no FT300 answers Modbus (slave {slave_id}, {baud} 8N1): {exc}",
                fix="check the sensor's 24 V supply and the RS-485 wiring (A/B), and that this is the FT300's adapter",
            )
        if (r500 >> 8) != ord("F"):
            return Identity(
                "ft300",
                port,
                False,
                problem=f"{port}: a Modbus device answers, but register 500 is {r500:#06x} (an FT300's starts with 'F')",
                fix="this is not the FT300: pass the FT300's port, or run `glovity ports --assign`",
            )
        fw = codec.decode_firmware(read(codec.REG_FIRMWARE, 3))
        serial_number = codec.decode_serial(read(codec.REG_SERIAL, 4))
        return Identity(
            "ft300",
            port,
            True,
            f"Robotiq FT300 {serial_number}, firmware {fw}",
            details={"streaming": False, "serial": serial_number, "firmware": fw},
        )
    except OSError as exc:
        return Identity("ft300", port, False, problem=f"FT300 on {port}: I/O failed: {exc}", fix=_open_fix(port))
    finally:
        ser.close()


# -- forearm (XL330 on dynamixel-sdk) -------------------------------------------------------------------


def identify_forearm(
    port: str,
    baud: int = 1_000_000,
    servo_ids=(1, 2, 3, 4),
    attempts: int = ATTEMPTS,
    reply_floor_ms: float | None = 200.0,
) -> Identity:
    """Protocol 2.0 PING of each servo, then its firmware version and hardware error bits."""
    import dynamixel_sdk as sdk

    from glovity.devices.forearm import xl330
    from glovity.devices.forearm.bus import open_port_handler

    try:
        _, ph = open_port_handler(sdk, port, reply_floor_ms, "forearm (U2D2)")
    except (DeviceBusy, DeviceNotFound) as exc:
        return _open_failed("forearm", port, exc)
    found: dict[int, dict] = {}
    wrong: list[str] = []
    try:
        if not ph.setBaudRate(baud):
            return Identity("forearm", port, False, problem=f"{port} refused {baud} bps", fix=_open_fix(port))
        pk = sdk.PacketHandler(2.0)

        def ask(fn, *a):
            for _ in range(attempts):
                value, res, _ = fn(ph, *a)
                if res == sdk.COMM_SUCCESS:
                    break
            return value, res

        for sid in servo_ids:
            model, res = ask(pk.ping, sid)
            if res != sdk.COMM_SUCCESS:
                continue
            fw, res_fw = ask(pk.read1ByteTxRx, sid, ADDR_FIRMWARE_VERSION)
            bits, res_hw = ask(pk.read1ByteTxRx, sid, xl330.ADDR_HARDWARE_ERROR_STATUS)
            found[sid] = {
                "model": model,
                "firmware": fw if res_fw == sdk.COMM_SUCCESS else None,
                "hardware_error": bits if res_hw == sdk.COMM_SUCCESS else None,
            }
            if model != xl330.MODEL_NUMBER:
                wrong.append(f"id {sid} is model {model}")
    except OSError as exc:
        return Identity("forearm", port, False, problem=f"forearm on {port}: I/O failed: {exc}", fix=_open_fix(port))
    finally:
        ph.closePort()
    ids = list(servo_ids)
    details = {"baud": baud, "servos": {str(k): v for k, v in found.items()}}
    if not found:
        return Identity(
            "forearm",
            port,
            False,
            details=details,
            problem=f"forearm on {port}: no servo answered a ping at {baud} bps (ids {ids})",
            fix=(
                "power the servos (the U2D2 does not power them) and check the daisy chain; list what is on the bus "
                f"with `glovity wrench setup-servo --scan --port {port}`"
            ),
        )
    missing = [s for s in ids if s not in found]
    errors = [
        f"id {s}: hardware error bits {v['hardware_error']:#04x}" for s, v in found.items() if v["hardware_error"]
    ]
    fws = sorted({v["firmware"] for v in found.values() if v["firmware"] is not None})
    what = f"forearm: {len(found)} of {len(ids)} XL330 answered (ids {sorted(found)})" + (
        f", firmware {', '.join(map(str, fws))}" if fws else ""
    )
    ident = Identity("forearm", port, True, what, details=details)
    if wrong:
        ident.problem = f"forearm on {port}: {'; '.join(wrong)}, expected XL330-M288 (model {xl330.MODEL_NUMBER})"
        ident.fix = "replace the servo, or set up a new one with `glovity wrench setup-servo --id N`"
    elif missing:
        ident.problem = f"forearm on {port}: servo id(s) {missing} did not answer at {baud} bps"
        ident.fix = (
            "check that servo's cable in the daisy chain; a new servo is id 1 at 57600 bps: "
            "`glovity wrench setup-servo --id N`"
        )
    elif errors:
        ident.problem = f"forearm on {port}: {'; '.join(errors)} (the servo shut down)"
        ident.fix = "cut and restore the servos' 5 V supply (only a reboot clears it), and check load and temperature"
    return ident


# -- RH56 -------------------------------------------------------------------------------------------------


def identify_rh56(
    port: str, hand_id: int = 1, baud: int = 115200, attempts: int = ATTEMPTS, timeout_s: float = 0.25
) -> Identity:
    """READ of ERROR and TEMP on the hand's id (RH56.connect() itself only reads)."""
    from glovity.devices.rh56 import codec as c
    from glovity.devices.rh56.driver import RH56, RH56Config, RH56Error

    hand = RH56(RH56Config(port=port, hand_id=hand_id, baud=baud, timeout_s=timeout_s, retries=attempts - 1))
    try:
        hand.connect()
        errors = hand.read_error()
        temps = hand.read_temp()
    except (DeviceBusy, DeviceNotFound) as exc:
        return _open_failed("rh56", port, exc)
    except RH56Error as exc:
        return Identity(
            "rh56",
            port,
            False,
            problem=str(exc).split(". ")[0],
            fix=(
                f"check the hand's 24 V supply and the RS-485 pair (A/B), and that it is id {hand_id} at {baud} bps "
                "(RH56Config hand_id, baud)"
            ),
        )
    finally:
        hand.close()
    bad = [f"{c.DOF_NAMES[i]}: {c.describe_error(e)}" for i, e in enumerate(errors) if e]
    ident = Identity(
        "rh56",
        port,
        True,
        f"RH56 hand id {hand_id} at {baud} bps, temperatures {list(temps)} C",
        details={"hand_id": hand_id, "errors": list(errors), "temp_c": list(temps)},
    )
    if bad:
        ident.problem = f"RH56 on {port} reports errors: {'; '.join(bad)}"
        ident.fix = "clear them once the cause is gone: `glovity hand monitor --clear-error`"
    return ident


# -- UR5e ---------------------------------------------------------------------------------------------------


def identify_arm(host: str, timeout_s: float = 1.0, dashboard_port: int = 29999, rtde_port: int = 30004) -> Identity:
    """The dashboard's read-only queries, and a TCP connect to RTDE."""
    where = f"{host}:{dashboard_port}"
    try:
        sock = socket.create_connection((host, dashboard_port), timeout=timeout_s)
    except OSError as exc:
        return Identity(
            "arm",
            host,
            False,
            problem=f"UR5e: no dashboard server at {where} ({exc})",
            fix=(
                "check the robot is powered, the address (pendant: Settings > System > Network), the cable, and "
                "that this host is on its subnet; on the twin start `glovity twin ur` or `glovity twin world`"
            ),
        )
    details: dict = {}
    try:
        f = sock.makefile("rwb", buffering=0)
        try:
            greeting = f.readline().decode(errors="replace").strip()
        except OSError as exc:
            return Identity(
                "arm",
                host,
                False,
                problem=f"{where} accepts a connection but sends no dashboard greeting ({exc})",
                fix="check the address: a UR controller greets at once on 29999 (pendant: Settings > System > Network)",
            )
        details["greeting"] = greeting
        for key, cmd in (
            ("software", "PolyscopeVersion"),
            ("serial", "get serial number"),
            ("robotmode", "robotmode"),
            ("safetystatus", "safetystatus"),
            ("remote_control", "is in remote control"),
        ):
            f.write((cmd + "\n").encode())
            details[key] = f.readline().decode(errors="replace").strip()
    except OSError as exc:
        return Identity(
            "arm", host, False, problem=f"UR5e at {where}: the dashboard stopped answering ({exc})", fix="retry"
        )
    finally:
        sock.close()
    try:
        socket.create_connection((host, rtde_port), timeout=timeout_s).close()
        details["rtde"] = "open"
    except OSError as exc:
        details["rtde"] = f"closed ({exc})"
    ident = Identity(
        "arm",
        host,
        "Universal Robots" in details.get("greeting", ""),
        f"UR {details.get('software', '?')}, serial {details.get('serial', '?')}, "
        f"{details.get('robotmode', '?')}, {details.get('safetystatus', '?')}",
        details=details,
    )
    safety = details.get("safetystatus", "").upper()
    if not ident.answered:
        ident.problem = f"{where} answers, but not as a UR dashboard server ({details.get('greeting')!r})"
        ident.fix = "check the address: it is not the robot's"
    elif details["rtde"] != "open":
        ident.problem = f"UR5e at {host}: RTDE port {rtde_port} {details['rtde']}"
        ident.fix = "enable RTDE on the controller (pendant: Settings > Security > Services) and check the firewall"
    elif "PROTECTIVE" in safety:
        ident.problem = f"UR5e at {host} is in a protective stop ({details['safetystatus']})"
        ident.fix = f"clear the cause, then `glovity arm unlock --host {host}`"
    elif safety and "NORMAL" not in safety and "REDUCED" not in safety:
        ident.problem = f"UR5e at {host}: {details['safetystatus']}"
        ident.fix = "release the emergency stop, then power on and release the brakes on the pendant"
    elif details.get("remote_control", "").lower() == "false":
        ident.problem = f"UR5e at {host} is not in remote control"
        ident.fix = "switch the pendant to Remote Control (top right: Local/Remote)"
    elif "POWER_OFF" in details.get("robotmode", "").upper():
        ident.problem = f"UR5e at {host} is powered off ({details['robotmode']})"
        ident.fix = "power on and release the brakes on the pendant"
    return ident


PROBES = {"glove": identify_glove, "ft300": identify_ft300, "forearm": identify_forearm, "rh56": identify_rh56}


def identify(role: str, port: str, **kwargs) -> Identity:
    if role == "arm":
        return identify_arm(port, **kwargs)
    return PROBES[role](port, **kwargs)


# One quick try per device when several could be on a port (a wrong guess costs little); the full,
# patient identification when only one can be, and again for all when no quick try got an answer.
QUICK = {
    "ft300": {"attempts": 1, "reply_timeout_s": 0.15},
    "glove": {"timeout_s": 0.5},
    "forearm": {"attempts": 1, "reply_floor_ms": None},
    "rh56": {"attempts": 1, "timeout_s": 0.1},
}


def probe_port(port: str, roles=None) -> Identity | None:
    """Try each role's read-only identification on `port` in turn (the FT300 first: it only listens unless
    the line is quiet); the first that answers, or a port that is held, ends the search. None when
    nothing answered."""
    order = [r for r in ("ft300", "glove", "forearm", "rh56") if roles is None or r in roles]
    passes = [False] if len(order) == 1 else [True, False]
    for quick in passes:
        for role in order:
            ident = identify(role, port, **(QUICK[role] if quick else {}))
            if ident.answered or ident.details.get("holders") is not None:
                return ident
    return None
