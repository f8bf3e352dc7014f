"""The whole rig on its twins: both feedback paths at once, with no hardware.

Each twin runs in its own process (`glovity twin <device>`), as a device sits
behind its own USB adapter, and the host side is exactly what runs on the rig:
GloveLink -> retargeting -> RH56 (hand path, with force -> ERM haptics back to
the glove) and FT300 -> tare/filter/Eq. 1-2 -> four XL330 (wrench path).
The FT300 twin runs in-process because its wrench comes from a scripted
contact (the contact world arrives with the arm twin).
"""

from __future__ import annotations

import json
import logging
import os
import select
import subprocess
import sys
import time
from contextlib import ExitStack
from dataclasses import dataclass

from glovity.errors import DeviceError

log = logging.getLogger(__name__)


@dataclass
class TwinProcess:
    device: str
    proc: subprocess.Popen
    info: dict

    @property
    def port(self) -> str:
        return self.info["port"]

    def stop(self, timeout_s: float = 5.0) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)


def start_twin_process(device: str, args: list[str] | None = None, timeout_s: float = 20.0) -> TwinProcess:
    """Run `glovity twin DEVICE ARGS...` and wait for its JSON line."""
    cmd = [sys.executable, "-m", "glovity", "twin", device, *(args or [])]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1")
    )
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
        proc.kill()
        err = proc.stderr.read() if proc.stderr else ""
        raise DeviceError(f"twin {device} did not start ({' '.join(cmd)}): {err.strip()[-400:]}")
    return TwinProcess(device, proc, json.loads(line))


class Rig:
    """Both paths on twins; `start()`, `status()`, `stop()` (also a context manager)."""

    def __init__(self, glove_motion: str = "demo", loop_hz: int = 100, hand_object: str = "card"):
        self.glove_motion = glove_motion
        self.loop_hz = loop_hz
        self.hand_object = hand_object
        self._stack = ExitStack()
        self.twins: dict[str, TwinProcess] = {}
        self.glove = self.hand_path = self.wrench_path = self.ft = self.forearm = None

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

        s = self._stack
        try:
            for dev, args in (
                ("glove", ["--motion", self.glove_motion, "--loop-hz", str(self.loop_hz)]),
                ("rh56", ["--object", self.hand_object]),
                ("forearm", ["--return-delay-time", "0"]),
            ):
                tp = start_twin_process(dev, args)
                self.twins[dev] = tp
                s.callback(tp.stop)
            # Hand path: glove -> retarget -> RH56, and RH56 forces -> glove ERMs.
            self.glove = GloveLink(GloveLinkConfig(port=self.twins["glove"].port))
            s.callback(self.glove.close)
            self.glove.connect()
            hand = RH56(RH56Config(port=self.twins["rh56"].port))
            s.callback(hand.close)
            hand.connect()
            pcfg = HandPathConfig()
            cal = load_calibration(self.glove.glove_id) or RetargetCalibration(glove_id=self.glove.glove_id)
            self.hand_path = HandPath(
                self.glove, HandBus(hand, pcfg.bus), Retargeter(load_profile(pcfg.profile), cal, pcfg.cutoff_hz), pcfg
            )
            s.enter_context(self.hand_path)
            # Wrench path: FT300 -> filter -> Eq. 1-2 -> forearm servos.
            ftt = s.enter_context(FT300Twin(wrench_fn=scripted_contact, noise_force_n=0.05))
            self.ft = s.enter_context(FT300(FT300Config(port=ftt.path)))
            self.forearm = s.enter_context(
                Forearm(
                    ForearmConfig(
                        port=self.twins["forearm"].port,
                        device_id="twin",
                        rx_timeout_floor_ms=250.0,
                        bus_watchdog_ms=min_watchdog_ms(250.0),  # one late reply must not trip it
                    )
                )
            )
            map_cfg = load_map_config()
            neutral, lo, hi = combined_limits(map_cfg, self.forearm)
            self.wrench_path = WrenchPath(
                self.ft,
                self.forearm,
                WrenchMapper(map_cfg.with_servo_limits(neutral, lo, hi)),
                DynamicWindowFilter(map_cfg.filter),
            )
            s.enter_context(self.wrench_path)
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Paths stop first (ERMs off, servos neutral and torque off), then drivers, then twins."""
        self._stack.close()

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
        }


def _v(x, fmt="{:7.1f}"):
    if x is None:
        return "-"
    if isinstance(x, (list, tuple)):
        return " ".join(fmt.format(v) if v is not None else "   -" for v in x)
    return fmt.format(x)


def render(st: dict, t_s: float) -> str:
    g, h, w, s = st["glove"], st["hand"], st["wrench"], st["glove_state"]
    lines = [f"Glovity rig on twins   t = {t_s:5.1f} s   (Ctrl-C to stop: ERMs off, servos neutral, torque off)", ""]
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
