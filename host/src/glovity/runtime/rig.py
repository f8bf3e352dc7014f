"""The whole rig on its twins: both feedback paths at once, with no hardware.

Each twin runs in its own process (`glovity twin <device>`), as a device sits
behind its own USB adapter, and the host side is exactly what runs on the rig:
GloveLink -> retargeting -> RH56 (hand path, with force -> ERM haptics back to
the glove) and FT300 -> tare/filter/Eq. 1-2 -> four XL330 (wrench path).
The FT300 twin runs in-process because its wrench comes from a scripted
contact (the contact world arrives with the arm twin).
"""

from __future__ import annotations

import ctypes
import json
import logging
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field

from glovity.errors import DeviceError

log = logging.getLogger(__name__)

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """The twin gets SIGTERM when the process that started it dies, even by SIGKILL (Linux)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


@dataclass
class TwinProcess:
    device: str
    proc: subprocess.Popen
    info: dict
    stderr: object = None  # a temporary file: a pipe nobody reads could fill and stall the twin
    stopped: bool = False  # stop() was called (a twin that exits on its own has died)

    @property
    def port(self) -> str:
        return self.info["port"]

    @property
    def pid(self) -> int:
        return self.proc.pid

    def stderr_tail(self, n: int = 400) -> str:
        f = self.stderr
        if f is None:
            return ""
        try:
            f.flush()
            f.seek(0)
            return f.read().decode("utf-8", "replace").strip()[-n:]
        except (OSError, ValueError):
            return ""

    def died(self) -> str | None:
        """Why the twin is gone although nobody stopped it (None while it runs)."""
        rc = self.proc.poll()
        if rc is None or self.stopped:
            return None
        tail = self.stderr_tail()
        return f"twin {self.device} (pid {self.pid}) exited with code {rc}" + (f": {tail}" if tail else "")

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGTERM, then SIGKILL after timeout_s; returns the exit code."""
        self.stopped = True
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        return self.proc.returncode


def start_twin_process(device: str, args: list[str] | None = None, timeout_s: float = 20.0) -> TwinProcess:
    """Run `glovity twin DEVICE ARGS...` and wait for its JSON line."""
    cmd = [sys.executable, "-m", "glovity", "twin", device, *(args or [])]
    err = tempfile.TemporaryFile()
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=err,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        preexec_fn=_die_with_parent,
    )
    tp = TwinProcess(device, proc, {}, err)
    deadline = time.monotonic() + timeout_s
    line = ""
    while time.monotonic() < deadline:
        r, _, _ = select.select([proc.stdout], [], [], 0.2)
        if r:
            line = proc.stdout.readline()
            break
        if proc.poll() is not None:
            break
    if not line:
        tp.stop()
        raise DeviceError(f"twin {device} did not start ({' '.join(cmd)}): {tp.stderr_tail()}")
    tp.info = json.loads(line)
    return tp


@dataclass
class SafeReport:
    """What stopping the rig read back from the devices, and every step that failed."""

    erm_duty: tuple[float, ...] | None = None  # applied duty in the glove's STATE after haptics off
    forearm: object = None  # devices.forearm.bus.SafeReadback: Torque Enable and position of every servo
    twin_exit: dict[str, int | None] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)

    @property
    def at_neutral(self) -> bool | None:
        fa = self.forearm
        if fa is None or any(sv.at_neutral is None for sv in fa.servos):
            return None
        return fa.at_neutral


