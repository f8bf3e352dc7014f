"""The 3D view's records (pure), its thread, the --viz flags, and the one-line hint when rerun is missing.

Rerun itself (writing an .rrd and reading it back) is checked by `make test-viz` (tests/viz/), which
installs the `viz` extra in its own venv: rerun-sdk is ~190 MB and not part of `make test`.
"""

from __future__ import annotations

import io
import math
import sys
import time

import numpy as np
import pytest

from glovity.cli._args import GlovityArgumentParser
from glovity.cli._live import add_view_flags, start_views
from glovity.devices.arm.kinematics import fk
from glovity.errors import ConfigError
from glovity.view.scene import FORCE_SCALE_M_PER_N, fk_records, signal_records, world_records
from glovity.view.status import SCHEMA, teleop_view
from glovity.view.viz import RerunSink, VizConfig, VizView


def _body(p, q=(1.0, 0.0, 0.0, 0.0)):
    return {"p": list(p), "q": list(q)}


WORLD = {
    "bodies": {
        "ur_base": _body((0, 0, 0)),
        "ur_link1": _body((0, 0, 0.16)),
        "ur_link2": _body((0, 0.13, 0.16)),
        "ur_link3": _body((-0.42, 0.13, 0.16)),
        "rh56": _body((0.4, 0.1, 0.3)),
        "index_prox": _body((0.42, 0.1, 0.28)),
        "index_dist": _body((0.44, 0.1, 0.26)),
        "thumb_base": _body((0.41, 0.08, 0.29)),
        "thumb_prox": _body((0.42, 0.07, 0.28)),
        "ft300_tool": _body((0.4, 0.1, 0.33), (0.0, 1.0, 0.0, 0.0)),  # 180 deg about x: z points down
        "page_0": _body((0.5, 0.0, 0.05), (0.7071, 0.0, 0.7071, 0.0)),
        "album": _body((0.5, 0.0, 0.02)),
    },
    "ft300_wrench": [1.0, 2.0, 5.0, 0.0, 0.0, 0.0],
}


def _by_path(records):
    return {r.path: r for r in records}


def test_world_records_draw_the_arm_the_fingers_the_objects_and_the_force_in_world_axes():
    rec = _by_path(world_records(WORLD))
    assert rec["world/arm"].data["strips"] == [
        [[0, 0, 0], [0, 0, 0.16], [0, 0.13, 0.16], [-0.42, 0.13, 0.16], [0.4, 0.1, 0.3]]
    ]
    strips = rec["world/hand"].data["strips"]
    assert [0.44, 0.1, 0.26] in strips[0] and len(strips) == 2  # index and thumb (the others are absent)
    assert set(p for p in rec if p.startswith("world/objects/")) == {"world/objects/page_0", "world/objects/album"}
    assert rec["world/objects/page_0"].data["quat_wxyz"] == [0.7071, 0.0, 0.7071, 0.0]
    arrow = rec["world/wrench/force"].data
    assert arrow["origin"] == [0.4, 0.1, 0.33]
    # sensor frame turned 180 deg about x: (1, 2, 5) N -> (1, -2, -5) N in the world, 1 cm per N
    assert np.allclose(arrow["vector"], np.array([1.0, -2.0, -5.0]) * FORCE_SCALE_M_PER_N)


def test_world_records_skip_what_is_missing_or_not_finite():
    assert world_records({}) == []
    bad = {"bodies": {"ur_base": _body((0, 0, 0)), "ur_link1": _body((math.nan, 0, 0))}, "ft300_wrench": [1, 2]}
    assert world_records(bad) == []  # one finite point is no line; a 2-vector is no wrench


def test_fk_records_follow_the_measured_joints_on_the_real_rig():
    q = [0.1, -1.2, 1.4, -1.7, -1.57, 0.3]
    rec = _by_path(fk_records(q, wrench=[0.0, 0.0, 10.0, 0, 0, 0]))
    pts = rec["world/arm"].data["strips"][0]
    assert pts[0] == [0.0, 0.0, 0.0] and len(pts) == 7
    flange = fk(q)
    assert np.allclose(pts[-1], flange[:3, 3])
    assert np.allclose(rec["world/wrench/force"].data["vector"], flange[:3, 2] * 10.0 * FORCE_SCALE_M_PER_N)
    assert fk_records(None) == [] and fk_records([0.0] * 5) == []


def test_signal_records_are_the_main_time_series_without_empty_values():
    view = teleop_view(
        {
            "schema": SCHEMA,
            "paths": {"wrench": {"rate_hz": 100.0, "latency_p99_ms": 1.2}, "hand": {"rate_hz": None}},
            "wrench": {"raw": [1, 2, 3, 4, 5, 6], "compensated": None},
            "servos": {"command_deg": [180.0, 181.0, 182.0, 183.0]},
            "glove": {"pinch": 0.4},
            "erm_duty": [0.1, 0.2, 0.3, 0.4, 0.5],
            "hand": {"forces_g": [0, 0, 0, 150, 0, 0]},
        }
    )
    rec = {r.path: r.data["value"] for r in signal_records(view)}
    assert rec["signals/paths/wrench/rate_hz"] == 100.0 and rec["signals/paths/wrench/latency_p99_ms"] == 1.2
    assert "signals/paths/hand/rate_hz" not in rec and "signals/wrench/compensated/fx" not in rec
    assert rec["signals/wrench/raw/tz"] == 6.0 and rec["signals/servos/command_deg/4"] == 183.0
    assert rec["signals/glove/pinch"] == 0.4 and rec["signals/erm_duty/little"] == 0.5
    assert rec["signals/hand/force_g/index"] == 150.0


