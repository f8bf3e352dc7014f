"""Open serial ports exclusively, and name who holds a port that is taken.

Every driver opens its port through `open_serial` (pyserial, `exclusive=True`:
an flock on the tty) or, for dynamixel-sdk, through `ExclusivePortHandler`, so
a second program on the same bus is refused instead of fighting the first one
for the device. The refusal names the holder: "port P is in use by PID N (cmd)".
"""

from __future__ import annotations

import errno
import os

from glovity.errors import DeviceBusy, DeviceNotFound


def port_holders(port: str) -> list[tuple[int, str]]:
    """(pid, command line) of every other process with `port` open (from /proc; empty if unknown)."""
    try:
        target = os.path.realpath(port)
        st = os.stat(target)
    except OSError:
        return []
    me = os.getpid()
    found = []
    try:
        pids = [int(p) for p in os.listdir("/proc") if p.isdigit()]
    except OSError:
        return []
    for pid in pids:
        if pid == me:
            continue
        fd_dir = f"/proc/{pid}/fd"
        try:
            fds = os.listdir(fd_dir)
        except OSError:
            continue  # gone, or not ours to look at
        for fd in fds:
            try:
                s = os.stat(os.path.join(fd_dir, fd))
            except OSError:
                continue
            if s.st_rdev == st.st_rdev and s.st_ino == st.st_ino and s.st_dev == st.st_dev:
                found.append((pid, _cmdline(pid)))
                break
    return found


def lock_holders(port: str) -> list[tuple[int, str]]:
    """(pid, command line) of the processes holding the exclusive lock (flock) on `port`, from
    /proc/locks: the program that really has the port, not every process with it open (a twin keeps
    its own end of a pty open, for instance). Empty if unknown."""
    try:
        st = os.stat(os.path.realpath(port))
        with open("/proc/locks") as fh:
            lines = fh.read().splitlines()
    except OSError:
        return []
    key = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    me = os.getpid()
    found = []
    for line in lines:
        parts = line.split()
        # "1: FLOCK  ADVISORY  WRITE 2534 00:1b:3 0 EOF"
        if len(parts) >= 6 and parts[1] == "FLOCK" and parts[5] == key and parts[4].isdigit():
            pid = int(parts[4])
            if pid != me and all(pid != p for p, _ in found):
                found.append((pid, _cmdline(pid)))
    return found


def _held_by_me(port: str) -> bool:
    try:
        st = os.stat(os.path.realpath(port))
        for fd in os.listdir("/proc/self/fd"):
            try:
                s = os.stat(f"/proc/self/fd/{fd}")
            except OSError:
                continue
            if s.st_rdev == st.st_rdev and s.st_ino == st.st_ino:
                return True
    except OSError:
        pass
    return False


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            parts = fh.read().split(b"\0")
    except OSError:
        return "?"
    text = " ".join(p.decode(errors="replace") for p in parts if p)
    return text if len(text) <= 120 else text[:117] + "..."


def busy_error(port: str, device: str) -> DeviceBusy:
    """The error for a port another process holds, naming it and the fix."""
    holders = lock_holders(port) or port_holders(port)
    if holders:
        who = "; ".join(f"PID {pid} ({cmd})" for pid, cmd in holders)
        return DeviceBusy(
            f"{device}: port {port} is in use by {who}. Stop that program (or wait for it to exit) and retry",
            port=port,
            holders=holders,
        )
    if _held_by_me(port):
        return DeviceBusy(
            f"{device}: port {port} is already open in this program (PID {os.getpid()}); close the other user first",
            port=port,
            holders=[(os.getpid(), _cmdline(os.getpid()))],
        )
    return DeviceBusy(
        f"{device}: port {port} is in use by another process (its PID is not visible from here). "
        f"Find it with `fuser -v {port}` and stop it",
        port=port,
        holders=[],
    )


def _is_lock_failure(exc: BaseException) -> bool:
    errs = {errno.EAGAIN, errno.EWOULDBLOCK, errno.EBUSY}
    if getattr(exc, "errno", None) in errs:
        return True
    return any(getattr(a, "errno", a) in errs for a in getattr(exc, "args", ()))


def open_serial(port: str, device: str, fix: str = "", **kwargs):
    """pyserial Serial (or serial_for_url for URLs) opened exclusively; errors name the port, device and fix.

    A port held by another program raises DeviceBusy naming its PID; a missing
    or unopenable port raises DeviceNotFound.
    """
    import serial

    try:
        if "://" in port:
            ser = serial.serial_for_url(port, do_not_open=True, **kwargs)
        else:
            ser = serial.Serial(None, **kwargs)
            ser.port = port
        if hasattr(ser, "exclusive"):
            ser.exclusive = True
        ser.open()
        return ser
    except (serial.SerialException, OSError, ValueError) as exc:
        if _is_lock_failure(exc):
            raise busy_error(port, device) from exc
        raise DeviceNotFound(
            f"{device}: cannot open {port}: {exc}."
            + (f" {fix}" if fix else " Check the cable and the path, and that you are in the dialout group")
        ) from exc


def exclusive_port_handler_class(sdk, device: str = "forearm (U2D2)"):
    """A dynamixel-sdk PortHandler subclass whose serial port is opened exclusively.

    The SDK opens its own pyserial port in setupPort(); this opens the same way
    with exclusive=True and turns a lock failure into DeviceBusy.
    """
    import serial

    class ExclusivePortHandler(sdk.PortHandler):
        def setupPort(self, cflag_baud):  # noqa: N802 (the SDK's name)
            if self.is_open and self.ser is not None and self.ser.is_open:
                # setBaudRate on an open port: change the speed in place. The SDK closes and reopens,
                # which would drop the lock and let another program in between.
                self.ser.baudrate = self.baudrate
                self.ser.reset_input_buffer()
                self.tx_time_per_byte = (1000.0 / self.baudrate) * 10.0
                return True
            if self.is_open:
                self.closePort()
            try:
                self.ser = serial.Serial(
                    port=self.port_name, baudrate=self.baudrate, bytesize=serial.EIGHTBITS, timeout=0, exclusive=True
                )
            except (serial.SerialException, OSError) as exc:
                if _is_lock_failure(exc):
                    raise busy_error(self.port_name, device) from exc
                raise
            self.is_open = True
            self.ser.reset_input_buffer()
            self.tx_time_per_byte = (1000.0 / self.baudrate) * 10.0
            return True

    return ExclusivePortHandler
