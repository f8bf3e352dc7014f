"""Safe is read back, not assumed: the values a summary prints after the devices were made safe.

Until the drivers expose read-back APIs of their own, these read through what exists: the glove
reports its applied (capped) ERM duty in every STATE frame; the forearm servos are asked for
Torque Enable and Present Position with dynamixel-sdk on the bus the driver has closed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass


def glove_erms_after_off(link, timeout_s: float = 0.5) -> tuple[float, ...] | None:
    """Wait for a STATE frame reporting every ERM at 0 (the glove applies a HAPTICS command in its next
    loop); returns the applied duties of the last frame seen (all 0 when confirmed), or None when no
    frame arrived."""
    deadline = time.monotonic() + timeout_s
    last = None
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            return last
        s = link.wait_state(min(left, 0.1))
        if s is None:
            continue
        last = tuple(float(d) for d in s.erm_duty)
        if not any(last):
            return last


@dataclass
class ForearmReadback:
    port: str
    servo_ids: list[int]
    torque_enable: list[int | None]  # register 64 per servo; None: no reply
    present_deg: list[float | None]  # register 132 per servo
    error: str | None = None  # why nothing could be read

    @property
    def torque_off(self) -> bool:
        return self.error is None and all(t == 0 for t in self.torque_enable)

    def as_dict(self) -> dict:
        return {
            "port": self.port,
            "servo_ids": self.servo_ids,
            "torque_enable": self.torque_enable,
            "present_deg": self.present_deg,
            "torque_off": self.torque_off,
            "error": self.error,
        }


def forearm_registers(port: str, baud: int, servo_ids, floor_ms: float | None = None) -> ForearmReadback:
    """Torque Enable and Present Position of each servo, read with dynamixel-sdk on a bus nobody else
    holds (after the driver closed it)."""
    from glovity.devices.forearm import xl330
    from glovity.devices.forearm.bus import open_port_handler

    import dynamixel_sdk as sdk

    ids = list(servo_ids)
    try:
        _, ph = open_port_handler(sdk, port, floor_ms, "forearm read-back")
    except Exception as exc:  # noqa: BLE001 - reported, the caller decides
        return ForearmReadback(port, ids, [None] * len(ids), [None] * len(ids), str(exc))
    torque: list[int | None] = []
    pos: list[float | None] = []
    try:
        ph.setBaudRate(baud)
        pk = sdk.PacketHandler(2.0)
        for sid in ids:
            v, res, _ = pk.read1ByteTxRx(ph, sid, xl330.ADDR_TORQUE_ENABLE)
            torque.append(int(v) if res == sdk.COMM_SUCCESS else None)
            p, res, _ = pk.read4ByteTxRx(ph, sid, xl330.ADDR_PRESENT_POSITION)
            pos.append(round(xl330.to_signed(p, 4) * xl330.DEG_PER_PULSE, 2) if res == sdk.COMM_SUCCESS else None)
    except Exception as exc:  # noqa: BLE001 - the SDK raises IndexError on short packets
        return ForearmReadback(
            port, ids, torque + [None] * (len(ids) - len(torque)), pos + [None] * (len(ids) - len(pos)), str(exc)
        )
    finally:
        try:
            ph.closePort()
        except Exception:  # noqa: BLE001
            pass
    return ForearmReadback(port, ids, torque, pos)


def unrecovered(*devices) -> list[str]:
    """One line per device whose health ended LOST or FAULT (drivers with a `health` property; take this
    before close(), which moves the health to CLOSED)."""
    out = []
    for dev in devices:
        health = getattr(dev, "health", None)
        if health is None:
            continue
        snap = health.snapshot()
        if snap.unrecovered:
            out.append(f"{snap.device} on {snap.port}: {snap.state.value}: {snap.message or snap.last_problem}")
    return out