class _Sink:
    def __init__(self):
        self.frames = []
        self.opened = self.closed = False

    def open(self):
        self.opened = True

    def send(self, t_s, records):
        self.frames.append((t_s, records))

    def close(self):
        self.closed = True


def _wait(pred, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return False


def test_viz_view_sends_world_frames_when_there_is_a_world_and_fk_frames_when_not():
    status = {"schema": SCHEMA, "arm": {"q_rad": [0, -1.57, 1.57, -1.57, -1.57, 0]}, "glove": {"pinch": 0.5}}
    sink = _Sink()
    view = VizView(lambda: status, VizConfig(save_path="x.rrd", rate_hz=50.0), world_fn=lambda: WORLD, sink=sink)
    view.start()
    assert _wait(lambda: len(sink.frames) >= 3)
    view.stop()
    assert sink.opened and sink.closed and view.errors == 0
    times = [t for t, _ in sink.frames]
    assert times == sorted(times)
    paths = {r.path for r in sink.frames[-1][1]}
    assert {"world/hand", "world/objects/page_0", "signals/glove/pinch"} <= paths
    fk_only = VizView(lambda: status, VizConfig(save_path="x.rrd"), world_fn=lambda: None, sink=_Sink())
    arm = _by_path(fk_only.records())["world/arm"].data["strips"][0]
    assert len(arm) == 7  # base + six joint frames: the real rig's FK
    assert view.stats()["frames"] == len(sink.frames) and view.stats()["cpu_s"] > 0


def test_viz_config_needs_a_destination_and_an_rrd_name():
    with pytest.raises(ConfigError, match="nowhere to send"):
        VizConfig().validate()
    with pytest.raises(ConfigError, match="must end in .rrd"):
        VizConfig(save_path="run.txt").validate()
    with pytest.raises(ConfigError, match="viz.rate_hz"):
        VizConfig(spawn=True, rate_hz=1000.0).validate()


def test_without_rerun_the_3d_view_is_one_line_naming_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun raises ImportError, installed or not
    with pytest.raises(ImportError) as e:
        RerunSink(VizConfig(save_path="x.rrd")).open()
    assert "pip install 'glovity[viz]'" in str(e.value) and "--viz" in str(e.value)


def _parser():
    p = GlovityArgumentParser(prog="glovity teleop")
    add_view_flags(p)
    return p


def test_the_view_flags_parse_spawn_a_file_and_refuse_other_names(capsys):
    a = _parser().parse_args([])
    assert a.viz is None and a.print_hz is None and not a.no_tui  # None: the dashboard 4 Hz, a log 1 Hz
    assert _parser().parse_args(["--viz"]).viz == "spawn"
    assert _parser().parse_args(["--viz", "run.rrd", "--no-tui", "--print-hz", "2"]).viz == "run.rrd"
    with pytest.raises(SystemExit) as e:
        _parser().parse_args(["--viz", "run.txt"])
    assert e.value.code == 2 and "ending in .rrd" in capsys.readouterr().err


def test_start_views_logs_plain_lines_with_no_tui_and_reports_what_it_cost():
    out = io.StringIO()
    args = _parser().parse_args(["--no-tui", "--print-hz", "50"])
    status = {"schema": SCHEMA, "t_s": 1.0, "paths": {"hand": {"rate_hz": 99.0}}}
    view = start_views(args, lambda: status, out=out)
    assert _wait(lambda: out.getvalue().count("\n") >= 3)
    view.update({**status, "t_s": 2.0})  # the runtime's newest status: the last frame
    view.stop()
    lines = out.getvalue().splitlines()
    assert lines[0] == "t=1.0s | hand 99.0Hz | ok" and lines[-1] == "t=2.0s | hand 99.0Hz | ok"
    cost = view.cost_lines()
    assert len(cost) == 1 and cost[0].startswith("  view     plain: ") and "of one core" in cost[0]


class _FakeRuntime:
    """What run_teleop hands the view: a runtime with status() and, on the twin, world_state()."""

    def __init__(self):
        self.calls = 0

    def status(self):
        self.calls += 1
        return {"schema": SCHEMA, "t_s": 0.5, "arm": {"q_rad": [0, -1.57, 1.57, -1.57, -1.57, 0]}}

    def world_state(self):
        return WORLD


def test_the_teleop_view_seam_drives_the_dashboard_and_the_3d_view_from_the_runtime(tmp_path, monkeypatch):
    import glovity.view.viz as viz_mod

    sinks = []

    class Sink(_Sink):
        def __init__(self, config):
            super().__init__()
            sinks.append(self)

    monkeypatch.setattr(viz_mod, "RerunSink", Sink)
    out = io.StringIO()
    args = _parser().parse_args(["--no-tui", "--print-hz", "50", "--viz", str(tmp_path / "run.rrd"), "--viz-hz", "50"])
    from glovity.cli._live import teleop_view

    view = teleop_view(args, out=out)
    rt = _FakeRuntime()
    view.start(rt)
    view.update(rt.status())  # what run_teleop's loop does each period: the dashboard draws what it is given
    assert _wait(lambda: rt.calls >= 4 and len(sinks[0].frames) >= 2)
    view.stop()
    assert "world/objects/page_0" in {r.path for r in sinks[0].frames[-1][1]}  # the twin's world, not FK
    assert sinks[0].closed and "t=0.5s" in out.getvalue()
    assert view.live.status_fn is None  # the dashboard never takes a second Runtime.status() per period
    assert [line.split()[0] for line in view.cost_lines()] == ["view", "3D"]
