"""`glovity wrench run` as a function: open the FT300 and the forearm, run the wrench path, leave safe, report.

The CLI only parses arguments and prints; everything that decides safety or the
exit code is here:

- devices are opened exclusively (a second run on the same bus is refused,
  naming the first one's PID) and report their health; the path goes to its
  safe state while either is not OK and comes back when both are;
- on the way out (end of --duration-s, Ctrl-C, SIGTERM, a fault) the path stops,
  the forearm goes to neutral and torque off, and both are read back from the
  servos (`Forearm.read_back_safe`): the summary prints what was read, never a
  fixed sentence;
- exit code: 1 when a device was lost and not recovered, faulted, or was not
  left safe (the summary names which), else 130 after Ctrl-C/SIGTERM, else 0.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from glovity.paths.tare import SENSOR_DOWN_RPY_DEG

log = logging.getLogger(__name__)


@dataclass
class WrenchRunOptions:
    ft_port: str | None = None
    forearm_port: str | None = None
    config: str | None = None  # mapping config file (+ optional [forearm] and [path] sections)
    twin: bool = False  # in-process FT300 and forearm twins with a scripted contact
    baud: int | None = None
    tare_file: str | None = None
    no_tare: bool = False
    orientation_rpy_deg: tuple[float, float, float] = SENSOR_DOWN_RPY_DEG
    duration_s: float | None = None  # None: until Ctrl-C
    print_hz: float = 10.0

    MAX_DURATION_S = 7 * 24 * 3600.0

    def validate(self) -> None:
        """The domain checks of the options (ConfigError naming the option, the value and the range)."""
        import math

        from glovity.errors import ConfigError

        rpy = self.orientation_rpy_deg
        if len(rpy) != 3 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in rpy):
            raise ConfigError(f"--orientation-rpy-deg: needs three finite angles (roll, pitch, yaw), got {rpy!r}")
        if self.duration_s is not None and not (
            isinstance(self.duration_s, (int, float)) and 0.0 < self.duration_s <= self.MAX_DURATION_S
        ):
            raise ConfigError(
                f"--duration-s: {self.duration_s!r} is out of range (allowed: 0..{self.MAX_DURATION_S:g} s, not 0)"
            )
        if not (isinstance(self.print_hz, (int, float)) and 0.1 <= self.print_hz <= 100.0):
            raise ConfigError(f"--print-hz: {self.print_hz!r} is out of range (allowed: 0.1..100 Hz)")


@dataclass
class WrenchRunResult:
    exit_code: int
    summary: list[str]
    interrupted: bool = False
    devices: dict = field(default_factory=dict)  # device -> HealthSnapshot.as_dict() before closing
    readback: dict | None = None  # SafeReadback.as_dict()
    safe_events: list[dict] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {
            "exit_code": self.exit_code,
            "interrupted": self.interrupted,
            "summary": self.summary,
            "devices": self.devices,
            "readback": self.readback,
            "safe_events": self.safe_events,
        }


def _row(t0: float, path, fa, ft) -> dict:
    st = path.stats()
    status = fa.last_status
    fts = ft.stats
    return {
        "t_s": round(time.monotonic() - t0, 3),
        **st,
        "present_deg": None if status is None else [round(float(x), 2) for x in status.position_deg],
        "current_ma": None if status is None else [round(float(x), 1) for x in status.current_ma],
        "temperature_c": None if status is None else [float(x) for x in status.temperature_c],
        "ft_rate_hz": round(fts["rate_hz"], 2),
        "ft_crc_errors": fts["crc_errors"],
        "ft_restarts": fts["restarts"],
    }


def wrench_run_config(opts: WrenchRunOptions):
    """The rig config of `glovity wrench run`: the FT300 -> forearm subset (checked entirely)."""
    from glovity.config import to_mapping
    from glovity.paths.wrench_path import load_run_config
    from glovity.runtime.rig_config import rig_config_from_mapping

    opts.validate()
    map_cfg, fa_section, path_cfg = load_run_config(opts.config)
    fa_section = dict(fa_section)
    if opts.baud is not None:
        fa_section["baud"] = opts.baud
    if opts.twin:
        from glovity.devices.forearm.bus import min_watchdog_ms

        fa_section.setdefault("device_id", "twin")
        # the in-process twin shares the GIL with the SDK's busy-polling reader: patient replies, and a
        # Bus Watchdog long enough that one late reply does not trip it
        fa_section.setdefault("rx_timeout_floor_ms", 250.0)
        fa_section.setdefault("bus_watchdog_ms", min_watchdog_ms(fa_section["rx_timeout_floor_ms"]))
        fa_section["port"] = "twin"
    elif opts.forearm_port is not None:
        fa_section["port"] = opts.forearm_port
    if opts.no_tare:
        tare = "none"
    elif opts.tare_file:
        tare = opts.tare_file
    else:
        tare = "none" if opts.twin else "saved"  # the twin's scripted contact has no bias
    data: dict = {
        "rig": {"name": "FT300 -> forearm"},
        "ft300": {
            "port": "twin" if opts.twin else opts.ft_port,
            "tare": tare,
            "orientation_rpy_deg": list(opts.orientation_rpy_deg),
        },
        "forearm": fa_section,
        "wrench": {**to_mapping(path_cfg), "map": to_mapping(map_cfg)},
    }
    if opts.twin:
        data["twin"] = {"kind": "devices", "operator": "none", "ft_contact": "scripted"}
    return rig_config_from_mapping(data, opts.config or "glovity wrench run")


def run_wrench(
    opts: WrenchRunOptions,
    on_start: Callable[[str, list[str]], None] | None = None,
    on_row: Callable[[dict], None] | None = None,
) -> WrenchRunResult:
    """Run until the duration ends or Ctrl-C/SIGTERM; `on_start(header, warnings)` once the devices are up,
    `on_row(row)` print_hz times a second. Errors while opening the devices propagate (one line each)."""
    from glovity.devices.health import HealthSnapshot, LinkState
    from glovity.runtime.runtime import Runtime
    from glovity.runtime.signals import sigterm_as_interrupt

    cfg = wrench_run_config(opts)  # every setting is checked before anything is opened (a twin included)
    interrupted = False
    with sigterm_as_interrupt():
        rt = Runtime(cfg)
        rt.start()
        path, fa, ft = rt.wrench_path, rt.forearm, rt.ft
        try:
            header = (
                f"glovity wrench run{'  [twins]' if opts.twin else ''}: FT300 {ft.serial_number} on {ft.port}; "
                f"forearm on {fa.port} at {fa.config.baud} bps, mode {fa.config.operating_mode}, "
                f"Bus Watchdog {fa.config.bus_watchdog_ms} ms; tare: {'on' if rt.tare is not None else 'off'}"
            )
            if on_start is not None:
                on_start(header, list(fa.warnings))
            t0 = time.monotonic()
            t_end = None if opts.duration_s is None else t0 + opts.duration_s
            period = 1.0 / max(opts.print_hz, 0.1)
            while t_end is None or time.monotonic() < t_end:
                time.sleep(period if t_end is None else max(0.0, min(period, t_end - time.monotonic())))
                if on_row is not None:
                    on_row(_row(t0, path, fa, ft))
                if path.fault is not None:
                    break
        except KeyboardInterrupt:
            interrupted = True
        finally:
            # Leave safe in order (path, neutral and torque off read back, FT300, twins), then report.
            report = rt.stop()
    devices = {
        name: HealthSnapshot(
            d["device"],
            d["port"],
            LinkState(d["state"]),
            d["since_s"],
            d["message"],
            d["losses"],
            d["recoveries"],
            d["faults"],
            d["stale_events"],
            d["last_problem"],
        )
        for name, d in report.devices.items()
        if name in ("ft300", "forearm")
    }
    events = [dict(e) for e in path.safe_events]
    return _result(path, fa, ft, devices, events, interrupted)


def _result(path, fa, ft, devices, events, interrupted) -> WrenchRunResult:
    lines: list[str] = []
    failed = False
    for name, snap in devices.items():
        label = f"FT300 {ft.serial_number}" if name == "ft300" else "forearm"
        counts = f"losses {snap.losses}, recoveries {snap.recoveries}, faults {snap.faults}"
        if snap.unrecovered:
            failed = True
            lines.append(
                f"{label} on {snap.port}: {snap.state.value.upper()}, not recovered ({counts}): {snap.message}"
            )
        else:
            lines.append(f"{label} on {snap.port}: {snap.state.value} at the end ({counts})")
            if snap.last_problem:
                lines.append(f"  last problem (recovered): {snap.last_problem}")
    if path.fault is not None:
        failed = True
        lines.append(f"wrench path stopped by a fault: {path.fault}")
    f2s = [e["fault_to_safe_ms"] for e in events if e.get("fault_to_safe_ms") is not None]
    if events:
        worst = f", worst fault-to-neutral {max(f2s):.0f} ms" if f2s else ""
        lines.append(f"safe episodes: {len(events)}{worst}; neutral failures: {path.neutral_failures}")
    rb = fa.last_readback
    if rb is not None:
        lines.append(rb.summary())
    if fa.safe_error is not None:
        failed = True
        lines.append(f"NOT left safe: {fa.safe_error}")
    elif rb is not None and not rb.safe:
        failed = True
        lines.append("NOT left safe: " + ", ".join(f"servo {s.servo_id}" for s in rb.problems()) + " (see above)")
    code = 1 if failed else (130 if interrupted else 0)
    return WrenchRunResult(
        exit_code=code,
        summary=lines,
        interrupted=interrupted,
        devices={k: v.as_dict() for k, v in devices.items()},
        readback=None if rb is None else rb.as_dict(),
        safe_events=[
            {
                k: v
                for k, v in e.items()
                if k not in ("t_fault_s", "t_safe_s", "t_neutral_s", "t_action_s", "t_resume_s")
            }
            for e in events
        ],
    )
