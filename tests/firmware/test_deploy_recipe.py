"""The `make deploy` recipe against the MicroPython unix port behind a pty pair.

A small bridge runs `micropython` with its stdin/stdout on one pty and hands
mpremote the other one, like a USB CDC port. The test runs `make deploy` itself
with PORT=<pty> and MPREMOTE_OPTS=resume (on the unix port mpremote's soft reset
would end the process). The last check is the one that matters on the glove:
while the real firmware loop is streaming binary frames, mpremote takes over
with no button press. micropython and mpremote are hard dependencies (host[dev]):
missing, the tests fail instead of skipping.
"""

from __future__ import annotations

import os
import select
import shutil
import subprocess
import sys
import termios
import threading
import time
import tty
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
MICROPYTHON = BIN / "micropython"
MPREMOTE = BIN / "mpremote"

pytestmark = [pytest.mark.micropython]


@pytest.fixture(autouse=True)
def _tools_installed():
    # A hard dependency: `make test` installs both (host[dev]); missing means a broken install, not a skip.
    missing = [str(p) for p in (MICROPYTHON, MPREMOTE) if not p.exists()]
    assert not missing, f"{', '.join(missing)} missing: run `make setup` (it installs host[dev])"


def _raw_with_isig(fd: int) -> None:
    """Raw bytes both ways, but Ctrl-C still raises SIGINT (as USB CDC raises KeyboardInterrupt).

    Only Ctrl-C: the quit and suspend characters are disabled, as on the glove,
    where 0x03 is the one byte the USB stack treats specially.
    """
    tty.setraw(fd, termios.TCSANOW)
    attrs = termios.tcgetattr(fd)
    attrs[3] |= termios.ISIG
    attrs[6][termios.VQUIT] = 0
    attrs[6][termios.VSUSP] = 0
    termios.tcsetattr(fd, termios.TCSANOW, attrs)


class PtyBridge:
    """micropython on pty A, the client (mpremote) on pty B, bytes copied between the masters."""

    def __init__(self, cwd: Path, micropypath: str):
        self.a_master, self.a_slave = os.openpty()
        self.b_master, self.b_slave = os.openpty()
        _raw_with_isig(self.a_slave)
        tty.setraw(self.b_slave, termios.TCSANOW)
        for fd in (self.a_master, self.b_master):
            os.set_blocking(fd, False)
        self.path = os.ttyname(self.b_slave)
        env = dict(os.environ, MICROPYPATH=micropypath)
        self.proc = subprocess.Popen(
            [str(MICROPYTHON), "-X", "heapsize=4M"],
            stdin=self.a_slave,
            stdout=self.a_slave,
            stderr=self.a_slave,
            cwd=cwd,
            env=env,
            start_new_session=False,
            preexec_fn=self._ctty,
        )
        self.tap = bytearray()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _ctty(self):
        # Own session with pty A as controlling terminal, so ISIG delivers SIGINT to micropython.
        import fcntl

        os.setsid()
        fcntl.ioctl(self.a_slave, termios.TIOCSCTTY, 0)

    def _run(self):
        while not self._stop.is_set():
            r, _, _ = select.select([self.a_master, self.b_master], [], [], 0.05)
            for fd in r:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    continue
                other = self.b_master if fd == self.a_master else self.a_master
                if fd == self.a_master:
                    with self._lock:
                        self.tap.extend(data)
                        if len(self.tap) > 1 << 20:
                            del self.tap[: len(self.tap) - (1 << 19)]
                try:
                    os.write(other, data)
                except (BlockingIOError, OSError):
                    pass  # nobody reads pty B: drop, like a USB device with no host

    def type(self, text: str | bytes) -> None:
        """Type into the REPL as a terminal user would (or send host frames)."""
        os.write(self.a_master, text.encode() if isinstance(text, str) else text)

    def snapshot(self) -> bytes:
        with self._lock:
            return bytes(self.tap)

    def take_tap(self) -> bytes:
        with self._lock:
            d = bytes(self.tap)
            self.tap.clear()
            return d

    def close(self):
        self._stop.set()
        self._t.join(2)
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(5)
        for fd in (self.a_master, self.a_slave, self.b_master, self.b_slave):
            try:
                os.close(fd)
            except OSError:
                pass


