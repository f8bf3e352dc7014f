"""Host-death guardian: a tiny separate process that turns the servos' torque off when the program driving
them dies without closing them (SIGKILL included).

The XL330's Bus Watchdog (register 98) stops a servo about `bus_watchdog_ms` after the host goes silent, but
the servo then HOLDS where it stopped with torque on, still pressing on the arm with up to Goal Current. The
guardian closes that gap. `Forearm` starts one (`Guardian.start`) before it first enables torque. It shares
no dynamixel-sdk state with its parent: it is `python -m glovity.devices.forearm.guardian`, in a session of
its own (Ctrl-C at the terminal and signals to the parent's process group do not reach it), watching

- a pipe from the parent: the parent keeps the write end open for as long as it lives; on a clean close it
  writes `CLEAN` and the guardian exits without touching the bus; end of file without `CLEAN` means the
  parent is gone (the kernel closes a dead process's files, SIGKILL included), and
- a pidfd of the parent (the pipe's write end could survive in a fork of the parent).

When the parent is gone it waits for the port's exclusive lock (flock) to be released (the kernel drops the
dead parent's lock when it closes its files), opens the port exclusively itself, sends one Sync Write of
Torque Enable (64) = 0 to every servo id (one packet: every servo lets go at once), reads Torque Enable back
from each with dynamixel-sdk (a servo that does not confirm gets a unicast write and is read again, until
`timeout_s`), logs what it read (stderr, and one JSON line per event in `storage.data_dir()/logs/
forearm-guardian.log`) and exits. If another program holds the port by then, someone else has the bus: the
guardian does not fight it (nothing is written), says who holds it, and exits.

Exit codes: 0 dismissed, or torque off confirmed on every servo; 1 not confirmed (no reply, the port is
gone); 3 another program holds the port (nothing written); 2 bad arguments.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

CLEAN = b"CLEAN\n"  # the parent's dismissal
LOG_NAME = "forearm-guardian.log"
ADDR_TORQUE_ENABLE = 64  # xl330.ADDR_TORQUE_ENABLE (kept literal: the guardian imports nothing heavy)
EXIT_OK, EXIT_NOT_CONFIRMED, EXIT_BAD_ARGS, EXIT_BUS_TAKEN = 0, 1, 2, 3


def log_path() -> Path:
    from glovity import storage

    return storage.data_dir() / "logs" / LOG_NAME


def read_log(path: Path | None = None) -> list[dict]:
    """Every event the guardians logged (one JSON object per line; unreadable lines are skipped)."""
    try:
        lines = Path(path or log_path()).read_text().splitlines()
    except OSError:
        return []
    out = []
    for line in lines:
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


# -- parent side ---------------------------------------------------------------------------------------------
class Guardian:
    """The parent's handle on its guardian process. `start()` spawns it; `dismiss()` (clean close) tells it
    to exit without touching the bus and waits for it; `alive` says whether it still runs."""

    def __init__(self, port: str, baud: int, servo_ids, timeout_s: float = 2.0, rx_timeout_floor_ms=None):
        self.port = port
        self.baud = int(baud)
        self.servo_ids = [int(i) for i in servo_ids]
        self.timeout_s = float(timeout_s)
        self.rx_timeout_floor_ms = rx_timeout_floor_ms
        self._proc: subprocess.Popen | None = None
        self._wfd: int | None = None

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    @property
    def returncode(self) -> int | None:
        return None if self._proc is None else self._proc.poll()

    def start(self) -> int:
        """Spawn the guardian (returns its PID). The write end of its pipe stays open in this process as a
        plain file descriptor until `dismiss()`: only this process's death (or dismissal) closes it, never
        garbage collection of this object."""
        if self.alive:
            return self._proc.pid
        self._close_fd()
        rfd, wfd = os.pipe()
        import glovity

        src = str(Path(glovity.__file__).resolve().parents[1])
        env = dict(os.environ)
        env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        argv = [
            sys.executable,
            "-m",
            "glovity.devices.forearm.guardian",
            "--parent-pid",
            str(os.getpid()),
            "--fd",
            str(rfd),
            "--port",
            self.port,
            "--baud",
            str(self.baud),
            "--ids",
            ",".join(map(str, self.servo_ids)),
            "--timeout-s",
            f"{self.timeout_s:g}",
        ]
        if self.rx_timeout_floor_ms is not None:
            argv += ["--rx-timeout-floor-ms", f"{float(self.rx_timeout_floor_ms):g}"]
        try:
            self._proc = subprocess.Popen(
                argv,
                pass_fds=(rfd,),
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                start_new_session=True,  # not in our process group: Ctrl-C and group signals do not reach it
                env=env,
            )
        except BaseException:
            os.close(wfd)
            raise
        finally:
            os.close(rfd)
        self._wfd = wfd
        return self._proc.pid

    def dismiss(self, timeout_s: float = 2.0) -> int | None:
        """Clean close: the guardian exits without touching the bus. Call it while this process still holds
        the port, so the guardian can never take the bus after a clean close. Returns its exit code."""
        proc = self._proc
        if proc is None:
            return None
        if self._wfd is not None:
            try:
                os.write(self._wfd, CLEAN)
            except OSError:
                pass  # it is gone already
        self._close_fd()
        try:
            return proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()  # it did not exit: it must not act later on a bus this process no longer watches
            return proc.wait(timeout=timeout_s)
        finally:
            self._proc = None

    def _close_fd(self) -> None:
        if self._wfd is not None:
            try:
                os.close(self._wfd)
            except OSError:
                pass
            self._wfd = None


# -- guardian side ---------------------------------------------------------------------------------------------
class _Run:
    def __init__(self, args):
        self.args = args
        self.ids = args.ids
        self.t_noticed: float | None = None

    def event(self, event: str, message: str, level: str = "info", **fields) -> None:
        """One line on stderr and one JSON line in the log file (best effort: the bus matters more)."""
        now = time.monotonic()
        row = {
            "t": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "t_mono": now,
            "event": event,
            "level": level,
            "guardian_pid": os.getpid(),
            "parent_pid": self.args.parent_pid,
            "port": self.args.port,
            "message": message,
            **fields,
        }
        if self.t_noticed is not None:
            row["t_parent_died_mono"] = self.t_noticed  # when the guardian saw it (time.monotonic: system-wide)
            row["ms_since_parent_died"] = round((now - self.t_noticed) * 1000.0, 1)
        try:
            print(f"glovity forearm guardian (PID {os.getpid()}): {message}", file=sys.stderr, flush=True)
        except OSError:
            pass
        try:
            path = log_path()
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "a") as fh:
                fh.write(json.dumps(row) + "\n")
        except OSError as exc:  # the event itself is on stderr above; say that its record is missing
            try:
                print(f"glovity forearm guardian: could not write {log_path()}: {exc}", file=sys.stderr, flush=True)
            except OSError:  # stderr is gone too: nobody is left to tell (the torque-off itself is read back)
                pass

    def port_handler(self):
        import dynamixel_sdk as sdk

        from glovity.devices.ports import exclusive_port_handler_class

        floor = self.args.rx_timeout_floor_ms
        base = exclusive_port_handler_class(sdk, "forearm guardian")

        class _PH(base):
            def readPort(self, length):  # noqa: N802 (the SDK's name): wait in select(), not a busy poll
                data = self.ser.read(length)
                if not data:
                    try:
                        select.select([self.ser.fileno()], [], [], 0.001)
                    except (OSError, ValueError, AttributeError):
                        pass
                return data

            def setPacketTimeout(self, packet_length):  # noqa: N802
                super().setPacketTimeout(packet_length)
                if floor is not None:
                    self.packet_timeout = max(self.packet_timeout, floor)

        return sdk, _PH(self.args.port)

    def wait_for_parent(self) -> bool:
        """Block until the parent dismisses us (False) or is gone (True)."""
        fd = self.args.fd
        watch = [fd]
        pidfd = None
        try:
            pidfd = os.pidfd_open(self.args.parent_pid)
            watch.append(pidfd)
        except (AttributeError, OSError):
            pass  # no pidfd (old kernel): the pipe alone, plus a getppid() check below
        if os.getppid() != self.args.parent_pid:
            return True  # it died before we got here
        buf = b""
        while True:
            r, _, _ = select.select(watch, [], [], 0.5 if pidfd is None else None)
            if fd in r:
                try:
                    chunk = os.read(fd, 64)
                except OSError:
                    chunk = b""
                if not chunk:
                    return CLEAN not in buf  # end of file: the parent is gone (or dismissed us just before)
                buf += chunk
                if CLEAN in buf:
                    return False
            if pidfd is not None and pidfd in r:
                return True
            if pidfd is None and os.getppid() != self.args.parent_pid:
                return True

    def open_bus(self, deadline: float):
        """(sdk, port handler) opened exclusively once the dead parent's lock is gone, or the exit code when
        someone else holds the port or it cannot be opened (said in the log)."""
        from glovity.devices.ports import lock_holders
        from glovity.errors import DeviceBusy

        sdk, ph = self.port_handler()
        waited_for_parent = False
        while True:
            try:
                if ph.openPort():
                    break
                why = "the port did not open"
            except DeviceBusy as exc:
                # Only the lock's owner counts (/proc/locks), never "has it open": a twin keeps its own end of
                # a pty open, and the lock can be between owners for a moment (then we try again).
                others = [(pid, cmd) for pid, cmd in lock_holders(self.args.port) if pid != self.args.parent_pid]
                if others:
                    who = "; ".join(f"PID {pid} ({cmd})" for pid, cmd in others)
                    self.event(
                        "bus_taken",
                        f"the program that drove the forearm (PID {self.args.parent_pid}) is gone, but port "
                        f"{self.args.port} is now held by {who}: someone else has the bus, so this guardian does "
                        "not touch it (nothing was written). That program is responsible for the servos now",
                        level="warning",
                        holders=[{"pid": p, "command": c} for p, c in others],
                    )
                    return EXIT_BUS_TAKEN
                waited_for_parent = True  # still the dying parent's lock (or a lock between owners)
                why = str(exc)
            except Exception as exc:  # the port is gone (U2D2 unplugged) or unusable
                why = f"{type(exc).__name__}: {exc}"
                if not os.path.exists(self.args.port):
                    self.event(
                        "port_gone",
                        f"cannot reach the servos: {self.args.port} is gone ({why}). Their Bus Watchdog stopped "
                        "them, but they may hold with torque on: cut the servos' 5 V supply to release the arm",
                        level="error",
                    )
                    return EXIT_NOT_CONFIRMED
            if time.monotonic() >= deadline:
                self.event(
                    "not_confirmed",
                    f"could not open {self.args.port} within {self.args.timeout_s:g} s ({why}"
                    + ("; the dead program's lock never went away" if waited_for_parent else "")
                    + "). Torque off NOT confirmed: cut the servos' 5 V supply",
                    level="error",
                )
                return EXIT_NOT_CONFIRMED
            time.sleep(0.002)
        if not ph.setBaudRate(self.args.baud):
            ph.closePort()
            self.event("not_confirmed", f"{self.args.port} refused baud {self.args.baud}", level="error")
            return EXIT_NOT_CONFIRMED
        return sdk, ph

    def torque_off(self, sdk, ph, deadline: float) -> dict[int, int | None]:
        """Sync Write of Torque Enable = 0 to every id, then read each back; a servo that does not confirm
        gets a unicast write and is read again, until the deadline. Returns {id: Torque Enable read or None}."""
        pk = sdk.PacketHandler(2.0)
        read: dict[int, int | None] = {sid: None for sid in self.ids}
        gsw = sdk.GroupSyncWrite(ph, pk, ADDR_TORQUE_ENABLE, 1)
        for sid in self.ids:
            gsw.addParam(sid, [0])
        first = True
        while True:
            pending = [sid for sid, v in read.items() if v != 0]
            try:
                ph.clearPort()
                if first:
                    gsw.txPacket()  # one packet: every servo lets go at the same moment
                else:
                    for sid in pending:
                        pk.write1ByteTxRx(ph, sid, ADDR_TORQUE_ENABLE, 0)
                for sid in pending:
                    value, res, _err = pk.read1ByteTxRx(ph, sid, ADDR_TORQUE_ENABLE)
                    read[sid] = value if res == sdk.COMM_SUCCESS else None
            except Exception:  # a transport error (or the SDK's parsing): try again until the deadline
                ph.is_using = False
            first = False
            if all(v == 0 for v in read.values()) or time.monotonic() >= deadline:
                return read
            time.sleep(0.005)

    def act(self) -> int:
        self.t_noticed = time.monotonic()
        deadline = self.t_noticed + self.args.timeout_s
        opened = self.open_bus(deadline)
        if isinstance(opened, int):
            return opened
        sdk, ph = opened
        try:
            read = self.torque_off(sdk, ph, deadline)
        finally:
            try:
                ph.closePort()
            except Exception:
                pass
        values = ", ".join(f"id {sid} = {'no reply' if v is None else v}" for sid, v in read.items())
        if all(v == 0 for v in read.values()):
            self.event(
                "torque_off",
                f"the program that drove the forearm (PID {self.args.parent_pid}) died without closing it; "
                f"torque off on every servo of {self.args.port}, read back: Torque Enable {values}",
                torque_enable={str(k): v for k, v in read.items()},
            )
            return EXIT_OK
        self.event(
            "not_confirmed",
            f"the program that drove the forearm (PID {self.args.parent_pid}) died without closing it; torque "
            f"off NOT confirmed on {self.args.port} (read back: Torque Enable {values}): cut the servos' 5 V supply",
            level="error",
            torque_enable={str(k): v for k, v in read.items()},
        )
        return EXIT_NOT_CONFIRMED


def _ids(text: str) -> list[int]:
    ids = [int(t) for t in text.split(",") if t.strip()]
    if not ids or not all(0 <= i <= 252 for i in ids):
        raise argparse.ArgumentTypeError(f"servo ids must be 0..252, got {text!r}")
    return ids


def main(argv=None) -> int:
    # Our own session already keeps terminal signals away; ignore them anyway, so a signal meant for the
    # parent's group can never take the backstop down with it.
    for sig in (signal.SIGINT, signal.SIGHUP, signal.SIGQUIT):
        signal.signal(sig, signal.SIG_IGN)
    p = argparse.ArgumentParser(prog="python -m glovity.devices.forearm.guardian", description=__doc__.split("\n")[0])
    p.add_argument("--parent-pid", type=int, required=True)
    p.add_argument("--fd", type=int, required=True, help="read end of the parent's pipe")
    p.add_argument("--port", required=True)
    p.add_argument("--baud", type=int, required=True)
    p.add_argument("--ids", type=_ids, required=True)
    p.add_argument("--timeout-s", type=float, default=2.0)
    p.add_argument("--rx-timeout-floor-ms", type=float, default=None)
    try:
        args = p.parse_args(argv)
    except SystemExit as exc:
        return EXIT_BAD_ARGS if exc.code else EXIT_OK
    run = _Run(args)
    # Import what acting needs now, while the parent is alive: after its death every millisecond counts.
    import dynamixel_sdk  # noqa: F401

    import glovity.devices.ports  # noqa: F401

    if not run.wait_for_parent():
        return EXIT_OK  # dismissed: a clean close, the bus is not ours to touch
    return run.act()


if __name__ == "__main__":
    code = main()
    try:
        sys.stderr.flush()
    except OSError:
        pass
    os._exit(code)  # the log is written and the port closed: skip the interpreter's teardown
