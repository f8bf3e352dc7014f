"""The fixed-rate table: every stream resampled onto one grid of the monotonic clock (pure).

The grid is t_k = t0 + k / rate_hz, k = 0 .. floor((t_end - t0) * rate_hz), with t0 the
moment every recorded stream has delivered its first sample (so no value is invented
before a stream started). A "hold" stream takes, at t_k, its last sample at or before
t_k: what a controller running at the table rate would have seen (causal; images and
commands). A "linear" stream is interpolated between the samples around t_k
(measured states such as joint angles), and held after its last sample.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from glovity.record.schema import StreamSchema, table_key, table_shape


@dataclass
class NativeStream:
    """One stream of one episode, at its native rate, sorted by time."""

    schema: StreamSchema
    t_s: np.ndarray  # (N,) float64 monotonic seconds
    values: dict[str, np.ndarray]  # field -> (N, *shape); an image field may be a lazy (zarr) array
    counters: dict[str, int] = field(default_factory=dict)  # dropped, source_dropped, bad, out_of_order, ...

    @property
    def n(self) -> int:
        return int(self.t_s.shape[0])


def grid(t0_s: float, t1_s: float, rate_hz: float) -> np.ndarray:
    """Grid times from t0 to t1 inclusive (float64); empty when t1 < t0."""
    if t1_s < t0_s:
        return np.zeros(0, dtype=np.float64)
    n = int(np.floor((t1_s - t0_s) * rate_hz + 1e-9)) + 1
    return t0_s + np.arange(n, dtype=np.float64) / rate_hz


def hold_index(t_src: np.ndarray, t_grid: np.ndarray) -> np.ndarray:
    """Index of the last source sample at or before each grid time (0 before the first)."""
    idx = np.searchsorted(t_src, t_grid, side="right") - 1
    return np.clip(idx, 0, max(0, t_src.shape[0] - 1))


def resample_values(t_src: np.ndarray, values: np.ndarray, t_grid: np.ndarray, method: str) -> np.ndarray:
    """(N, ...) samples at t_src -> (len(t_grid), ...) float64; NaN where the stream has no samples."""
    n = t_src.shape[0]
    per = values.shape[1:]
    if n == 0:
        return np.full((t_grid.shape[0], *per), np.nan)
    v = np.asarray(values, dtype=np.float64).reshape(n, -1)
    if method == "linear" and n >= 2:
        out = np.empty((t_grid.shape[0], v.shape[1]))
        for j in range(v.shape[1]):
            out[:, j] = np.interp(t_grid, t_src, v[:, j])
    else:
        out = v[hold_index(t_src, t_grid)]
    return out.reshape(t_grid.shape[0], *per)


def table_start(streams: dict[str, NativeStream], t_start_s: float) -> float:
    """t0 of the grid: the episode start, or later if a stream's first sample came later."""
    firsts = [s.t_s[0] for s in streams.values() if s.n and any(f.table for f in s.schema.fields)]
    return max([t_start_s, *firsts])


def build_table(
    streams: dict[str, NativeStream],
    t_start_s: float,
    t_end_s: float,
    rate_hz: float,
    aliases: dict[str, tuple[str, ...]] | None = None,
    dtype: str = "float32",
) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Resample every table field onto the grid.

    Returns (t_grid, low-dim columns {key: (T, D...) array in `dtype`}, image frame indices
    {key: (T,) int64 index into that stream's native frames}). Aliases concatenate
    "stream.field" columns along the last axis; one whose parts were not all recorded
    is left out.
    """
    t_grid = grid(table_start(streams, t_start_s), t_end_s, rate_hz)
    cols: dict[str, np.ndarray] = {}
    images: dict[str, np.ndarray] = {}
    by_ref: dict[str, np.ndarray] = {}
    for name, s in streams.items():
        for f in s.schema.fields:
            if not f.table:
                continue
            key = table_key(name, s.schema, f)
            if s.schema.kind == "image":
                images[key] = hold_index(s.t_s, t_grid).astype(np.int64) if s.n else np.full(t_grid.shape, -1)
                continue
            v = resample_values(s.t_s, s.values[f.name], t_grid, s.schema.resample)
            v = v.reshape(t_grid.shape[0], *table_shape(f))
            by_ref[f"{name}.{f.name}"] = v
            cols[key] = v.astype(dtype)
    for alias, parts in (aliases or {}).items():
        if all(p in by_ref for p in parts):
            cols[alias] = np.concatenate([by_ref[p].reshape(t_grid.shape[0], -1) for p in parts], axis=1).astype(dtype)
    return t_grid, cols, images
