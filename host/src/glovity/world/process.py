"""`glovity twin world` in a process of its own, from Python: the runtime's (and the tests') launcher.

    tw = WorldTwinProcess(["--task", "page-flip", "--operator", "page-flip", "--seed", "3"])
    tw.info                      # the start-up line: ports, channels, tracker alignment, operator
    tw.wait_operator(90.0)       # the {"event": "operator", ...} result line, or None
    tw.statuses[-1]              # the newest {"event": "status", ...} line
    tw.stop()                    # SIGTERM, wait; returns the {"event": "stopped", ...} line

Its stdout is drained on a thread (status lines would otherwise fill the pipe and stall the twin);
its stdin is a pipe held by this process, so the twin exits when this process goes away (even on
SIGKILL: the pipe closes). `control()` sends one control request on that pipe; the reply arrives as an
event line (prefer `world.channels.ControlClient` on the control socket, which answers in order).
"""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import threading
import time

from glovity.errors import DeviceError


class WorldTwinProcess:
    """`glovity twin world ARGS` in its own process; its stdout lines are drained on a thread."""

    def __init__(self, args: list[str], timeout_s: float = 60.0) -> None:
        # the twins stand for devices with their own processors: realtime priority unless ARGS say otherwise
        # (host.WorldTwinConfig.priority; refused without the privilege: it runs as it can)
        prio = [] if "--priority" in args else ["--priority", "realtime"]
        cmd = [sys.executable, "-m", "glovity", "twin", "world", "--address", "auto", "--print-hz", "1", *prio, *args]
        self.proc = subprocess.Popen(
            cmd,
            stdin=subprocess.PIPE,  # the twin exits when this process goes away (the pipe closes)
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
        self.events: list[dict] = []
        self.statuses: list[dict] = []
        deadline = time.monotonic() + timeout_s
        line = ""
        while time.monotonic() < deadline and not line:
            r, _, _ = select.select([self.proc.stdout], [], [], 0.2)
            if r:
                line = self.proc.stdout.readline()
            elif self.proc.poll() is not None:
                break
        if not line:
            self.proc.kill()
            raise DeviceError(f"glovity twin world did not start ({' '.join(cmd)}): {self.proc.stderr.read()[-2000:]}")
        self.info = json.loads(line)
        self._stderr: list[str] = []
        threading.Thread(target=self._drain, daemon=True).start()
        threading.Thread(target=self._drain_err, daemon=True).start()

    def _drain(self) -> None:
        for line in self.proc.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            if msg.get("event") == "status":
                self.statuses.append(msg)
            else:
                self.events.append(msg)

    def _drain_err(self) -> None:
        for line in self.proc.stderr:
            self._stderr.append(line)

    def operator_result(self) -> dict | None:
        for e in self.events:
            if e.get("event") == "operator":
                return e
        return None

    def wait_operator(self, timeout_s: float) -> dict | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            r = self.operator_result()
            if r is not None:
                return r
            if self.proc.poll() is not None:
                return None
            time.sleep(0.1)
        return None

    def stop(self) -> dict | None:
        """SIGTERM, wait, and return the twin's last {"event": "stopped"} line."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        time.sleep(0.2)
        for e in reversed(self.events):
            if e.get("event") == "stopped":
                return e
        return None

    @property
    def stderr(self) -> str:
        return "".join(self._stderr)

    def control(self, msg: dict) -> None:
        """Send one control request on the twin's stdin (its reply comes as a line in `events`)."""
        self.proc.stdin.write(json.dumps(msg) + "\n")
        self.proc.stdin.flush()
