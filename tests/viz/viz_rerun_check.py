"""The 3D view through the real Rerun SDK: a recording written by VizView is read back from its .rrd file.

Run by `make test-viz` (its own venv with the `viz` extra); not collected by `make test` (the file name
does not start with test_), because rerun-sdk is ~190 MB. What stays untested here: the viewer itself
(spawning it needs a display), and what the viewer shows.
"""

from __future__ import annotations

import time

import numpy as np

from glovity.view.scene import FORCE_SCALE_M_PER_N
from glovity.view.status import SCHEMA
from glovity.view.viz import VizConfig, VizView


def _body(p, q=(1.0, 0.0, 0.0, 0.0)):
    return {"p": list(p), "q": list(q)}


WORLD = {
    "bodies": {
        "ur_base": _body((0, 0, 0)),
        "ur_link1": _body((0, 0, 0.16)),
        "ur_link2": _body((0, 0.13, 0.16)),
        "rh56": _body((0.4, 0.1, 0.3)),
        "index_prox": _body((0.42, 0.1, 0.28)),
        "index_dist": _body((0.44, 0.1, 0.26)),
        "ft300_tool": _body((0.4, 0.1, 0.33), (0.0, 1.0, 0.0, 0.0)),
        "page_0": _body((0.5, 0.0, 0.05)),
    },
    "ft300_wrench": [0.0, 0.0, 5.0, 0.0, 0.0, 0.0],
}
STATUS = {
    "schema": SCHEMA,
    "paths": {"wrench": {"rate_hz": 100.0, "latency_p99_ms": 1.25}},
    "wrench": {"raw": [0.5, 0.0, 5.0, 0.0, 0.0, 0.0], "compensated": [0.1, 0.0, 4.5, 0.0, 0.0, 0.0]},
    "glove": {"pinch": 0.75},
}


def _chunks(path):
    from rerun.chunk import RrdReader

    return list(RrdReader(path).stream())


def _column(chunks, entity: str, column: str) -> list:
    out = []
    for c in chunks:
        if c.entity_path == entity:
            rb = c.to_record_batch()
            if column in rb.schema.names:
                out += rb.column(column).to_pylist()
    return out


def test_a_recording_written_by_the_3d_view_reads_back_with_the_arm_the_force_and_the_signals(tmp_path):
    path = tmp_path / "teleop.rrd"
    view = VizView(lambda: STATUS, VizConfig(save_path=str(path), rate_hz=50.0), world_fn=lambda: WORLD)
    view.start()
    deadline = time.monotonic() + 5.0
    while view.frames < 5 and time.monotonic() < deadline:
        time.sleep(0.01)
    view.stop()
    assert view.frames >= 5 and view.errors == 0
    chunks = _chunks(path)
    entities = {c.entity_path for c in chunks}
    assert {"/world/arm", "/world/hand", "/world/objects/page_0", "/world/wrench/force"} <= entities
    assert "/signals/wrench/compensated/fz" in entities and "/signals/paths/wrench/latency_p99_ms" in entities
    strips = _column(chunks, "/world/arm", "LineStrips3D:strips")
    assert len(strips) >= 5 and np.allclose(strips[-1][0], [[0, 0, 0], [0, 0, 0.16], [0, 0.13, 0.16], [0.4, 0.1, 0.3]])
    vectors = _column(chunks, "/world/wrench/force", "Arrows3D:vectors")
    assert np.allclose(vectors[-1][0], [0.0, 0.0, -5.0 * FORCE_SCALE_M_PER_N], atol=1e-6)  # sensor z down
    fz = _column(chunks, "/signals/wrench/compensated/fz", "Scalars:scalars")
    assert len(fz) == view.frames and np.allclose([v[0] for v in fz], 4.5)
    pinch = _column(chunks, "/signals/glove/pinch", "Scalars:scalars")
    assert np.allclose([v[0] for v in pinch], 0.75)
    times = []
    for c in chunks:
        if c.entity_path == "/signals/glove/pinch":
            times += c.to_record_batch().column("t").cast("int64").to_pylist()
    assert times == sorted(times) and len(set(times)) == len(times)  # one time per frame, increasing