class Rig:
    """Both paths on twins; `start()`, `status()`, `stop()` (also a context manager)."""

    def __init__(self, glove_motion: str = "demo", loop_hz: int = 100, hand_object: str = "card"):
        self.glove_motion = glove_motion
        self.loop_hz = loop_hz
        self.hand_object = hand_object
        self.twins: dict[str, TwinProcess] = {}
        self.glove = self.hand = self.hand_path = self.wrench_path = self.ft = self.ft_twin = self.forearm = None
        self.report: SafeReport | None = None

    def start(self) -> Rig:
        from glovity.devices.forearm.bus import Forearm, ForearmConfig, min_watchdog_ms
        from glovity.devices.ft300 import FT300, FT300Config
        from glovity.devices.ft300.twin import FT300Twin, scripted_contact
        from glovity.devices.glove.link import GloveLink, GloveLinkConfig
        from glovity.devices.rh56.bus import HandBus
        from glovity.devices.rh56.driver import RH56, RH56Config
        from glovity.paths.hand_path import HandPathConfig
        from glovity.runtime.hand import HandPath
        from glovity.paths.retarget import RetargetCalibration, Retargeter, load_calibration, load_profile
        from glovity.paths.wrench_filter import DynamicWindowFilter
        from glovity.paths.wrench_map import WrenchMapper, combined_limits, load_map_config
        from glovity.runtime.wrench import WrenchPath

        try:
            for dev, args in (
                ("glove", ["--motion", self.glove_motion, "--loop-hz", str(self.loop_hz)]),
                ("rh56", ["--object", self.hand_object]),
                ("forearm", ["--return-delay-time", "0"]),
            ):
                self.twins[dev] = start_twin_process(dev, args)
            # Hand path: glove -> retarget -> RH56, and RH56 forces -> glove ERMs.
            self.glove = GloveLink(GloveLinkConfig(port=self.twins["glove"].port))
            self.glove.connect()
            self.hand = RH56(RH56Config(port=self.twins["rh56"].port))
            self.hand.connect()
            pcfg = HandPathConfig()
            cal = load_calibration(self.glove.glove_id) or RetargetCalibration(glove_id=self.glove.glove_id)
            path = HandPath(
                self.glove,
                HandBus(self.hand, pcfg.bus),
                Retargeter(load_profile(pcfg.profile), cal, pcfg.cutoff_hz),
                pcfg,
            )
            path.__enter__()
            self.hand_path = path
            # Wrench path: FT300 -> filter -> Eq. 1-2 -> forearm servos.
            self.ft_twin = FT300Twin(wrench_fn=scripted_contact, noise_force_n=0.05)
            self.ft_twin.start()
            self.ft = FT300(FT300Config(port=self.ft_twin.path))
            self.ft.connect()
            # The forearm twin is another process: on a loaded machine its reply can be late.
            self.forearm = Forearm(
                ForearmConfig(
                    port=self.twins["forearm"].port,
                    device_id="twin",
                    rx_timeout_floor_ms=400.0,
                    bus_watchdog_ms=min_watchdog_ms(400.0),  # one late reply must not trip it (800 ms)
                )
            )
            self.forearm.connect()
            map_cfg = load_map_config()
            neutral, lo, hi = combined_limits(map_cfg, self.forearm)
            self.wrench_path = WrenchPath(
                self.ft,
                self.forearm,
                WrenchMapper(map_cfg.with_servo_limits(neutral, lo, hi)),
                DynamicWindowFilter(map_cfg.filter),
            )
            self.wrench_path.start()
        except BaseException:
            self.stop()
            raise
        return self

    # -- watching ------------------------------------------------------------------------------------
    def problems_now(self) -> list[str]:
        """Twins that died (a twin process or the in-process FT300 twin) while the rig runs."""
        out = [why for tp in self.twins.values() if (why := tp.died())]
        err = getattr(self.ft_twin, "error", None)
        if err is not None:
            out.append(f"twin ft300 (in-process) failed: {err}")
        return out

    def health(self) -> dict[str, dict]:
        """Each driver's health snapshot (drivers with a `health` property; read it before stop())."""
        out = {}
        for name, dev in (("glove", self.glove), ("rh56", self.hand), ("ft300", self.ft), ("forearm", self.forearm)):
            h = getattr(dev, "health", None)
            if h is not None:
                out[name] = h.snapshot().as_dict()
        return out

    def unrecovered(self) -> list[str]:
        """Devices that are lost or faulted now and did not come back (before stop())."""
        from glovity.runtime.readback import unrecovered

        out = unrecovered(self.glove, self.hand, self.ft, self.forearm)
        if self.hand_path is not None:
            h = self.hand_path.status()
            if h["hand_lost"] or h["holding"]:
                port = self.twins["rh56"].port if "rh56" in self.twins else "?"
                out.append(f"RH56 on {port}: {'lost' if h['hand_lost'] else 'holding after a fault'}: {h['fault']}")
        if self.wrench_path is not None and self.wrench_path.fault is not None:
            out.append(f"wrench path: {self.wrench_path.fault}")
        return list(dict.fromkeys(out))

    # -- stopping: make every device safe, and read back that it is ----------------------------------
    def stop(self) -> SafeReport:
        """Paths stop first (ERMs off, servos neutral), the forearm goes to neutral with torque off, then
        the drivers close and the twins stop. Each safe state is read back from the device; every step
        runs even when an earlier one failed. Safe to call twice (returns the first report)."""
        if self.report is not None:
            return self.report
        rep = SafeReport()
        self.report = rep

        def step(what: str, fn):
            try:
                return fn()
            except Exception as exc:  # noqa: BLE001 - every step runs; the failure is reported
                rep.problems.append(f"{what} failed: {type(exc).__name__}: {exc}")
                log.debug("%s failed", what, exc_info=True)
                return None

        from glovity.runtime.readback import glove_erms_after_off

        if self.hand_path is not None:
            step("stopping the hand path (ERMs off)", self.hand_path.stop)
        if self.glove is not None and self.glove.is_connected:
            rep.erm_duty = step("reading the glove's applied ERM duty", lambda: glove_erms_after_off(self.glove))
            if rep.erm_duty is None or any(rep.erm_duty):
                seen = "no STATE frame" if rep.erm_duty is None else " ".join(f"{d:.2f}" for d in rep.erm_duty)
                rep.problems.append(f"glove on {self.glove.port}: ERMs not confirmed off (read back: {seen})")
        if self.wrench_path is not None:
            step("stopping the wrench path (servos to neutral)", self.wrench_path.stop)
        if self.forearm is not None:
            fa = self.forearm
            step("forearm neutral and torque off", fa.close)  # the driver reads every servo back
            rep.forearm = fa.last_readback
            if fa.safe_error is not None:
                rep.problems.append(str(fa.safe_error))
            elif rep.forearm is None:
                rep.problems.append(f"forearm on {fa.port}: nothing was read back, so safe is not confirmed")
        for what, dev in (("FT300", self.ft), ("RH56", self.hand), ("glove", self.glove)):
            if dev is not None:
                step(f"closing the {what}", dev.close)
        if self.ft_twin is not None:
            step("stopping the FT300 twin", self.ft_twin.stop)
        for dev, tp in self.twins.items():
            why = tp.died()
            if why:
                rep.problems.append(why)
            rep.twin_exit[dev] = step(f"stopping twin {dev}", tp.stop)
        return rep

    def __enter__(self) -> Rig:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def status(self) -> dict:
        g = self.glove.stats
        h = self.hand_path.status()
        w = self.wrench_path.stats()
        state = self.glove.latest()
        return {
            "glove": {k: g[k] for k in ("port", "rate_hz", "states", "drops", "crc_errors", "gaps", "stale", "health")},
            "glove_state": None if state is None else state.as_dict(),
            "hand": {
                "port": self.twins["rh56"].port,
                "command": h["command"],
                "angles": h["angles"],
                "forces_g": h["forces_g"],
                "erm_duty": h["erm_duty"],
                "haptics_hz": h["haptics_hz"],
                "write_hz": h.get("bus_write_hz"),
                "force_read_hz": h.get("bus_force_read_hz"),
                "writes": h.get("bus_writes"),
                "fault": h["fault"],
                "hand_lost": h["hand_lost"],
                "health": h["hand_health"],
                "losses": h["hand_losses"],
                "recoveries": h["hand_recoveries"],
            },
            "wrench": {
                "ft_port": self.ft.port,
                "forearm_port": self.forearm.port,
                **{
                    k: w[k]
                    for k in (
                        "samples",
                        "rate_hz",
                        "latency_p50_ms",
                        "latency_p99_ms",
                        "stale",
                        "stale_events",
                        "wrench",
                        "command_deg",
                        "fault",
                    )
                },
            },
            "twins": {d: {"pid": tp.pid, "alive": tp.proc.poll() is None} for d, tp in self.twins.items()},
            "health": self.health(),
        }


