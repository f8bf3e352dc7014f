"""Shared helpers of the recorder tests: a producer thread, small schemas, a reader-contract check."""

from __future__ import annotations

import threading
import time

import numpy as np

from glovity.record import schema as S


def wait_for(pred, timeout_s=10.0, poll_s=0.005):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(poll_s)
    return bool(pred())


def wait_until(t_s: float) -> None:
    """Until the monotonic clock passes t_s (an episode's length, not a condition)."""
    wait_for(lambda: time.monotonic() >= t_s, timeout_s=max(1.0, t_s - time.monotonic() + 1.0))


SMALL_CAM = S.camera(24, 32, 30.0)


class Producer:
    """Appends an FT-like stream at rate_hz and camera frames at fps from its own thread; keeps every sample."""

    def __init__(self, ft_stream, cam_stream=None, rate_hz=200.0, fps=30.0):
        self.ft, self.cam = ft_stream, cam_stream
        self.rate_hz, self.fps = rate_hz, fps
        self.ft_sent: list[tuple[float, tuple]] = []
        self.cam_sent: list[tuple[float, np.ndarray]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        k = 0
        next_cam = time.monotonic()
        while not self._stop.is_set():
            t = time.monotonic()
            raw = tuple(float(np.sin(0.1 * k + j)) * 10.0 for j in range(6))
            comp = tuple(v - 0.5 for v in raw)
            self.ft.append(t, (*raw, *comp))
            self.ft_sent.append((t, (*raw, *comp)))
            if self.cam is not None and t >= next_cam:
                img = np.zeros((24, 32, 3), np.uint8)
                img[:, :, 0] = k % 256
                img[k % 24, :, 1] = 255
                self.cam.append(t, img)
                self.cam_sent.append((t, img))
                next_cam += 1.0 / self.fps
            k += 1
            time.sleep(1.0 / self.rate_hz)

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()


def in_window(samples, rec):
    return [(t, v) for t, v in samples if rec["t_start_s"] <= t <= rec["t_end_s"]]


def check_replay_buffer_contract(path) -> None:
    """What diffusion_policy's ReplayBuffer needs, checked with plain zarr 2.x (our own statement of it)."""
    import zarr

    assert zarr.__version__.startswith("2."), zarr.__version__
    root = zarr.open(str(path), mode="r")
    assert "data" in root and "meta" in root and "episode_ends" in root["meta"]
    ends = root["meta"]["episode_ends"]
    assert ends.dtype == np.int64 and ends.compressor is None and ends.ndim == 1
    e = ends[:]
    assert len(e) >= 1 and np.all(np.diff(np.concatenate([[0], e])) > 0)
    for key, arr in root["data"].items():
        assert isinstance(arr, zarr.Array), f"data/{key} must be an array"
        assert arr.shape[0] == e[-1], f"data/{key} has {arr.shape[0]} rows, episode_ends[-1] = {e[-1]}"
        assert arr.chunks[1:] == arr.shape[1:], f"data/{key} is chunked along time only"
        if arr.dtype == np.uint8 and arr.ndim == 4:
            assert arr.shape[3] == 3 and arr.chunks[0] == 1, f"data/{key}: images (T, H, W, 3), one frame per chunk"
            assert arr.compressor is None or arr.compressor.codec_id == "blosc", f"data/{key}: raw or Blosc"
        else:
            assert arr.compressor is not None and arr.compressor.codec_id == "blosc", f"data/{key}: Blosc"
    for key, arr in root["meta"].items():  # the in-memory copy reads every meta entry as an array
        assert isinstance(arr, zarr.Array), f"meta/{key} must be an array"
    import json

    with open(f"{path}/data/{next(iter(root['data'].keys()))}/.zarray") as f:
        assert json.load(f)["zarr_format"] == 2
