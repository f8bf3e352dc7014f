"""Find devices by USB VID:PID (and, for look-alike adapters, by serial number) so nobody hard-codes
/dev/ttyUSB0.

The U2D2, the FT300's and the RH56's USB-RS485 adapters all carry FTDI ids, so
on the full rig VID:PID alone cannot tell them apart. `glovity ports --assign`
saves, once, which adapter (by its USB serial number) is which device role;
`resolve_port` then finds each device by role without writing a byte to any
adapter. An explicit --port (or a rig config port) always wins.
"""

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


ROLES = ("glove", "forearm", "ft300", "rh56")


def assignments_path():
    from glovity import storage

    return storage.data_dir() / "ports.json"


def load_assignments() -> dict[str, dict]:
    """{role: {"serial": ..., ...}} as saved by `glovity ports --assign`."""
    import json

    from glovity.errors import ConfigError

    path = assignments_path()
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as exc:
        raise ConfigError(
            f"{path}: unreadable port assignments ({exc}); fix or delete it, then run `glovity ports --assign`"
        ) from exc
    roles = data.get("roles", {}) if isinstance(data, dict) else {}
    if not isinstance(roles, dict):
        raise ConfigError(f"{path}: 'roles' must be a table; run `glovity ports --assign` again")
    return {r: v for r, v in roles.items() if isinstance(v, dict) and isinstance(v.get("serial"), str)}


def save_assignments(roles: dict[str, dict]) -> str:
    from glovity import storage

    unknown = sorted(set(roles) - set(ROLES))
    if unknown:
        raise ValueError(f"unknown device role(s) {unknown}; roles are {', '.join(ROLES)}")
    return str(storage.save_json(assignments_path(), {"roles": roles}))


def resolve_port(role: str, explicit: str | None, ids: list[UsbId] | UsbId, device: str, hint: str = "") -> str:
    """The port of device `role`: `explicit` if given; else the adapter assigned to the role by USB
    serial number; else the single VID:PID match not assigned to another role. Only USB descriptors
    are read: nothing is written to any adapter."""
    from serial.tools import list_ports

    if explicit:
        return explicit
    ids = [ids] if isinstance(ids, UsbId) else ids
    ports = list(list_ports.comports())
    assigned = load_assignments()
    mine = assigned.get(role)
    if mine is not None:
        for p in ports:
            if p.serial_number == mine["serial"]:
                return p.device
        seen = ", ".join(f"{p.device} (serial {p.serial_number})" for p in ports if p.vid) or "none"
        raise DeviceNotFound(
            f"no {device} found: the adapter assigned to it (USB serial {mine['serial']}) is not connected "
            f"(USB serial ports seen: {seen}). Plug it in, pass --port PATH, or run `glovity ports --assign` "
            "if you replaced the adapter"
        )
    others = {v["serial"] for r, v in assigned.items() if r != role}
    found = [p for p in ports if _matches(p, ids) and p.serial_number not in others]
    wanted = " or ".join(str(i) for i in ids)
    if len(found) == 1:
        return found[0].device
    if not found:
        seen = ", ".join(f"{p.device} ({p.vid:04x}:{p.pid:04x})" if p.vid else p.device for p in ports) or "none"
        raise DeviceNotFound(
            f"no {device} found: no USB serial port with VID:PID {wanted} (ports seen: {seen}). "
            "Plug it in and check `glovity ports`, or pass --port PATH" + (f". {hint}" if hint else "")
        )
    listing = ", ".join(f"{p.device} (serial {p.serial_number})" for p in found)
    raise DeviceNotFound(
        f"more than one adapter could be the {device} (VID:PID {wanted}): {listing}. Run `glovity ports --assign` "
        "once to save which adapter is which device, or pass --port PATH"
    )


SYSFS_USB_SERIAL = "/sys/bus/usb-serial/devices"


def latency_timer_path(port: str, sysfs_root: str | None = None) -> str | None:
    """sysfs latency_timer file of a USB serial port (FTDI), or None for ptys and other ports."""
    import os

    root = SYSFS_USB_SERIAL if sysfs_root is None else str(sysfs_root)
    path = os.path.join(root, os.path.basename(os.path.realpath(port)), "latency_timer")
    return path if os.path.exists(path) else None


def check_latency_timer(port: str, max_ms: int, device: str, consequence: str = "", sysfs_root=None) -> str | None:
    """A warning with the exact fix when the FTDI adapter behind `port` holds data longer than
    `max_ms` (its latency timer; 16 ms by default); None when fine or unknown (a pty, no sysfs).

    The FTDI chip holds a partly filled USB packet for its latency timer, so replies and stream
    frames arrive late and in bursts. `consequence` says what that means for this device."""
    path = latency_timer_path(port, sysfs_root)
    if path is None:
        return None
    try:
        with open(path) as fh:
            value = int(fh.read().strip())
    except (OSError, ValueError):
        return None
    if value <= max_ms:
        return None
    what = consequence or f"data can wait up to {value} ms in the adapter"
    return (
        f"{device}: USB latency timer of {port} is {value} ms (> {max_ms} ms): {what}. "
        f"Fix: echo 1 | sudo tee {path}  (permanent: a udev rule "
        'ACTION=="add", SUBSYSTEM=="usb-serial", DRIVER=="ftdi_sio", ATTR{latency_timer}="1")'
    )


def role_ids() -> dict[str, list[UsbId]]:
    """The USB ids each role's driver looks for (the same lists the drivers pass to find/resolve_port)."""
    from glovity.devices.rh56.driver import RH56_ADAPTERS

    return {"glove": [GLOVE], "forearm": [FTDI], "ft300": [FTDI_FT232R, FTDI], "rh56": list(RH56_ADAPTERS)}


# What an adapter with these ids is likely to be on the Glovity rig (a guess from descriptors only).
LIKELY = {
    (GLOVE.vid, GLOVE.pid): "the glove (MicroPython on the XIAO ESP32-S3)",
    (FTDI.vid, FTDI.pid): "likely the forearm's U2D2 (FTDI FT232H); FTDI adapters look alike",
    (FTDI_FT232R.vid, FTDI_FT232R.pid): "a USB-RS485 adapter (FTDI FT232R): the FT300's or the RH56's",
    (0x1A86, 0x7523): "a USB-RS485 adapter (CH340): likely the RH56's",
    (0x10C4, 0xEA60): "a USB-RS485 adapter (CP210x): likely the RH56's",
}


def inventory() -> list[dict]:
    """Every serial port with its USB descriptors, the role assigned to its serial number (`glovity ports
    --assign`) and what it is likely to be. Only descriptors are read: nothing is opened or written."""
    from serial.tools import list_ports

    assigned = {v["serial"]: role for role, v in load_assignments().items()}
    roles = role_ids()
    out = []
    for p in sorted(list_ports.comports(), key=lambda p: p.device):
        candidates = [role for role, ids in roles.items() if _matches(p, ids)]
        out.append(
            {
                "port": p.device,
                "vid_pid": f"{p.vid:04x}:{p.pid:04x}" if p.vid is not None and p.pid is not None else None,
                "serial": p.serial_number,
                "description": getattr(p, "description", None) or getattr(p, "product", None),
                "manufacturer": getattr(p, "manufacturer", None),
                "role": assigned.get(p.serial_number) if p.serial_number else None,
                "candidate_roles": candidates,
                "likely": LIKELY.get((p.vid, p.pid))
                or ("an adapter a Glovity driver may use" if candidates else "not a Glovity device (no known USB id)"),
            }
        )
    return out
