"""Quality gates of one episode (pure): what went wrong while it was recorded.

Every gate is computed from the native streams and the recorder's counters and
stored in the episode's metadata; a gate that fails adds a flag
``{"code", "stream", "detail"}``. Codes:

- ``dropped``: samples lost before they were stored: the recorder's queue was full
  (the control thread never waits, it drops and counts) or the source reported
  frames it could not deliver (`Stream.note_dropped`).
- ``late``: intervals longer than `late_factor` nominal periods (missed or late
  frames), on more than `late_tolerance` of the intervals.
- ``stale``: no sample for longer than the stream's `stale_after_s`, inside the
  episode or at its start or end; or no sample at all.
- ``saturated``: samples with an element at or beyond the field's saturation limits
  (the FT300's rated range, the forearm servos' calibrated range).
- ``cadence``: measured rate below `min_rate_fraction` of the stream's nominal rate,
  or below the table rate (the table would repeat samples).
- ``no_contact``: the contact force never exceeded the task's threshold: a
  demonstration where force never mattered.
- ``unsuccessful``: the caller's success detector said the task failed.
- ``bad_samples`` / ``out_of_order``: samples of the wrong shape or non-finite time
  (dropped), or timestamps that went backwards (kept, sorted).
- ``recovered``: rebuilt after a crash from what was on disk (the end may be missing).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from glovity.errors import ConfigError
from glovity.record.resample import NativeStream


@dataclass
class QualityConfig:
    late_factor: float = 1.5  # an interval above this many nominal periods is a late (or missed) sample
    late_tolerance: float = 0.02  # fraction of late intervals a stream may have before it is flagged
    min_rate_fraction: float = 0.9  # measured / nominal rate below this: cadence flag
    contact_field: str = "ft.wrench"  # "stream.field" whose force (first 3 elements) is the contact force
    contact_threshold_n: float = 2.0  # the task's force threshold

    def validate(self) -> None:
        if not 1.0 < self.late_factor <= 100.0:
            raise ConfigError(f"late_factor: {self.late_factor} out of 1..100 (exclusive of 1)")
        if not 0.0 <= self.late_tolerance <= 1.0:
            raise ConfigError(f"late_tolerance: {self.late_tolerance} out of 0..1")
        if not 0.0 <= self.min_rate_fraction <= 1.0:
            raise ConfigError(f"min_rate_fraction: {self.min_rate_fraction} out of 0..1")
        if "." not in self.contact_field:
            raise ConfigError(f"contact_field: expected 'stream.field', got {self.contact_field!r}")
        if not 0.0 <= self.contact_threshold_n <= 10_000.0:
            raise ConfigError(f"contact_threshold_n: {self.contact_threshold_n} out of 0..10000")


def _flag(flags: list, code: str, stream: str | None, detail: str) -> None:
    flags.append({"code": code, "stream": stream, "detail": detail})


def saturated_count(values: np.ndarray, saturation) -> int:
    """Samples with any element at or beyond lo/hi."""
    if saturation is None or values.shape[0] == 0:
        return 0
    v = np.asarray(values, dtype=np.float64).reshape(values.shape[0], -1)
    lo = np.broadcast_to(np.ravel(np.asarray(saturation[0], dtype=np.float64)), v.shape[1:])
    hi = np.broadcast_to(np.ravel(np.asarray(saturation[1], dtype=np.float64)), v.shape[1:])
    return int(np.count_nonzero(np.any((v <= lo) | (v >= hi), axis=1)))


def stream_report(name: str, s: NativeStream, t_start_s: float, t_end_s: float, cfg: QualityConfig) -> dict:
    sch = s.schema
    period = 1.0 / sch.rate_hz
    t = s.t_s
    c = dict(s.counters)
    rep: dict = {
        "samples": s.n,
        "nominal_hz": sch.rate_hz,
        "rate_hz": None,
        "dropped": int(c.get("dropped", 0)),
        "source_dropped": int(c.get("source_dropped", 0)),
        "bad": int(c.get("bad", 0)),
        "out_of_order": int(c.get("out_of_order", 0)),
        "late": 0,
        "missed": 0,
        "max_gap_s": None,
        "start_gap_s": None,
        "end_gap_s": None,
        "stale_after_s": sch.stale_s,
        "stale": True,
        "saturated": {},
    }
    if s.n:
        dt = np.diff(t)
        late = dt > cfg.late_factor * period
        rep["late"] = int(np.count_nonzero(late))
        rep["missed"] = int(np.sum(np.maximum(np.round(dt[late] / period) - 1, 0))) if rep["late"] else 0
        rep["max_gap_s"] = float(dt.max()) if dt.size else 0.0
        rep["start_gap_s"] = float(t[0] - t_start_s)
        rep["end_gap_s"] = float(t_end_s - t[-1])
        gaps = [rep["max_gap_s"], rep["start_gap_s"], rep["end_gap_s"]]
        rep["stale"] = bool(max(gaps) > sch.stale_s)
        if s.n >= 2 and t[-1] > t[0]:
            rep["rate_hz"] = float((s.n - 1) / (t[-1] - t[0]))
        for f in sch.fields:
            if f.saturation is not None:
                rep["saturated"][f.name] = saturated_count(s.values[f.name], f.saturation)
    return rep


def assess(
    streams: dict[str, NativeStream],
    t_start_s: float,
    t_end_s: float,
    table_rate_hz: float,
    cfg: QualityConfig,
    success: bool | None = None,
    failure: str | None = None,
) -> dict:
    """All gates for one episode: {"streams": {...}, "contact": {...}, "success", "flags": [...], "ok"}."""
    flags: list[dict] = []
    reports = {}
    for name, s in streams.items():
        r = stream_report(name, s, t_start_s, t_end_s, cfg)
        reports[name] = r
        lost = r["dropped"] + r["source_dropped"]
        if lost:
            _flag(
                flags, "dropped", name, f"{lost} samples lost ({r['dropped']} queue full, {r['source_dropped']} source)"
            )
        if r["late"] > cfg.late_tolerance * max(1, r["samples"] - 1):
            _flag(flags, "late", name, f"{r['late']} late intervals, about {r['missed']} missed samples")
        # an event stream's silences are the operator's (the clutch), not a stream's fault: no stale or cadence gate
        timed = not s.schema.event
        if timed and r["samples"] == 0:
            _flag(flags, "stale", name, "no samples")
        elif timed and r["stale"]:
            _flag(
                flags,
                "stale",
                name,
                f"longest silence {max(r['max_gap_s'], r['start_gap_s'], r['end_gap_s']):.3f} s "
                f"(limit {r['stale_after_s']:.3f} s)",
            )
        for fname, n in r["saturated"].items():
            if n:
                _flag(flags, "saturated", name, f"{fname}: {n} of {r['samples']} samples at the limit")
        if timed and r["rate_hz"] is not None:
            if r["rate_hz"] < cfg.min_rate_fraction * r["nominal_hz"]:
                _flag(flags, "cadence", name, f"{r['rate_hz']:.1f} Hz, nominal {r['nominal_hz']:.1f} Hz")
            elif s.schema.kind == "lowdim" and r["rate_hz"] < table_rate_hz * cfg.min_rate_fraction:
                _flag(flags, "cadence", name, f"{r['rate_hz']:.1f} Hz is below the table rate {table_rate_hz:.2f} Hz")
        if r["bad"]:
            _flag(flags, "bad_samples", name, f"{r['bad']} samples of the wrong shape or time dropped")
        if r["out_of_order"]:
            _flag(flags, "out_of_order", name, f"{r['out_of_order']} timestamps went backwards (sorted)")

    stream, _, fld = cfg.contact_field.partition(".")
    contact = {
        "field": cfg.contact_field,
        "threshold_n": cfg.contact_threshold_n,
        "max_force_n": None,
        "exceeded": None,
    }
    s = streams.get(stream)
    if s is not None and fld in s.values and s.n:
        v = np.asarray(s.values[fld], dtype=np.float64).reshape(s.n, -1)[:, :3]
        contact["max_force_n"] = float(np.max(np.linalg.norm(v, axis=1)))
        contact["exceeded"] = bool(contact["max_force_n"] > cfg.contact_threshold_n)
        if not contact["exceeded"]:
            _flag(
                flags,
                "no_contact",
                stream,
                f"contact force never exceeded {cfg.contact_threshold_n:g} N (max {contact['max_force_n']:.2f} N)",
            )
    if success is False:
        why = f": {failure}" if failure else ""
        _flag(flags, "unsuccessful", None, f"the success detector reported failure{why}")
    return {
        "streams": reports,
        "contact": contact,
        "success": success,
        "failure": failure,
        "flags": flags,
        "ok": not flags,
    }