def run_problems(st: dict) -> list[str]:
    """What a finished run's status says went wrong (no data on a path, dropped frames)."""
    g, h, w = st["glove"], st["hand"], st["wrench"]
    out = []
    if not g["states"]:
        out.append(f"glove on {g['port']}: no state frame arrived")
    if g["drops"]:
        out.append(f"glove on {g['port']}: {g['drops']} frames dropped ({g['crc_errors']} CRC errors)")
    if not h["writes"]:
        out.append(f"RH56 on {h['port']}: no angle command was written")
    if not w["samples"]:
        out.append(f"FT300 on {w['ft_port']}: no frame was mapped to the forearm")
    return out


def summary_lines(st: dict, rep: SafeReport, loop_hz: int, peak_force_g, peak_duty) -> list[str]:
    """The demo's summary: rates per path, then what was read back from each device after stopping."""
    g, h, w = st["glove"], st["hand"], st["wrench"]
    p50, p99 = w["latency_p50_ms"], w["latency_p99_ms"]
    lat = "-" if p50 is None else f"{p50:.3f}/{p99:.3f} ms"
    lines = [
        "summary",
        f"  glove    {g['states']} state frames at {g['rate_hz']} Hz (configured {loop_hz}), "
        f"drops {g['drops']} (crc {g['crc_errors']}), gaps {g['gaps']}",
        f"  hand     {h['writes']} angle writes at {h['write_hz']} Hz, force reads {h['force_read_hz']} Hz, "
        f"haptics {h['haptics_hz']} Hz; peak fingertip force (g) {list(peak_force_g)}; "
        f"peak ERM duty {[round(d, 2) for d in peak_duty]}",
        f"  wrench   {w['samples']} FT frames mapped at {w['rate_hz']} Hz, latency p50/p99 {lat}, "
        f"stale events {w['stale_events']}",
    ]
    for dev, snap in st.get("health", {}).items():
        lines.append(
            f"  {dev:8} health {snap['state']}: lost {snap['losses']}x, recovered {snap['recoveries']}x, "
            f"faults {snap['faults']}" + (f" ({snap['last_problem']})" if snap["last_problem"] else "")
        )
    lines.append("  read back after stopping:")
    if rep.erm_duty is None:
        lines.append("    glove ERMs   no STATE frame after the ERMs were turned off: NOT confirmed off")
    else:
        duty = " ".join(f"{d:.2f}" for d in rep.erm_duty)
        lines.append(
            f"    glove ERMs   applied duty {duty} (glove STATE){'' if not any(rep.erm_duty) else ': NOT off'}"
        )
    fa = rep.forearm
    if fa is None:
        lines.append("    servos       not read back (the forearm was not connected)")
    else:
        te = " ".join("-" if sv.torque_enable is None else str(sv.torque_enable) for sv in fa.servos)
        pos = " ".join("-" if sv.present_deg is None else f"{sv.present_deg:.1f}" for sv in fa.servos)
        neutral = " ".join(f"{sv.neutral_deg:.1f}" for sv in fa.servos)
        where = {True: "at neutral", False: "NOT at neutral", None: "position unknown"}[rep.at_neutral]
        lines.append(f"    servos       Torque Enable {te}; present {pos} deg, {where} ({neutral} deg)")
    if rep.twin_exit:
        codes = ", ".join(f"{d} {rc}" for d, rc in rep.twin_exit.items())
        lines.append(f"    twins        stopped (exit codes: {codes})")
    return lines


