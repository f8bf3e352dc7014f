"""`glovity record` as a library: teleop (the runtime) plus recording (the Recorder), episode by episode.

    s = RecordSession(RecordOptions(out_dir="data/pageflip"))   # no I/O
    s.start()             # the dataset opened (locked), the rig started, every stream it runs tapped
    s.start_episode()     # key r: on the world twin a scripted operator run of the task starts with it
    report = s.save()     # key s: the quality gates, the world's success detector and failure type
    s.discard()           # key d
    result = s.stop()     # key q: an open episode is discarded, the rig stopped safe and read back
    s.status()            # Runtime.status() plus status["record"] (the dashboard's section)

`run_record(opts, view, keys)` is what the CLI runs: the status loop of `glovity teleop` with the keys
(interactive) or `--episodes N --episode-s S` (non-interactive), the summary and the exit code.

Every exit path (the end, Ctrl-C, SIGTERM, a fault, an error) goes through `stop()`: the episode being
recorded is discarded (it lives in the dataset's staging area only, so it is never half-visible; a
SIGKILL leaves it there for the next open to discard or `--recover`), then the runtime's stop leaves
every device safe and reads it back.

The world twin has no scene reset: an episode starts a fresh operator run (its own seed) on the scene as
the previous run left it (a flipped page stays flipped); the episode's meta says which (`scene`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import threading
from dataclasses import dataclass, field

from glovity.errors import ConfigError
from glovity.runtime.clock import now

log = logging.getLogger(__name__)

EXIT_FLAGGED = 3  # every device left safe, but a saved episode failed a quality gate


@dataclass
class RecordOptions:
    out_dir: str = ""
    config: str | None = None  # a rig config (TOML); None: configs/sim.toml (the world twin)
    task: str | None = None  # the episodes' task name (default: the twin's task, else the rig's name)
    episodes: int | None = None  # non-interactive: record this many episodes, then exit
    episode_s: float | None = None  # each this long (default: the rig config's record.episode_s)
    status_period_s: float = 0.25
    recover_partial: bool = False  # an episode cut off by an earlier crash becomes a flagged episode
    seed: int | None = None  # the first operator run's seed (default: the twin's seed); +1 per episode
    fresh_scene: bool = False  # --episodes on the world twin: a new world (seed + k) for episode k

    def validate(self) -> None:
        if not self.out_dir:
            raise ConfigError("--out: give the dataset directory")
        if self.episodes is not None and not 1 <= self.episodes <= 100_000:
            raise ConfigError(f"--episodes: {self.episodes} is out of range (allowed: 1..100000)")
        if self.episode_s is not None and not 0.5 <= self.episode_s <= 86400.0:
            raise ConfigError(f"--episode-s: {self.episode_s} is out of range (allowed: 0.5..86400 s)")


@dataclass
class RecordResult:
    exit_code: int
    summary: list[str]
    reports: list = field(default_factory=list)  # EpisodeReport of every saved episode
    problems: list[str] = field(default_factory=list)
    interrupted: bool = False
    status: dict | None = None


class RecordSession:
    """See the module docstring. `cameras`: `record.cameras.Camera` objects to record as camera_0, ...
    (each on its own CameraStreamer thread); the CLI passes none until the rig config names a camera."""

    # samples stamped before the save reach the recorder this late at most: a path's cycle runs after the
    # arrival it stamps, and on a loaded 2-core host that was seen up to ~0.3 s (the wrench path's max)
    END_GRACE_S = 0.5

    def __init__(self, opts: RecordOptions, rig_config=None, cameras=(), out=None) -> None:
        opts.validate()
        self.opts = opts
        self._rig_config = rig_config
        self.cameras = list(cameras)
        self.out = out or sys.stdout
        self.config = None
        self.runtime = None
        self.recorder = None
        self.control = None  # world twin's ControlClient
        self.tap = None
        self._streamers: list = []
        self.state = "idle"
        self.saved = 0
        self.discarded = 0
        self.started = 0
        self.reports: list = []
        self.last_flags: list[str] = []
        self.t_episode_s: float | None = None
        self.target_s: float | None = None
        self._ctl = threading.RLock()  # the keys' thread and the main loop
        self._run_seed: int | None = None
        self._results_before = 0
        self._fresh = True  # the world's scene is as built (no run has touched it yet)
        self._report = None
        self.earlier_reports: list = []  # StopReports of the rigs stopped for a fresh scene (new_scene)
        self.world_seed: int | None = None

    # -- start ------------------------------------------------------------------------------------
    def start(self) -> RecordSession:
        from glovity.record import Recorder, RecorderConfig
        from glovity.record.quality import QualityConfig
        from glovity.runtime.rig_config import default_config_path, load_rig_config
        from glovity.runtime.runtime import Runtime

        cfg = self._rig_config or load_rig_config(self.opts.config or default_config_path())
        if cfg.twin is not None and cfg.twin.kind == "world" and cfg.twin.operator != "none":
            # one scripted run per episode, started with the episode (not once at start-up)
            cfg = dataclasses.replace(cfg, twin=dataclasses.replace(cfg.twin, operator_start="manual"))
        if self.opts.fresh_scene and (cfg.twin is None or cfg.twin.kind != "world"):
            raise ConfigError(
                f"--fresh-scene: {cfg.source or 'the rig config'} has no world twin ([twin] kind = 'world'); "
                "a real scene is reset by hand"
            )
        self.config = cfg
        self.world_seed = self._first_seed = cfg.twin.seed if cfg.twin is not None else None
        rc = cfg.record
        self.target_s = self.opts.episode_s if self.opts.episode_s is not None else None
        self.task = self.opts.task or (cfg.twin.task if cfg.twin is not None else (cfg.rig.name or "demo"))
        # the dataset first: a directory that is locked or not a dataset fails before any device moves
        self.recorder = Recorder(
            RecorderConfig(
                out_dir=self.opts.out_dir,
                task=self.task,
                table_rate_hz=rc.table_rate_hz,
                recover_partial=self.opts.recover_partial,
                end_grace_s=self.END_GRACE_S,
                quality=QualityConfig(contact_threshold_n=rc.contact_threshold_n),
            )
        )
        self.recorder.open()
        try:
            self.runtime = Runtime(cfg)
            self.runtime.start()
            self._attach()
        except BaseException:
            self._close_recorder()
            raise
        return self

    def _attach(self) -> None:
        from glovity.record import schema as S
        from glovity.record.cameras import CameraStreamer
        from glovity.record.taps import tap_rig

        rt = self.runtime
        self.tap = tap_rig(self.recorder, rt)
        cam_cfg = getattr(self.config, "camera", None)  # [camera] (branch camera): the image path's own source
        if cam_cfg is not None and cam_cfg.kind != "none" and "camera_0" not in self.recorder.streams:
            self.recorder.stream(
                "camera_0", S.camera(cam_cfg.height, cam_cfg.width, cam_cfg.fps), source=cam_cfg.spec(rt.twin_info)
            )
        if not self._streamers:
            for i, cam in enumerate(self.cameras, start=1 if cam_cfg is not None and cam_cfg.kind != "none" else 0):
                cam.connect()
                st = self.recorder.stream(f"camera_{i}", S.camera(cam.height, cam.width, cam.fps))
                self._streamers.append(CameraStreamer(cam, st).start())
        chans = (rt.twin_info or {}).get("channels") or {}
        if chans.get("control") and self.config.twin.operator != "none":
            from glovity.world.channels import ControlClient

            self.control = ControlClient(chans["control"]).connect()
        if not self.has_camera:
            log.info(
                "recording without a camera: the rig config names no camera source (configs/sim-camera.toml adds the twin's)"
            )

    @property
    def has_camera(self) -> bool:
        return any(n.startswith("camera_") for n in self.streams)

    @property
    def streams(self) -> list[str]:
        return sorted(self.recorder.streams) if self.recorder is not None else []

    # -- the keys / the API ---------------------------------------------------------------------------
    def start_episode(self, meta: dict | None = None) -> int:
        """Start recording (on the world twin with a fresh operator run); returns the episode's index."""
        with self._ctl:
            if self.state != "idle":
                raise RuntimeError(f"start_episode: an episode is already {self.state}")
            info: dict = {"rig": self.config.summary()}
            if self.started == 0:
                info["settled"] = self._settle()
            if self.control is not None:
                self._stop_operator_run()
                base = self.opts.seed if self.opts.seed is not None else self._first_seed
                self._run_seed = base + self.started
                self._results_before = len(self.control.query("operator").get("results") or [])
                reply = self.control.operator("start", seed=self._run_seed)
                if not reply.get("ok"):
                    raise RuntimeError(f"world twin: the operator run did not start: {reply.get('error')}")
                engaged = self._wait_engaged(self.ENGAGE_TIMEOUT_S)
                info.update(
                    arm_engaged_at_start=engaged,
                    operator_seed=self._run_seed,
                    feedback=reply.get("feedback"),
                    world_seed=self.config.twin.seed,
                    scene="fresh" if self._fresh else "as the previous run left it (the world has no reset)",
                )
            self.recorder.start_episode(self.task, {**info, **(meta or {})})
            self.started += 1
            self._fresh = False
            self.t_episode_s = now()
            self.state = "recording"
            return self.recorder.episodes_saved

    # The first episode waits for the rig to settle: every path out of its safe state and every device OK for
    # SETTLE_S, at least SETTLE_AFTER_START_S after the runtime started (the hand's start-up ramp, the RH56's
    # first force reads), so a start-up transient is not flagged against the demonstration. After
    # SETTLE_TIMEOUT_S it records anyway (its flags then say what was wrong) and meta["settled"] is False.
    SETTLE_S = 1.0
    SETTLE_AFTER_START_S = 2.0
    SETTLE_TIMEOUT_S = 15.0

    def _settle(self) -> bool:
        rt = self.runtime
        t_end = now() + self.SETTLE_TIMEOUT_S
        ok_since: float | None = None
        ev = threading.Event()
        while now() < t_end:
            st = rt.status()
            ok = all(not p.get("safe") for p in st["paths"].values()) and all(
                h["state"] == "ok" for h in (st.get("devices") or {}).values()
            )
            t = now()
            ok_since = (ok_since or t) if ok else None
            if ok_since is not None and t - ok_since >= self.SETTLE_S and t - rt.t_start_s >= self.SETTLE_AFTER_START_S:
                return True
            ev.wait(0.05)
        log.warning(
            "the rig did not settle within %.0f s (a path safe or a device not OK); recording anyway",
            self.SETTLE_TIMEOUT_S,
        )
        return False

    # the episode starts when the operator has taken the arm (its clutch in), so the arm's command stream
    # runs from the first sample; a run that does not engage within this is recorded anyway (meta says so)
    ENGAGE_TIMEOUT_S = 10.0

    def _wait_engaged(self, timeout_s: float) -> bool | None:
        at = self.runtime.arm_teleop
        if at is None:
            return None
        t0 = now()
        t_end = t0 + timeout_s
        ev = threading.Event()
        while now() < t_end:
            # engaged now, or engaged since the run started (and already made safe again by a stale input)
            if at.path.state == "engaged" or any(t >= t0 and what == "engaged" for t, what in list(at.events)):
                return True
            ev.wait(0.01)
        log.warning("the operator's run did not engage the arm within %.0f s; recording anyway", timeout_s)
        return False

    def elapsed_s(self) -> float | None:
        return None if self.t_episode_s is None or self.state == "idle" else now() - self.t_episode_s

    def _world_outcome(self) -> tuple[bool | None, str | None, dict]:
        """The world's success detector now, and the failure type: the run's own when it ended, else the
        phase it was cut off in."""
        if self.control is None:
            return None, None, {}
        st = self.control.query("status")
        det = st.get("task") or {}
        op = st.get("operator") or {}
        results = (op.get("results") or [])[self._results_before :]
        success = det.get("success")
        success = None if success is None else bool(success)
        failure = None
        run = results[-1] if results else None
        if run is not None:
            success = bool(run.get("success"))
            failure = run.get("failure")
        elif not success:
            failure = f"episode ended before the operator's run did (phase {op.get('phase')})"
        keep = ("task", "success", "failure", "duration_s", "peak_force_n", "peak_torque_nm", "contact_felt")
        world = {
            "detector": det,
            "operator_phase": op.get("phase"),
            "run": None if run is None else {k: run.get(k) for k in keep if k in run},
        }
        return success, (None if success else failure), world

    def _stop_operator_run(self) -> None:
        if self.control is None:
            return
        try:
            if self.control.query("operator").get("running"):
                self.control.operator("stop")
        except Exception as exc:  # noqa: BLE001 - the twin may be gone; the runtime reports that
            log.warning("world twin: stopping the operator run failed: %s", exc)

    def save(self, progress=None):
        """Save the episode with its gates (and the world's success detector); returns its EpisodeReport."""
        with self._ctl:
            if self.state != "recording":
                raise RuntimeError("save: no episode is being recorded")
            self.state = "saving"
            try:
                try:
                    success, failure, world = self._world_outcome()
                except Exception as exc:  # noqa: BLE001 - a twin that does not answer: no detector verdict
                    log.warning("world twin: no success detector reading: %s", exc)
                    success, failure, world = None, None, {"error": str(exc)}
                rep = self.recorder.save_episode(
                    success=success, failure=failure, meta={"world": world} if world else None, progress=progress
                )
            except BaseException:
                self._abandon()
                raise
            finally:
                self._stop_operator_run()
            self.saved += 1
            self.reports.append(rep)
            self.last_flags = [f["code"] + (f" {f['stream']}" if f.get("stream") else "") for f in rep.flags]
            self.state = "idle"
            self.t_episode_s = None
            return rep

    def discard(self) -> None:
        with self._ctl:
            if self.state != "recording":
                raise RuntimeError("discard: no episode is being recorded")
            try:
                self.recorder.discard_episode()
            finally:
                self._stop_operator_run()
                self.discarded += 1
                self.state = "idle"
                self.t_episode_s = None

    def _abandon(self) -> None:
        """A save that failed: nothing of the episode may stay visible (the recorder never committed it)."""
        self.state = "idle"
        self.t_episode_s = None
        self.discarded += 1

    def new_scene(self, world_seed: int) -> None:
        """A fresh world (the twin has no scene reset): stop the rig safe (read back, kept in
        `earlier_reports`), start it again on `glovity twin world --seed world_seed`, tap it again. Idle only."""
        from glovity.runtime.runtime import Runtime

        with self._ctl:
            if self.state != "idle":
                raise RuntimeError(f"new_scene: an episode is {self.state}")
            if self.config.twin is None or self.config.twin.kind != "world":
                raise RuntimeError("new_scene: only the world twin has scenes")
            self._detach()
            self.earlier_reports.append(self.runtime.stop())
            cfg = dataclasses.replace(self.config, twin=dataclasses.replace(self.config.twin, seed=int(world_seed)))
            self.config, self.world_seed = cfg, int(world_seed)
            self.runtime = Runtime(cfg)
            self.runtime.start()
            self._attach()
            self._fresh = True

    def _detach(self) -> None:
        if self.tap is not None:
            self.tap.remove()
            self.tap = None
        if self.control is not None:
            self.control.close()
            self.control = None

    def engage_arm(self) -> None:
        if self.runtime is not None:
            self.runtime.engage_arm()

    # -- status -------------------------------------------------------------------------------------
    def record_status(self) -> dict:
        el = self.elapsed_s()
        return {
            "state": self.state,
            "episode": (self.recorder.episodes_saved if self.recorder is not None else 0),
            "saved": self.saved,
            "discarded": self.discarded,
            "elapsed_s": None if el is None else round(el, 3),
            "target_s": self.target_s,
            "streams": self.streams,
            "last_flags": list(self.last_flags),
            "out": str(self.opts.out_dir),
        }

    # what a StatusView's start(runtime) reads (the session stands in for the runtime, so the views see
    # status["record"])
    @property
    def ports(self) -> dict:
        return self.runtime.ports

    @property
    def warnings(self) -> list[str]:
        return self.runtime.warnings

    def status(self) -> dict:
        st = self.runtime.status()
        st["record"] = self.record_status()
        return st

    # -- stop ---------------------------------------------------------------------------------------
    def stop(self):
        """Discard an open episode, detach, close the dataset, stop the rig safe; returns the StopReport."""
        if self._report is not None:
            return self._report
        with self._ctl:
            if self.state == "recording" and self.recorder is not None:
                try:
                    self.recorder.discard_episode()
                    self.discarded += 1
                    print("recording: the open episode was discarded (not saved)", file=self.out, flush=True)
                except Exception as exc:  # noqa: BLE001 - the staging area is discarded on the next open
                    log.warning("discarding the open episode failed: %s", exc)
                self.state = "idle"
            self._stop_operator_run()
            for s in self._streamers:
                try:
                    s.stop()
                except Exception:  # noqa: BLE001
                    log.exception("camera streamer stop failed")
            self._detach()
            self._close_recorder()
            for cam in self.cameras:
                try:
                    cam.close()
                except Exception:  # noqa: BLE001
                    log.exception("camera close failed")
            self._report = self.runtime.stop() if self.runtime is not None else None
            return self._report

    def _close_recorder(self) -> None:
        if self.recorder is not None:
            try:
                self.recorder.close()
            except Exception as exc:  # noqa: BLE001 - the rig is still stopped safe after this
                log.error("closing the dataset failed: %s", exc)

    def __enter__(self) -> RecordSession:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


