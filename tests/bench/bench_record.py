"""Benchmark: what recording costs a control path, and 640x480 RGB at 30 fps stored without drops.

What is measured: the wrench path on its twins (FT300 -> Eq. 1-2 -> forearm, the runtime's WrenchPath)
and an in-process 500 Hz control thread, not the whole teleop stack. The camera frames take the
recorder's image path: a camera source in a process of its own (by default a synthetic 640x480 RGB
30 fps producer writing the same shared-memory frame ring as the twin's renderer, because the twin's
renderer needs the world twin), read and written into the episode by the image writer process
(record/image_writer.py); the control paths' process only passes index records. `--camera-in-process`
measures the old path instead (frames appended in this process, written by the recorder's thread).

1. Control path on twins. The wrench path (FT300 and forearm twins in their own processes, as
   in bench_wrench.py): FT frame arrival -> Eq. 1-2 -> sync-write bytes. Short phases without
   and with the recorder alternate in one run. With it: an FT listener that runs BEFORE the
   path on the FT reader thread appends every sample (the append is inside the measured
   window), the forearm commands are appended after each write, a 100 Hz glove-like stream
   comes from another thread, and a 640x480 RGB 30 fps camera stream is recorded (27 MB/s).
   Each "with" phase is one episode; its save runs in a pause that is not measured. The time
   spent inside the append on the control thread (the recorder's direct cost) is printed. A
   run in which the path or its twins lose frames is reported as invalid, not judged.
2. Control loop in process. The same recorder load against a 500 Hz control thread (the arm's
   servoJ rate) running the real Eq. 1-2 mapper: no twins, so their faults cannot void it.
   Judged on the median, over adjacent pairs of phases, of p99 with - p99 without (a shared
   machine's load drifts less within a pair than over the run); the pooled figures are printed.
   Target for both: the recorder adds < 0.5 ms to the p99 latency.
3. Camera storage. 640x480 RGB frames at 30 fps for --camera-s seconds, then saved: (a) from the
   synthetic ring producer (every frame carries its number: the stored frames must be consecutive
   and as many as the producer made in the episode's window); (b) from the world twin's own
   renderer process (`glovity twin world --camera scene --camera-fps 30`): its achieved rate, the
   frames stored and dropped, and the episode's cadence gate (judged against the configured rate).
   Target: 0 dropped frames at 30 fps, every frame produced in the window stored.

The twin path also prints what the recorder does in its process per phase (`Probe`: gc pauses, the writer
thread's wakes and CPU, the FT thread's CPU inside each window against its wall time, which activity
overlaps the slow windows) and the p99 difference per pair of phases; `--without ft,fc,glove,camera` leaves
loads out of the "with" phases (ablation). This process runs at `--host-priority` (realtime, what the shipped
rig configs ask); the recorder's writer, the image writer and the camera source put themselves below it.

Usage: .venv/bin/python tests/bench/bench_record.py [--phase-s 2] [--phases 15] [--camera-s 20]
       [--no-camera] [--camera-source-only] [--camera-in-process] [--skip-path] [--skip-loop]
       [--skip-camera-storage] [--skip-twin-camera] [--without LOADS] [--writer-apart]
       [--host-priority realtime|high|normal]; BENCH_IMAGES=default
       compresses the loop's camera frames with lz4 (the recorder's image_compressor).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "host" / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_wrench import cpu_split, spawn_twin, stop_twin  # noqa: E402
from targets import Report  # noqa: E402

from glovity.priority import PRIORITIES  # noqa: E402

TARGET_ADDED_P99_MS = 0.5
H, W, FPS = 480, 640, 30.0


def frame_pool(n: int = 16) -> list[np.ndarray]:
    """Camera-like frames: a smooth scene, sensor noise, a moving bar (not trivially compressible)."""
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:H, 0:W]
    base = np.stack([xx * 255 // W, yy * 255 // H, (xx + yy) * 255 // (W + H)], axis=-1).astype(np.int16)
    out = []
    for k in range(n):
        f = base + rng.integers(-6, 7, size=base.shape)
        f[:, (k * 37) % W : (k * 37) % W + 40] = 240
        out.append(np.clip(f, 0, 255).astype(np.uint8))
    return out


RING_PRODUCER = r"""
import signal, sys, time
import numpy as np
from glovity.record.ring import FrameRing
H, W, FPS = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
rng = np.random.default_rng(1)
yy, xx = np.mgrid[0:H, 0:W]
base = np.stack([xx * 255 // W, yy * 255 // H, (xx + yy) * 255 // (W + H)], axis=-1).astype(np.int16)
pool = []
for k in range(16):
    f = base + rng.integers(-6, 7, size=base.shape)
    f[:, (k * 37) % W : (k * 37) % W + 40] = 240
    pool.append(np.clip(f, 0, 255).astype(np.uint8))
ring = FrameRing.create(int(FPS), H, W, FPS)
log = open(sys.argv[4], "ab", buffering=0)  # (frame number, wall_s) of every frame made
signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
print(ring.name, flush=True)
nxt = time.monotonic()
k = 0
try:
    while True:
        img = pool[k % 16].copy()
        img[0, 0:8, 0] = np.frombuffer(np.uint64(k).tobytes(), np.uint8)  # the frame number, read back
        t = time.monotonic()
        ring.write(img, t)
        log.write(np.array([k, t], "<f8").tobytes())
        k += 1
        nxt += 1.0 / FPS
        d = nxt - time.monotonic()
        if d > 0:
            time.sleep(d)
        elif d < -1.0 / FPS:
            nxt = time.monotonic()
finally:
    ring.close()
"""


def _camera_priority() -> None:
    from glovity import priority

    priority.background(0, "ring producer")


class RingProducer:
    """A synthetic 640x480 RGB camera at FPS in a process of its own, writing a FrameRing (like the twin's
    renderer); each frame carries its number in its first 8 bytes."""

    def __init__(self, cpus=None):
        import subprocess

        fd, self.log = tempfile.mkstemp(prefix="ring_producer_", suffix=".f64")
        os.close(fd)
        self.proc = subprocess.Popen(
            [sys.executable, "-c", RING_PRODUCER, str(H), str(W), str(FPS), self.log],
            stdout=subprocess.PIPE,
            text=True,
            env=dict(os.environ, PYTHONPATH=str(REPO / "host" / "src")),
            preexec_fn=_camera_priority,  # a camera is not part of a realtime rig's paths
        )
        if cpus:
            try:
                os.sched_setaffinity(self.proc.pid, cpus)
            except OSError:
                pass
        self.shm = self.proc.stdout.readline().strip()
        if not self.shm:
            raise RuntimeError("the synthetic ring producer did not start")

    @property
    def spec(self) -> dict:
        return {"kind": "twin", "shm": self.shm}

    def made(self, t0: float, t1: float) -> int:
        """Frames the producer made stamped in [t0, t1]."""
        a = np.fromfile(self.log, "<f8")
        t = a[: a.size // 2 * 2].reshape(-1, 2)[:, 1]
        return int(np.count_nonzero((t >= t0) & (t <= t1)))

    def stop(self):
        self.proc.terminate()
        self.proc.wait(10)
        os.unlink(self.log)


WRITER_CPUS = {"value": "all"}  # where the image writer process runs: all, path, apart (--writer-*)


def place_writer(rec, split) -> None:
    """The image writer process is not the control paths' process: by default it may run on any CPU
    (as on a rig, where nothing is pinned); --writer-apart: the twins' CPU; --writer-with-path: the path's."""
    src = getattr(rec, "_sources", {}).get("camera_0")
    if src is None or src.proc is None:
        return
    cpus = {"all": set(range(os.cpu_count() or 1)), "path": split[0] if split else None}
    cpus["apart"] = split[1] if split else None
    try:
        if cpus[WRITER_CPUS["value"]]:
            os.sched_setaffinity(src.proc.pid, cpus[WRITER_CPUS["value"]])
    except OSError:
        pass


class Probe:
    """What the recorder does in the control paths' process, per phase: gc collections (generation, pause) and the
    recorder writer thread's wakes (wall time and its own CPU time, i.e. about how long it holds the GIL)."""

    def __init__(self, phase: dict):
        import gc

        self.phase = phase
        self.gc: dict[str, list[tuple[int, float]]] = {}
        self.wakes: dict[str, list[tuple[float, float]]] = {}
        self.busy: dict[str, list[tuple[float, float]]] = {}  # activity -> (monotonic start, end): attribution
        self.notes: list[str] = []
        self._t0 = 0.0
        self._gc = gc

        def cb(what, info):
            if what == "start":
                self._t0 = time.perf_counter()
                self._m0 = time.monotonic()
            else:
                self.gc.setdefault(phase["name"], []).append((info["generation"], time.perf_counter() - self._t0))
                self.busy.setdefault(f"gc{info['generation']}", []).append((self._m0, time.monotonic()))

        self._cb = cb
        gc.callbacks.append(cb)

    def wrap_writer(self, rec) -> None:
        drain = rec._drain

        def timed(ep):
            w0, c0, m0 = time.perf_counter(), time.thread_time(), time.monotonic()
            try:
                return drain(ep)
            finally:
                self.wakes.setdefault(self.phase["name"], []).append(
                    (time.perf_counter() - w0, time.thread_time() - c0)
                )
                self.busy.setdefault("writer", []).append((m0, time.monotonic()))

        rec._drain = timed
        for src in getattr(rec, "_sources", {}).values():
            self.wrap_callback(src, "on_frame", "image_index")

    def wrap_callback(self, obj, attr: str, name: str) -> None:
        fn = getattr(obj, attr)

        def timed(*a):
            m0 = time.monotonic()
            try:
                return fn(*a)
            finally:
                self.busy.setdefault(name, []).append((m0, time.monotonic()))

        setattr(obj, attr, timed)

    def attribute(self, windows: list[tuple[float, float, str]], threshold_s: float) -> list[str]:
        """Of the "with" phases' windows slower than threshold_s (the p99 without), the share that overlaps each
        activity (widened by 0.2 ms, the thread's wake-up), against the share of every "with" window: a ratio
        well above 1 names a cause."""
        on = [(a, b) for a, b, ph in windows if ph == "on"]
        slow = [(a, b) for a, b in on if b - a > threshold_s]
        out = [f"   attribution: {len(slow)} of {len(on)} 'with' windows slower than {1000 * threshold_s:.3f} ms"]
        for name, iv in sorted(self.busy.items()):
            iv = np.array(sorted(iv))
            if not iv.size or not on:
                continue

            def hit(w, iv=iv):
                k = np.searchsorted(iv[:, 0], w[1] + 2e-4)  # intervals starting before the window's end
                return bool(k) and bool(np.any(iv[max(0, k - 64) : k, 1] >= w[0] - 2e-4))

            share_all = np.mean([hit(w) for w in on])
            share_slow = np.mean([hit(w) for w in slow]) if slow else float("nan")
            out.append(
                f"     {name:>12}: overlaps {100 * share_slow:5.1f} % of the slow windows, {100 * share_all:5.1f} % of all"
            )
        return out

    def close(self) -> None:
        if self._cb in self._gc.callbacks:
            self._gc.callbacks.remove(self._cb)

    def summary(self, seconds: float) -> list[str]:
        out = []
        for ph in ("off", "on"):
            g = self.gc.get(ph, [])
            by = {k: [d for gen, d in g if gen == k] for k in (0, 1, 2)}
            gtxt = "  ".join(
                f"gen{k} {len(v) / seconds:.1f}/s max {1000 * max(v, default=0):.2f} ms" for k, v in by.items()
            )
            w = np.array(self.wakes.get(ph, [(0.0, 0.0)])) * 1000
            out.append(
                f"   {ph:>3}: gc {gtxt}; writer wakes {len(self.wakes.get(ph, [])) / seconds:.0f}/s, "
                f"wall p99 {np.percentile(w[:, 0], 99):.3f} max {w[:, 0].max():.3f} ms, "
                f"cpu p99 {np.percentile(w[:, 1], 99):.3f} max {w[:, 1].max():.3f} ms, "
                f"cpu in all {w[:, 1].sum() / seconds:.2f} ms/s"
            )
        return out


def pair_p99_diffs(by_pair: dict, phases: int, scale: float = 1.0) -> list[float]:
    """p99 with the recorder minus p99 without, per adjacent pair of phases (x scale): the machine's load drifts
    less within a pair than over the run."""
    return [
        float(np.percentile(by_pair[(i, "on")], 99) - np.percentile(by_pair[(i, "off")], 99)) * scale
        for i in range(phases)
        if (i, "on") in by_pair and (i, "off") in by_pair
    ]


LOADS = {"ft", "fc", "glove", "camera"}  # what a "with" phase records; --without removes some (ablation)


def frame_numbers(frames) -> np.ndarray:
    return np.array([int(np.frombuffer(bytes(f[0, 0:8, 0]), np.uint64)[0]) for f in frames])


class Producer(threading.Thread):
    """Appends frames at FPS and a 100 Hz low-dim stream while `on` is set."""

    def __init__(self, cam, glove=None):
        super().__init__(daemon=True)
        self.cam, self.glove = cam, glove
        self.on = threading.Event()
        self.quit = threading.Event()
        self.frames_sent = []  # t_s of every frame appended and accepted
        self.refused = 0
        self.pool = frame_pool()
        self.busy: list[tuple[float, float]] = []  # (start, end) of each wake that appended (the probe's attribution)

    def run(self):
        k = 0
        nxt = time.monotonic()
        period = 1.0 / FPS
        g_next = nxt
        # The glove-like stream wakes at 100 Hz in both phases, as a glove reader thread does whether or not
        # it is recorded (it used to poll every 0.5 ms between episodes: the phases without the recorder were
        # the busier ones, 2000 wakes a second against 100); it appends only while `on`.
        while not self.quit.is_set():
            now = time.monotonic()
            on = self.on.is_set()
            if on:
                self.busy.append((now, now))
            if self.cam is not None:
                if not on:
                    nxt = now + period
                elif now >= nxt:
                    t = time.monotonic()
                    if self.cam.append(t, self.pool[k % len(self.pool)].copy()):
                        self.frames_sent.append(t)
                    else:
                        self.refused += 1
                    k += 1
                    nxt += period
                    if nxt < now - period:
                        nxt = now  # fell behind: no burst
            if self.glove is not None and now >= g_next:
                if on:
                    self.glove.append(now, (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 0.5, 1500000, 0, 0, 0, 0, 0, now))
                g_next += 0.01
                if g_next < now - 0.01:
                    g_next = now + 0.01
            if on:
                self.busy[-1] = (now, time.monotonic())
            wakes = [x for x, there in ((nxt, self.cam is not None and on), (g_next, self.glove is not None)) if there]
            time.sleep(max(0.0005, min(0.01, min(wakes, default=now + 0.01) - time.monotonic())))


class _Null:
    def append(self, t, v):
        return True


def camera_stream(rec, mode: str, twin_cpus):
    """The camera stream of a bench recorder: ("process": through the image writer process, fed by a ring
    producer process; "inproc": appended by this process's Producer thread) -> (stream or None, producer)."""
    from glovity.record import schema as S

    if mode == "process":
        rp = RingProducer(twin_cpus)
        rec.stream("camera_0", S.camera(H, W, FPS), source=rp.spec)
        place_writer(rec, cpu_split())
        return None, rp
    if mode == "inproc":
        return rec.stream("camera_0", S.camera(H, W, FPS)), None
    return None, None


def control_path(phase_s: float, phases: int, root: Path, camera: str = "process", writer_apart: bool = False) -> dict:
    from glovity.devices.forearm.bus import Forearm, ForearmConfig
    from glovity.devices.forearm.calibration import default_calibration
    from glovity.devices.ft300 import FT300, FT300Config
    from glovity.paths.wrench_filter import DynamicWindowFilter
    from glovity.paths.wrench_map import WrenchMapper, load_map_config
    from glovity.paths.wrench_path import WrenchPathConfig
    from glovity.runtime.wrench import WrenchPath
    from glovity.record import Recorder, RecorderConfig
    from glovity.record import schema as S
    from glovity.record.taps import ft_values

    split = cpu_split()
    if split:
        os.sched_setaffinity(0, split[0])
    twin_cpus = split[1] if split else None
    ft_proc, ft_info = spawn_twin(["ft300", "--wrench", "4,2,3,0.1,0.05,0.3", "--noise-force-n", "0.3"], twin_cpus)
    fa_proc, fa_info = spawn_twin(["forearm", "--baud", "1000000", "--return-delay-time", "0"], twin_cpus)
    # By default the writer shares the path's CPU, as on a rig without twins; --writer-apart puts it
    # beside the twins (RecorderConfig.writer_cpus), which then compete with it.
    writer_cpus = tuple(sorted(split[1])) if split and writer_apart else None
    rec = Recorder(RecorderConfig(out_dir=str(root / "path"), task="bench", writer_cpus=writer_cpus)).open()
    try:
        ft = FT300(FT300Config(port=ft_info["port"]))
        fa = Forearm(
            ForearmConfig(port=fa_info["port"], baud=1000000, ramp_s=0.5),
            calibration=default_calibration([1, 2, 3, 4], "bench"),
        )
        ft.connect()
        fa.connect()
        cfg = load_map_config()
        path = WrenchPath(
            ft,
            fa,
            WrenchMapper(cfg.with_servo_limits(fa.neutral_deg, fa.min_deg, fa.max_deg)),
            DynamicWindowFilter(cfg.filter),
            config=WrenchPathConfig(latency_window=int(2 * phases * phase_s * 110) + 100),
        )
        st_ft = rec.stream("ft", S.ft(100.0))
        st_fc = rec.stream("forearm_cmd", S.forearm_cmd(100.0))
        st_glove = rec.stream("glove", S.glove(100.0))
        st_cam, ring_prod = camera_stream(rec, camera if "camera" in LOADS else "none", twin_cpus)
        direct: list[float] = []
        phase = {"name": "settle"}
        probe = Probe(phase)
        probe.wrap_writer(rec)

        # the FT thread's own CPU time from its first listener to the sync write's return: a window's wall time
        # minus it is time off the CPU (waiting for the GIL or preempted), the rest is work it did
        cpu = {"c0": 0.0, "c1": 0.0}

        def stamp(s):
            cpu["c0"] = time.thread_time()

        set_angles = fa.set_angles_deg

        def set_angles_timed(*a, **k):
            try:
                return set_angles(*a, **k)
            finally:
                cpu["c1"] = time.thread_time()

        fa.set_angles_deg = set_angles_timed
        ft.add_listener(stamp)

        def tap(s):  # before the path's own listener: the append is inside the arrival -> bytes window
            t0 = time.perf_counter()
            if st_ft.append(s.t_s, ft_values(s.wrench, s.wrench)):
                direct.append(time.perf_counter() - t0)

        if "ft" in LOADS:
            ft.add_listener(tap)
        samples: list[tuple[float, float, str]] = []
        window_cpu: list[float] = []
        pair_of: list[int] = []

        def on_cycle(info):
            samples.append((info["t_s"], info["latency_s"], phase["name"]))
            window_cpu.append(cpu["c1"] - cpu["c0"])
            pair_of.append(phase.get("pair", -1))
            if "fc" in LOADS and path.last_command_deg is not None:
                st_fc.append(fa.last_write_t, tuple(float(x) for x in path.last_command_deg))

        path.on_cycle = on_cycle
        prod = Producer(st_cam, st_glove if "glove" in LOADS else None)
        prod.start()
        path.start()
        time.sleep(2.0)  # ramp and filter settle; not measured
        saves = []
        for i in range(phases):
            phase["pair"] = i
            phase["name"] = "off"
            time.sleep(phase_s)
            rec.start_episode()
            prod.on.set()
            phase["name"] = "on"
            time.sleep(phase_s)
            phase["name"] = "save"
            prod.on.clear()
            t0 = time.monotonic()
            rep = rec.save_episode()
            saves.append((time.monotonic() - t0, rep))
            time.sleep(0.3)  # the save's writes drain before the next unrecorded phase
        path.stop()
        prod.quit.set()
        fa.close()
        ft.close()
    finally:
        if "probe" in locals():
            probe.close()
        rec.close()
        stop_twin(ft_proc)
        stop_twin(fa_proc)
        if "ring_prod" in locals() and ring_prod is not None:
            ring_prod.stop()
    lat = {p: np.array([ms * 1000 for _, ms, ph in samples if ph == p]) for p in ("off", "on")}
    lat_off = lat["off"] / 1000
    by_pair: dict[tuple[int, str], list[float]] = {}
    for (_, ms, ph), i in zip(samples, pair_of):
        by_pair.setdefault((i, ph), []).append(ms * 1000)
    pair_diffs = pair_p99_diffs(by_pair, phases)
    for ph in ("off", "on"):
        wc = np.array([c for c, (_, _, p) in zip(window_cpu, samples) if p == ph]) * 1000
        if wc.size:
            off_cpu = lat[ph] - wc
            probe.notes.append(
                f"   {ph:>3}: window on the FT thread's CPU p50 {np.percentile(wc, 50):.3f} p99 {np.percentile(wc, 99):.3f} "
                f"ms; off the CPU (GIL wait, preempted) p50 {np.percentile(off_cpu, 50):.3f} "
                f"p99 {np.percentile(off_cpu, 99):.3f} ms"
            )
    probe.busy["feeder"] = prod.busy

    def pct(a, q):
        return float(np.percentile(a, q)) if a.size else float("nan")

    cams = [r.quality["streams"].get("camera_0") for _, r in saves]
    cam_stored = sum(c["samples"] for c in cams if c)
    cam_dropped = sum(c["dropped"] for c in cams if c)
    return {
        "cycles_off": int(lat["off"].size),
        "cycles_on": int(lat["on"].size),
        "p50_off_ms": pct(lat["off"], 50),
        "p50_on_ms": pct(lat["on"], 50),
        "p99_off_ms": pct(lat["off"], 99),
        "p99_on_ms": pct(lat["on"], 99),
        "max_off_ms": pct(lat["off"], 100),
        "max_on_ms": pct(lat["on"], 100),
        "save_s": [round(s, 2) for s, _ in saves],
        "camera_frames_stored_during_path_phases": cam_stored,
        "camera_frames_dropped_during_path_phases": cam_dropped,
        "pinned": bool(split),
        "direct_p99_us": float(np.percentile(np.array(direct) * 1e6, 99)) if direct else float("nan"),
        "direct_max_us": float(np.max(direct) * 1e6) if direct else float("nan"),
        "pair_p99_diffs_ms": [round(d, 3) for d in pair_diffs],
        "pair_p99_diff_median_ms": float(np.median(pair_diffs)) if pair_diffs else float("nan"),
        "probe": probe.summary(phases * phase_s)
        + probe.notes
        + probe.attribute(
            [(t, t + lat, ph) for t, lat, ph in samples], float(np.percentile(lat_off, 99)) if lat_off.size else 1.0
        ),
    }


def inproc_loop(
    phase_s: float,
    phases: int,
    root: Path,
    rate_hz: float = 500.0,
    camera: str = "process",
    source_only: bool = False,
    writer_apart: bool = False,
) -> dict:
    """A 500 Hz control thread (the arm's servoJ rate) running the real Eq. 1-2 mapper on a wrench.

    Latency: the thread's scheduled tick -> the command computed (and, with the recorder, the FT
    sample and the command appended). No twins: immune to their faults, same recorder load
    (camera 640x480 at 30 fps and a 100 Hz stream from other threads) as the path phases.
    """
    from glovity.paths.wrench_map import WrenchMapper, load_map_config
    from glovity.record import Recorder, RecorderConfig
    from glovity.record import schema as S
    from glovity.record.taps import ft_values

    split = cpu_split()
    if split:
        os.sched_setaffinity(0, split[0])
    twin_cpus = split[1] if split else None
    cfg = load_map_config()
    mapper = WrenchMapper(cfg.with_servo_limits(np.full(4, 180.0), np.full(4, 120.0), np.full(4, 240.0)))
    rec = Recorder(
        RecorderConfig(
            out_dir=str(root / "loop"), task="bench", image_compressor=os.environ.get("BENCH_IMAGES", "none")
        )
    ).open()
    st_ft = rec.stream("ft", S.ft(rate_hz))
    st_fc = rec.stream("forearm_cmd", S.forearm_cmd(rate_hz))
    ring_prod = cam = None  # cam None: this process makes no frames
    if source_only:  # the camera source runs, nothing is recorded: its own cost
        if camera == "process":
            ring_prod = RingProducer(twin_cpus)
        elif camera == "inproc":
            cam = _Null()
    elif camera != "none":
        cam, ring_prod = camera_stream(rec, camera, twin_cpus)
    prod = Producer(cam, rec.stream("glove", S.glove(100.0)))
    prod.start()
    lat: dict[str, list[float]] = {"off": [], "on": []}
    state = {"phase": "settle", "rec": False, "pair": 0}
    pairs: dict[tuple[int, str], list[float]] = {}
    quit_ = threading.Event()

    def loop():
        period = 1.0 / rate_hz
        nxt = time.monotonic()
        k = 0
        while not quit_.is_set():
            nxt += period
            delay = nxt - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -period:
                nxt = time.monotonic()  # fell behind: a tick, not a backlog
            t = time.monotonic()
            w = np.array([4.0, 2.0, 3.0 + np.sin(k * 0.01), 0.1, 0.05, 0.3])
            cmd = mapper.map(w)
            if state["rec"]:
                st_ft.append(t, ft_values(w, w))
                st_fc.append(time.monotonic(), tuple(float(x) for x in cmd))
            done = time.monotonic()
            if state["phase"] in lat:
                lat[state["phase"]].append(max(0.0, done - nxt))  # from the scheduled tick to the command
                pairs.setdefault((state["pair"], state["phase"]), []).append(max(0.0, done - nxt))
            k += 1

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    try:
        time.sleep(1.0)
        for i in range(phases):
            state["pair"] = i
            state["phase"] = "off"
            time.sleep(phase_s)
            rec.start_episode()
            prod.on.set()
            state["rec"] = True
            state["phase"] = "on"
            time.sleep(phase_s)
            state["phase"] = "save"
            state["rec"] = False
            prod.on.clear()
            rec.save_episode()
            time.sleep(0.3)
    finally:
        quit_.set()
        th.join()
        prod.quit.set()
        rec.close()
        if ring_prod is not None:
            ring_prod.stop()
    a = {p: np.array(v) * 1000 for p, v in lat.items()}
    diffs = pair_p99_diffs(pairs, phases, scale=1000.0)
    return {
        "pair_p99_diff_median_ms": float(np.median(diffs)) if diffs else float("nan"),
        "pair_p99_diffs_ms": [round(float(d), 3) for d in diffs],
        "rate_hz": rate_hz,
        "cycles_off": int(a["off"].size),
        "cycles_on": int(a["on"].size),
        **{f"p{q}_{p}_ms": float(np.percentile(a[p], q)) for p in ("off", "on") for q in (50, 99)},
    }


def _all_cpus() -> None:
    """Undo the phases' pinning: the camera runs below (and their children) use the machine as a rig would."""
    try:
        os.sched_setaffinity(0, range(os.cpu_count() or 1))
    except (AttributeError, OSError):
        pass


def _store(rec, seconds: float) -> tuple[object, float]:
    rec.start_episode()
    time.sleep(seconds)
    t1 = time.monotonic()
    rep = rec.save_episode()
    return rep, time.monotonic() - t1


def camera_storage(seconds: float, root: Path, mode: str = "process") -> dict:
    """640x480 RGB at 30 fps for `seconds` into one episode: through the image writer process from the
    synthetic ring producer (mode "process"), or appended in this process (mode "inproc", the old path)."""
    from glovity.record import Dataset, Recorder, RecorderConfig
    from glovity.record import schema as S

    _all_cpus()
    rp = None
    peak_queue = 0
    try:
        with Recorder(RecorderConfig(out_dir=str(root / "cam"), task="camera")) as rec:
            if mode == "process":
                rp = RingProducer()
                rec.stream("camera_0", S.camera(H, W, FPS), source=rp.spec)
                rep, save_s = _store(rec, seconds)
                ep = Dataset(root / "cam").episodes[0]
                appended, refused = rp.made(ep["t_start_s"], ep["t_end_s"]), 0
            else:
                st = rec.stream("camera_0", S.camera(H, W, FPS))
                prod = Producer(st)
                prod.start()
                rec.start_episode()
                prod.on.set()
                t0 = time.monotonic()
                while time.monotonic() - t0 < seconds:
                    peak_queue = max(peak_queue, st.queued)
                    time.sleep(0.01)
                prod.on.clear()
                t1 = time.monotonic()
                rep = rec.save_episode()
                save_s = time.monotonic() - t1
                prod.quit.set()
                appended, refused = len(prod.frames_sent), prod.refused
    finally:
        if rp is not None:
            rp.stop()
    nat = Dataset(root / "cam").native(0)["camera_0"]
    r = rep.quality["streams"]["camera_0"]
    size = sum(f.stat().st_size for f in (root / "cam").rglob("*") if f.is_file())
    out = {
        "mode": mode,
        "seconds": seconds,
        "duration_s": rep.duration_s,
        "stored": int(nat.n),
        "dropped": r["dropped"],
        "refused": refused,
        "rate_hz": r["rate_hz"],
        "late_intervals": r["late"],
        "peak_queue_frames": peak_queue,
        "save_s": round(save_s, 2),
        "disk_mb": round(size / 1e6, 1),
        "raw_mb": round((nat.n + rep.steps) * H * W * 3 / 1e6, 1),  # native + table frames, uncompressed
    }
    if mode == "process":
        ks = frame_numbers(nat.values["rgb"][i] for i in range(nat.n))
        out["gaps"] = int(np.count_nonzero(np.diff(ks) != 1))
    out["appended"] = appended  # process: frames the producer stamped inside the episode's window
    shutil.rmtree(root / "cam", ignore_errors=True)
    return out


def twin_camera_storage(seconds: float, root: Path, fps: float = FPS) -> dict:
    """The world twin's own renderer process at `fps` (640x480 `scene`) into one episode via the writer process."""
    from glovity.record import Dataset, Recorder, RecorderConfig
    from glovity.record import schema as S
    from glovity.world.process import WorldTwinProcess

    _all_cpus()
    tw = WorldTwinProcess(["--devices", "ft300", "--camera", "scene", "--camera-fps", f"{fps:g}"])
    try:
        ch = tw.info["channels"]["camera"]
        time.sleep(2.0)  # the renderer's first frames are slow (caches); not judged
        with Recorder(RecorderConfig(out_dir=str(root / "twincam"), task="camera")) as rec:
            rec.stream("camera_0", S.camera(H, W, fps), source={"kind": "twin", "shm": ch["shm"]})
            rep, save_s = _store(rec, seconds)
        status = tw.statuses[-1].get("camera", {}).get("scene", {}) if tw.statuses else {}
    finally:
        tw.stop()
    nat = Dataset(root / "twincam").native(0)["camera_0"]
    r = rep.quality["streams"]["camera_0"]
    shutil.rmtree(root / "twincam", ignore_errors=True)
    return {
        "fps": fps,
        "duration_s": rep.duration_s,
        "stored": int(nat.n),
        "dropped": r["dropped"],
        "rate_hz": r["rate_hz"],
        "late_intervals": r["late"],
        "flags": sorted(rep.flag_codes()),
        "renderer_achieved_fps": status.get("achieved_fps"),
        "save_s": round(save_s, 2),
    }


def report_path(c: dict, args, rep) -> bool:
    """Print the twin path figures; False when a valid run missed the target."""
    ok = True
    added = c["p99_on_ms"] - c["p99_off_ms"]
    print(f"== control path: FT300 twin -> wrench path -> forearm twin, {args.phases} x {args.phase_s:g} s per phase")
    print(f"   cycles without / with the recorder: {c['cycles_off']} / {c['cycles_on']}  (pinned: {c['pinned']})")
    print(f"   p50  {c['p50_off_ms']:.3f} ms / {c['p50_on_ms']:.3f} ms")
    print(f"   p99  {c['p99_off_ms']:.3f} ms / {c['p99_on_ms']:.3f} ms   ratio {c['p99_on_ms'] / c['p99_off_ms']:.2f}")
    print(f"   max  {c['max_off_ms']:.3f} ms / {c['max_on_ms']:.3f} ms")
    print(
        f"   p99 difference per adjacent pair of phases: median {c['pair_p99_diff_median_ms']:+.3f} ms "
        f"{c['pair_p99_diffs_ms']} (printed only: the verdict is on the pooled p99 above)"
    )
    print(f"   inside append on the control thread: p99 {c['direct_p99_us']:.1f} us, max {c['direct_max_us']:.1f} us")
    print("\n".join(c["probe"]))
    print(
        f"   while recording: ft + forearm_cmd 100 Hz, glove 100 Hz, camera {W}x{H} at {FPS:g} fps "
        f"({c['camera_frames_stored_during_path_phases']} frames stored, "
        f"{c['camera_frames_dropped_during_path_phases']} dropped); saves {c['save_s']} s"
    )
    valid = min(c["cycles_off"], c["cycles_on"]) > 0.8 * args.phases * args.phase_s * 100
    rep.figure("twin path p99 without the recorder", c["p99_off_ms"], "ms")
    rep.figure("twin path p99 with the recorder", c["p99_on_ms"], "ms")
    if valid:
        verdict = rep.check("twin path: added p99", added, "<", TARGET_ADDED_P99_MS, "ms")
        ok &= verdict
        judged = "met" if verdict else "MISSED"
    else:  # printed as not judged, and not a verdict: only a Report check decides the exit code
        rep.figure("twin path: added p99 (INVALID run, not judged)", added, "ms")
        judged = "not judged: INVALID run, the path or its twins lost frames in a phase; see the loop below"
    print(f"   added p99 {added:+.3f} ms (target < {TARGET_ADDED_P99_MS} ms): {judged}")
    return ok


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--phase-s", type=float, default=2.0, help="length of each phase without / with the recorder")
    ap.add_argument("--phases", type=int, default=15, help="pairs of phases")
    ap.add_argument("--camera-s", type=float, default=20.0, help="length of the camera storage run")
    ap.add_argument("--no-camera", action="store_true", help="control path phases without the camera stream")
    ap.add_argument("--skip-path", action="store_true", help="only the in-process loop and the camera storage")
    ap.add_argument(
        "--camera-source-only",
        action="store_true",
        help="in the loop phases, make the camera frames but do not record them (the source's own cost)",
    )
    ap.add_argument("--writer-apart", action="store_true", help="pin the image writer to the twins' CPU")
    ap.add_argument("--writer-with-path", action="store_true", help="pin the image writer process to the path's CPU")
    ap.add_argument(
        "--camera-in-process",
        action="store_true",
        help="the old image path: frames appended in this process and written by the recorder's thread",
    )
    ap.add_argument(
        "--without",
        default="",
        help="ablation: loads the 'with' phases leave out, comma-separated (ft, fc, glove, camera)",
    )
    ap.add_argument("--skip-loop", action="store_true", help="no in-process loop run")
    ap.add_argument("--skip-camera-storage", action="store_true", help="no camera storage run")
    ap.add_argument("--skip-twin-camera", action="store_true", help="no run of the world twin's renderer")
    ap.add_argument("--twin-fps", default="30,15", help="the world twin camera's configured rates, comma-separated")
    ap.add_argument(
        "--host-priority",
        choices=PRIORITIES,
        default="realtime",
        help="this process's CPU priority, asked before any thread starts, as the shipped rig configs' [rig] "
        "priority (default realtime); the recorder's writer, the image writer and the camera source run below it",
    )
    args = ap.parse_args(argv)
    gone = {x.strip() for x in args.without.split(",") if x.strip()}
    if gone - LOADS:
        ap.error(f"--without: unknown loads {sorted(gone - LOADS)} (known: {sorted(LOADS)})")
    LOADS.difference_update(gone)
    root = Path(tempfile.mkdtemp(prefix="bench_record_", dir=os.environ.get("BENCH_DIR")))
    ok = True
    rep = Report("recording: control-path latency and camera storage")
    print(f"load average at the start: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    from glovity.priority import set_priority

    prio = set_priority(args.host_priority, "bench_record")
    print(f"host priority: asked {prio['asked']}, got {prio['got']}" + (f" ({prio['note']})" if prio["note"] else ""))
    if gone:
        print(f"ablation: the 'with' phases record without {sorted(gone)}")
    mode = "none" if args.no_camera else ("inproc" if args.camera_in_process else "process")
    WRITER_CPUS["value"] = "apart" if args.writer_apart else ("path" if args.writer_with_path else "all")
    print(
        "camera path: "
        + {
            "none": "no camera",
            "inproc": "frames appended in this process, written by the recorder's thread (the old path)",
            "process": "synthetic ring producer process -> image writer process (this process: index records)",
        }[mode]
        + (f"; image writer process on CPUs: {WRITER_CPUS['value']}" if mode == "process" else "")
    )
    try:
        c = None if args.skip_path else control_path(args.phase_s, args.phases, root, mode, args.writer_apart)
        if c is not None:
            ok &= report_path(c, args, rep)

        if not args.skip_loop:
            lp = inproc_loop(
                args.phase_s,
                args.phases,
                root,
                camera=mode,
                source_only=args.camera_source_only,
                writer_apart=args.writer_apart,
            )
            added_l = lp["pair_p99_diff_median_ms"]
            print(f"== control loop in process: {lp['rate_hz']:g} Hz thread, Eq. 1-2 mapper, same recorder load")
            print(f"   cycles without / with the recorder: {lp['cycles_off']} / {lp['cycles_on']}")
            print(f"   tick -> command p50 {lp['p50_off_ms']:.3f} ms / {lp['p50_on_ms']:.3f} ms")
            print(
                f"   tick -> command p99 {lp['p99_off_ms']:.3f} ms / {lp['p99_on_ms']:.3f} ms   "
                f"ratio {lp['p99_on_ms'] / max(lp['p99_off_ms'], 1e-9):.2f}"
            )
            print(f"   pooled p99 difference {lp['p99_on_ms'] - lp['p99_off_ms']:+.3f} ms")
            print(f"   p99 difference per adjacent pair of phases: {lp['pair_p99_diffs_ms']}")
            rep.figure("500 Hz loop p99 without the recorder (pooled)", lp["p99_off_ms"], "ms")
            rep.figure("500 Hz loop p99 with the recorder (pooled)", lp["p99_on_ms"], "ms")
            verdict = rep.check("500 Hz loop: added p99, median over pairs", added_l, "<", TARGET_ADDED_P99_MS, "ms")
            ok &= verdict
            print(
                f"   added p99, median over the pairs (the machine's load drifts less within a pair): {added_l:+.3f} ms "
                f"(target < {TARGET_ADDED_P99_MS} ms): {'met' if verdict else 'MISSED'}"
            )

        if not args.skip_camera_storage:
            s = camera_storage(args.camera_s, root, "inproc" if mode == "inproc" else "process")
            src = "synthetic ring producer -> image writer process" if s["mode"] == "process" else "in process"
            print(f"== camera storage: {W}x{H} RGB at {FPS:g} fps for {s['seconds']:g} s ({src})")
            print(
                f"   produced in the window {s['appended']}  stored {s['stored']}  dropped {s['dropped']}  "
                f"refused {s['refused']}  rate {s['rate_hz']:.2f} Hz  late intervals {s['late_intervals']}"
                + (
                    f"  gaps in the frame numbers {s['gaps']}"
                    if "gaps" in s
                    else f"  peak queue {s['peak_queue_frames']}"
                )
            )
            print(f"   save {s['save_s']} s  disk {s['disk_mb']} MB (uncompressed {s['raw_mb']} MB)")
            verdict = rep.check(
                "camera 640x480 at 30 fps: frames dropped or refused", s["dropped"] + s["refused"], "==", 0, ""
            )
            if "gaps" in s:
                verdict &= rep.check("camera: gaps in the stored frame numbers", s["gaps"], "==", 0, "")
            verdict &= rep.check(
                "camera: frames stored - produced in the window", s["stored"] - s["appended"], "==", 0, ""
            )
            ok &= verdict
            print(f"   every frame stored (target: 0 dropped): {'met' if verdict else 'MISSED'}")

        for fps in [] if args.skip_twin_camera else [float(x) for x in args.twin_fps.split(",") if x.strip()]:
            t = twin_camera_storage(args.camera_s, root, fps)
            print(
                f"== the world twin's renderer: {W}x{H} `scene` configured at {t['fps']:g} fps, {t['duration_s']:.1f} s "
                f"(load average {os.getloadavg()[0]:.1f})"
            )
            print(
                f"   stored {t['stored']}  dropped {t['dropped']}  rate {t['rate_hz']:.2f} Hz (renderer's own: "
                f"{t['renderer_achieved_fps']})  late intervals {t['late_intervals']}  flags {t['flags']}  "
                f"save {t['save_s']} s"
            )
            v = rep.check(f"twin camera at {fps:g} fps: frames dropped", t["dropped"], "==", 0, "")
            v &= rep.check(f"twin camera at {fps:g} fps: achieved rate", t["rate_hz"], ">=", 0.9 * fps, "fps")
            ok &= v
            print(f"   twin camera at {fps:g} fps, 0 dropped, >= 90 % of the rate: {'met' if v else 'MISSED'}")
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(f"load average at the end: {os.getloadavg()[0]:.2f}")
    return rep.finish()


if __name__ == "__main__":
    raise SystemExit(main())
