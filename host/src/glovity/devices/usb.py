"""Find devices by USB VID:PID so nobody hard-codes /dev/ttyUSB0."""

from __future__ import annotations

from dataclasses import dataclass

from glovity.errors import DeviceNotFound


@dataclass(frozen=True)
class UsbId:
    vid: int
    pid: int | None  # None: any product of this vendor
    what: str  # human name, e.g. "Glovity glove (XIAO ESP32-S3, MicroPython)"

    def __str__(self) -> str:
        return f"{self.vid:04x}:{self.pid:04x}" if self.pid is not None else f"{self.vid:04x}:*"


# MicroPython on ESP32-S3 native USB (TinyUSB CDC).
GLOVE = UsbId(0x303A, 0x4001, "glove (XIAO ESP32-S3 running MicroPython)")
# FTDI FT232 family: the U2D2 and most RS-485 adapters used for FT300/RH56.
FTDI = UsbId(0x0403, 0x6014, "FTDI USB serial adapter (U2D2)")
FTDI_FT232R = UsbId(0x0403, 0x6001, "FTDI FT232R USB-RS485 adapter")


def _matches(p, ids: list[UsbId]) -> bool:
    return p.vid is not None and any(p.vid == i.vid and (i.pid is None or p.pid == i.pid) for i in ids)


def matching_ports(ids: list[UsbId] | UsbId) -> list[str]:
    """Every serial port whose VID:PID matches (for drivers that probe several adapters)."""
    from serial.tools import list_ports

    ids = [ids] if isinstance(ids, UsbId) else ids
    return [p.device for p in list_ports.comports() if _matches(p, ids)]


def find_port(ids: list[UsbId] | UsbId, device: str, hint: str = "") -> str:
    """Return the single serial port whose VID:PID matches; otherwise a DeviceNotFound that says what to do."""
    from serial.tools import list_ports

    if isinstance(ids, UsbId):
        ids = [ids]
    ports = list(list_ports.comports())
    found = [p for p in ports if _matches(p, ids)]
    wanted = " or ".join(str(i) for i in ids)
    if not found:
        seen = ", ".join(f"{p.device} ({p.vid:04x}:{p.pid:04x})" if p.vid else p.device for p in ports) or "none"
        raise DeviceNotFound(
            f"no {device} found: no USB serial port with VID:PID {wanted} (ports seen: {seen}). "
            f"Plug it in and check `ls /dev/ttyACM* /dev/ttyUSB*`, or pass --port PATH" + (f". {hint}" if hint else "")
        )
    if len(found) > 1:
        listing = ", ".join(f"{p.device} (serial {p.serial_number})" for p in found)
        raise DeviceNotFound(f"more than one {device} matches VID:PID {wanted}: {listing}; pass --port PATH to choose")
    return found[0].device