# -- the command ----------------------------------------------------------------------------------------


class Keys:
    """The recording keys from the operator's terminal (`view.keys.KeyReader`: cbreak mode, restored at the
    end), queued for the main loop: r start an episode, s save, d discard, e re-engage the arm, q quit."""

    HELP = "keys: r start episode, s save, d discard, e re-engage arm, q quit (Ctrl-C stops too)"

    def __init__(self, stream=None) -> None:
        self.stream = stream or sys.stdin
        self.pending: list[str] = []
        self._lock = threading.Lock()
        self._reader = None

    def start(self) -> bool:
        """False when the stream is not a terminal this process may own (then there are no keys)."""
        from glovity.view.keys import KeyReader

        self._reader = KeyReader(self.stream, self._on_key)
        return self._reader.start()

    def _on_key(self, ch: str) -> None:
        ch = ch.lower()
        if ch in ("r", "s", "d", "e", "q"):
            with self._lock:
                self.pending.append(ch)

    def take(self) -> list[str]:
        with self._lock:
            out, self.pending = self.pending, []
        return out

    def stop(self) -> None:
        if self._reader is not None:
            self._reader.stop()
            self._reader = None


def _say(out, text: str) -> None:
    out.write(text + "\n")
    out.flush()


def report_lines(rep) -> list[str]:
    """An episode's save report: the summary line and one line per failed gate."""
    lines = [f"saved {rep.summary()}" + ("" if rep.ok else "  [FLAGGED]")]
    for f in rep.flags:
        lines.append(f"  flag {f['code']}" + (f" {f['stream']}" if f.get("stream") else "") + f": {f['detail']}")
    return lines