def _v(x, fmt="{:7.1f}"):
    if x is None:
        return "-"
    if isinstance(x, (list, tuple)):
        return " ".join(fmt.format(v) if v is not None else "   -" for v in x)
    return fmt.format(x)


def render(st: dict, t_s: float) -> str:
    g, h, w, s = st["glove"], st["hand"], st["wrench"], st["glove_state"]
    lines = [
        f"Glovity rig on twins   t = {t_s:5.1f} s   (Ctrl-C or SIGTERM stops: ERMs off, servos neutral, torque off)",
        "",
    ]
    lines.append(
        f"GLOVE   {g['port']}  {g['rate_hz']:6.1f} Hz  frames {g['states']}  drops {g['drops']}  "
        f"gaps {g['gaps']}  {'STALE' if g['stale'] else 'live'}"
    )
    if s:
        b = s["bend_deg"]
        lines.append(
            f"        bend index {b['index']:6.1f}  middle {b['middle']:6.1f}  ring {b['ring']:6.1f}  "
            f"little {b['little']:6.1f}  thumb {s['thumb_bend_deg']:6.1f}/{s['thumb_rot_deg']:6.1f} deg  "
            f"pinch {s['pinch']:4.2f}"
        )
        lines.append("        ERM duty on the glove " + _v(list(s["erm_duty"].values()), "{:4.2f}"))
    lines.append("")
    lines.append(
        f"HAND    {h['port']}  writes {_v(h['write_hz'])} Hz  force reads {_v(h['force_read_hz'])} Hz  "
        f"haptics {_v(h['haptics_hz'])} Hz  {'FAULT ' + str(h['fault']) if h['fault'] else ''}"
    )
    lines.append("        DOF          little  ring middle index t.bend t.rot")
    lines.append("        command      " + _v(h["command"], "{:6}"))
    lines.append("        actual       " + _v(h["angles"], "{:6}"))
    lines.append("        force g      " + _v(h["forces_g"], "{:6}"))
    lines.append("")
    lat = "-" if w["latency_p50_ms"] is None else f"{w['latency_p50_ms']:.2f}/{w['latency_p99_ms']:.2f} ms"
    lines.append(
        f"WRENCH  FT {w['ft_port']} -> forearm {w['forearm_port']}  {w['rate_hz']:6.1f} Hz  "
        f"latency p50/p99 {lat}  {'STALE' if w['stale'] else 'live'}"
    )
    lines.append("        wrench N,N*m " + _v(w["wrench"], "{:7.2f}"))
    lines.append("        servos deg   " + _v(w["command_deg"], "{:7.1f}"))
    return "\n".join(lines)