def make_deploy(port: str) -> subprocess.CompletedProcess:
    """`make deploy` itself, on `port`; `resume` because the unix port would end on a soft reset."""
    return subprocess.run(
        ["make", "-s", "deploy", f"PORT={port}", "MPREMOTE_OPTS=resume"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=180,
    )


def _stage_sim(dst: Path) -> None:
    """glovefw_sim (not deployed) plus a precompiled glovefw for the first streaming run."""
    subprocess.run(
        [sys.executable, str(REPO / "firmware/tools/build.py"), "--out", str(dst / "pre")],
        check=True,
        capture_output=True,
    )
    shutil.copytree(REPO / "firmware/glovefw_sim", dst / "sim/glovefw_sim")


def _frames(data: bytes) -> list[bytes]:
    sys.path.insert(0, str(REPO / "firmware"))
    from glovefw.link import cobs_decode, crc16

    out = []
    for chunk in data.split(b"\x00"):
        b = bytearray(chunk)
        m = cobs_decode(b, len(b)) if b else -1
        if m >= 6:
            c = crc16(b, m - 2)
            if b[m - 2] == (c & 0xFF) and b[m - 1] == (c >> 8):
                out.append(bytes(b[:m]))
    return out


def _start_streaming(bridge: PtyBridge) -> None:
    """Type the start command into the friendly REPL (as main.py would run it); retry if the REPL was busy."""
    states = 0
    for _attempt in range(3):
        bridge.take_tap()
        bridge.type("\x02")  # leave the raw REPL if an earlier mpremote left it there
        time.sleep(0.3)
        bridge.type("\r\nimport glovefw_sim.unixglove as g; g.main('slow_flexion')\r")
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and states < 20:
            time.sleep(0.2)
            states = sum(1 for f in _frames(bridge.snapshot()) if f[1] == 1)
        if states >= 20:
            return
    assert states >= 20, f"the firmware loop is not streaming STATE frames:\n{bridge.take_tap()[-600:]!r}"


def _mpremote(args: list[str], timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def glove(tmp_path):
    dev = tmp_path / "device"  # the "flash" of the emulated glove (micropython's cwd)
    dev.mkdir()
    _stage_sim(tmp_path)
    path = os.pathsep.join([str(dev / "lib"), str(tmp_path / "pre/lib"), str(tmp_path / "sim"), ".frozen"])
    b = PtyBridge(dev, path)
    time.sleep(0.3)
    yield b, dev
    b.close()


def test_deploy_recipe_copies_the_build_onto_a_streaming_glove_and_mpremote_takes_over(glove):
    bridge, dev = glove
    _start_streaming(bridge)  # like main.py running on a powered glove
    r = make_deploy(bridge.path)
    assert r.returncode == 0, f"make deploy failed:\n{r.stdout}\n{r.stderr}"
    assert f"connect {bridge.path} resume cp -r build/device/lib" in r.stderr  # the recipe's own line (set -x)
    built = sorted(p.name for p in (REPO / "build/device/lib/glovefw").glob("*.mpy"))
    got = sorted(p.name for p in (dev / "lib/glovefw").glob("*.mpy"))
    assert got == built and "app.mpy" in got and "board.mpy" in got
    assert (dev / "main.py").read_text() == (REPO / "firmware/main.py").read_text()

    # The deployed .mpy files run: stream from them, then take over again.
    _start_streaming(bridge)
    r = _mpremote(
        [
            str(MPREMOTE),
            "connect",
            bridge.path,
            "resume",
            "exec",
            "import glovefw.app; print('deployed', glovefw.app.FW_VERSION)",
        ]
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "deployed" in r.stdout


def test_mpremote_exec_takes_over_a_streaming_glove_without_a_button_press(glove):
    bridge, dev = glove
    _start_streaming(bridge)
    r = _mpremote([str(MPREMOTE), "connect", bridge.path, "resume", "exec", "print(1)"])
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.strip().splitlines()[-1] == "1"


def test_streaming_firmware_on_micropython_answers_host_commands(glove):
    """Host frames reach the real loop through MicroPython's stdin (select.poll + readinto)."""
    from glovity.protocol import codec

    bridge, dev = glove
    _start_streaming(bridge)
    dec = codec.StreamDecoder()
    bridge.take_tap()
    for token in (0x0303, 0x1234):  # 0x03 bytes in a field are escaped on the wire
        bridge.type(codec.encode_command("PING", token & 0xFF, {"token": token}))
    bridge.type(codec.encode_command("HAPTICS", 9, {"thumb": 255, "index": 3, "middle": 0, "ring": 0, "little": 0}))
    got, duties = set(), None
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not (len(got) == 2 and duties):
        time.sleep(0.2)
        for d in dec.feed(bridge.take_tap()):
            if d.name == "VERSION":
                got.add(d.as_dict()["token"])
            elif d.name == "STATE" and d.as_dict()["erm_thumb"] == 255:
                duties = (d.as_dict()["erm_thumb"], d.as_dict()["erm_index"])
    assert got == {0x0303, 0x1234}
    assert duties == (255, 3)
    assert bridge.proc.poll() is None  # no frame interrupted or killed the firmware


def test_make_deploy_and_repl_find_the_glove_by_its_usb_id_unless_port_is_given():
    for target in ("deploy", "repl"):
        auto = subprocess.run(["make", "-n", target], cwd=REPO, capture_output=True, text=True, timeout=60).stdout
        assert "firmware/tools/find_glove.py" in auto and "connect auto" not in auto, auto
        given = subprocess.run(
            ["make", "-n", target, "PORT=/dev/ttyGLOVE"], cwd=REPO, capture_output=True, text=True, timeout=60
        ).stdout
        assert "port='/dev/ttyGLOVE'" in given and "find_glove" not in given, given


def test_find_glove_picks_the_one_303a_4001_device_and_names_the_fix_otherwise(monkeypatch, capsys):
    import importlib.util
    from types import SimpleNamespace

    import serial.tools.list_ports as lp

    spec = importlib.util.spec_from_file_location("find_glove", REPO / "firmware/tools/find_glove.py")
    fg = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fg)

    def dev(path, vid, pid, serial_number):
        return SimpleNamespace(device=path, vid=vid, pid=pid, serial_number=serial_number)

    u2d2 = dev("/dev/ttyUSB0", 0x0403, 0x6014, "FT1")
    glove = dev("/dev/ttyACM0", 0x303A, 0x4001, "G1")
    cases = [
        ([u2d2, glove], 0, "/dev/ttyACM0"),
        ([u2d2], 2, "no glove found: no USB serial port with VID:PID 303a:4001"),
        ([glove, dev("/dev/ttyACM1", 0x303A, 0x4001, "G2")], 2, "more than one adapter could be the glove"),
    ]
    for ports, rc, text in cases:
        monkeypatch.setattr(lp, "comports", lambda ports=ports: ports)
        assert fg.main() == rc
        out, err = capsys.readouterr()
        assert text in (out if rc == 0 else err)
        if rc:
            assert "make deploy PORT=/dev/ttyACM0" in err and len(err.strip().splitlines()) == 1