def run_record(opts: RecordOptions, view=None, keys: Keys | None = None, out=None, rig_config=None) -> RecordResult:
    """Record until the episodes are done (non-interactive), `q`, Ctrl-C/SIGTERM or a fault. Exit codes: 1 a
    device problem (as `glovity teleop`), 130 interrupted, 3 a saved episode failed a gate, else 0."""
    from glovity.runtime.teleop import LogView, _path_problems, _Peaks, _unrecovered, summary_lines

    out = out or sys.stdout
    session = RecordSession(opts, rig_config=rig_config, out=out)
    view = view or LogView(out)
    peaks = _Peaks()
    problems: list[str] = []
    interrupted = False
    st = None
    session.start()  # on failure everything it opened is closed and safe again
    first_seed = session.world_seed
    if opts.episode_s is None:
        session.target_s = session.config.record.episode_s if opts.episodes is not None else None
    wake = threading.Event()
    from glovity.record.progress import Progress

    counter = Progress("recording", out=out, every_s=1.0)
    try:
        view.start(session)
        # the dashboard shows the recorder's section itself; the counter is for a log or a plain terminal
        tui = getattr(getattr(view, "live", None), "mode", None) == "tui"
        _say(out, f"recording to {opts.out_dir}: streams {', '.join(session.streams)}")
        if not session.has_camera:
            _say(
                out,
                "recording without a camera: the rig config names no camera source (configs/sim-camera.toml adds the twin's)",
            )
        chans = (session.runtime.twin_info or {}).get("channels")
        if chans:
            _say(out, f"world twin channels: {json.dumps(chans)}")
        if keys is not None:
            _say(out, Keys.HELP)
        todo = opts.episodes
        while True:
            if todo is not None and session.state == "idle":
                done = session.saved + session.discarded
                if done >= todo:
                    break
                if opts.fresh_scene and done > 0:
                    seed = first_seed + done
                    _say(out, f"new scene: the world twin restarted with seed {seed}")
                    session.new_scene(seed)
                    view.update(session.status())
                session.start_episode()
                _say(out, f"episode {session.recorder.episodes_saved}: recording {session.target_s:g} s")
            if todo is not None and session.state == "recording" and session.elapsed_s() >= (session.target_s or 0.0):
                _save_and_report(session, out)
            if session.state == "recording" and not tui:
                counter.note(_counter_text(session))
            quit_now = False
            for k in keys.take() if keys is not None else ():
                quit_now |= _on_key(session, k, out)
            if quit_now:
                break
            wake.wait(opts.status_period_s)
            st = session.status()
            peaks.add(st)
            view.update(st)
            died = session.runtime.problems_now()
            if died:
                problems += died
                break
    except KeyboardInterrupt:
        interrupted = True
    except Exception as exc:  # noqa: BLE001 - reported, and the rig still stops safe below
        problems.append(f"recording failed: {type(exc).__name__}: {exc}")
        log.debug("recording failed", exc_info=True)
    finally:
        try:
            st = session.status()
            peaks.add(st)
        except Exception as exc:  # noqa: BLE001
            problems.append(f"reading the final status failed: {type(exc).__name__}: {exc}")
        report = session.stop()
        try:
            view.stop()
        except Exception:  # noqa: BLE001
            log.exception("the live view failed to stop")
    for rep in [*session.earlier_reports, report]:
        problems += _unrecovered(rep.devices)
        problems += rep.problems
    problems += _path_problems(st)
    problems = list(dict.fromkeys(problems))
    flagged = [r for r in session.reports if not r.ok]
    code = 1 if problems else (130 if interrupted else (EXIT_FLAGGED if flagged else 0))
    lines = summary_lines(st, report, peaks.d, session.runtime, problems)
    lines.insert(
        -1,
        f"  record   {session.saved} saved ({len(flagged)} flagged), {session.discarded} discarded, to {opts.out_dir}",
    )
    return RecordResult(code, lines, list(session.reports), problems, interrupted, st)


def _on_key(session: RecordSession, k: str, out) -> bool:
    try:
        if k == "q":
            return True
        if k == "r" and session.state == "idle":
            _say(out, f"episode {session.start_episode()}: recording (s save, d discard)")
        elif k == "s" and session.state == "recording":
            _save_and_report(session, out)
        elif k == "d" and session.state == "recording":
            session.discard()
            _say(out, "episode discarded")
        elif k == "e":
            session.engage_arm()
    except RuntimeError as exc:
        _say(out, f"key {k}: {exc}")
    return False


def _save_and_report(session: RecordSession, out) -> None:
    """Save with a live counter while a long episode's frames are copied into the table; print the gates."""
    from glovity.record.progress import Progress

    bar = Progress("saving frames", unit="frames", out=out)
    try:
        rep = session.save(progress=bar.update)
    finally:
        bar.close()
    for ln in report_lines(rep):
        _say(out, ln)


def _counter_text(session: RecordSession) -> str:
    tgt = session.target_s
    return (
        f" episode {session.recorder.episodes_saved}: {session.elapsed_s() or 0.0:.1f}"
        + (f" of {tgt:g} s" if tgt else " s")
        + f"; {session.saved} saved, {session.discarded} discarded"
    )
