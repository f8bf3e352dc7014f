"""LiveView: the dashboard (or the plain log) on its own thread, at the display rate.

    view = LiveView(runtime.status, print_hz=4.0, mode="auto")   # auto: the dashboard on a terminal
    view.start()
    ...                                                          # the control paths run on their threads
    view.stop()                                                  # one last frame, the terminal restored
    view.stats()                                                 # frames, this thread's CPU time and share

The thread calls `status_fn()` (a plain dict: it never touches a device), renders it and writes it;
nothing on a control path waits for it. With `status_fn=None` the view draws what is `push`ed to it
instead (the runtime's loop already takes `Runtime.status()` once per period: taking it twice would
double its cost), one frame per push, the newest only. Its own CPU time is measured with `time.thread_time()`
around each frame, so the cost of the view is a figure, not a guess.

Modes: "tui" (rich Live, updating in place; log warnings are printed above it), "plain" (one line
per period, plus one line when a problem appears and when it clears; no escape codes), "auto"
(tui when `out` is a terminal, else plain), "off".
"""

from __future__ import annotations

import logging
import re
import sys
import threading
import time
from collections import deque
from collections.abc import Callable

from glovity import priority
from glovity.view.status import problems, teleop_view

log = logging.getLogger(__name__)

MODES = ("auto", "tui", "plain", "off")


def _is_terminal(out) -> bool:
    try:
        return bool(out.isatty())
    except (AttributeError, ValueError):
        return False


def resolve_mode(mode: str, out) -> str:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if mode == "auto":
        return "tui" if _is_terminal(out) else "plain"
    return mode


class LiveView:
    """Render `status_fn()` at `print_hz` on a thread of its own."""

    def __init__(
        self,
        status_fn: Callable[[], dict] | None,
        print_hz: float = 4.0,
        mode: str = "auto",
        out=None,
        console=None,
        clock: Callable[[], float] = time.monotonic,
        ui_fn: Callable[[], dict] | None = None,
    ) -> None:
        if not (0.0 < print_hz <= 100.0):
            raise ValueError(f"print_hz must be > 0 and <= 100 Hz, got {print_hz!r}")
        self.status_fn = status_fn
        self.period_s = 1.0 / print_hz
        self.out = out if out is not None else sys.stdout
        self.mode = resolve_mode(mode, self.out)
        self._console = console
        self._clock = clock
        self.ui_fn = ui_fn  # what the dashboard adds of its own (the keys, a notice): view["ui"]
        self._pushed: dict | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._live = None
        self._swapped: list[tuple[logging.StreamHandler, object]] = []
        self._lock = threading.Lock()
        self._frame_cpu_s: deque[float] = deque(maxlen=2000)
        self.frames = 0
        self.status_errors = 0
        self.render_errors = 0
        self.cpu_s = 0.0
        self._t_start: float | None = None
        self._t_stop: float | None = None
        # shown problems by their text with the numbers taken out ("no valid FT frame for # ms"): the text, when
        # it was last seen, how often it came back within CLEAR_AFTER_S (a flapping device)
        self._shown_problems: dict[str, dict] = {}
        self._final_status: dict | None = None
        self.last_view: dict | None = None

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> LiveView:
        if self._thread is not None or self.mode == "off":
            return self
        self._t_start = self._clock()
        if self.mode == "tui":
            self._start_live()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._thread.start()
        return self

    def stop(self, final_status: dict | None = None) -> None:
        """Stop the thread, draw one last frame (from `final_status` if given) and restore the terminal."""
        if self._thread is None:
            return
        self._final_status = final_status
        self._stop.set()  # the thread draws the last frame itself, then ends
        self._wake.set()
        self._thread.join(timeout=5.0)
        self._thread = None
        self._t_stop = self._clock()
        if self._live is not None:
            try:
                self._live.stop()
            finally:
                self._live = None
                self._restore_log_streams()

    def __enter__(self) -> LiveView:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- the terminal ------------------------------------------------------------------------------
    def _start_live(self) -> None:
        from rich.console import Console
        from rich.live import Live
        from rich.text import Text

        console = self._console or Console(file=self.out)
        self._live = Live(
            Text("waiting for the first status ..."),
            console=console,
            auto_refresh=False,  # no refresh thread of rich's own: every frame is drawn (and timed) here
            redirect_stdout=False,
            redirect_stderr=True,
            transient=False,
        )
        self._live.start()
        # Log lines go through the stderr proxy, printed above the dashboard instead of into it.
        for h in logging.getLogger().handlers:
            if isinstance(h, logging.StreamHandler) and getattr(h, "stream", None) is sys.__stderr__:
                self._swapped.append((h, h.stream))
                h.setStream(sys.stderr)

    def _restore_log_streams(self) -> None:
        for h, stream in self._swapped:
            h.setStream(stream)
        self._swapped.clear()

    def push(self, status: dict) -> None:
        """Draw `status` (push mode: the newest one pushed is drawn; the caller never waits for it)."""
        self._pushed = status
        self._wake.set()

    # -- the thread ------------------------------------------------------------------------------------
    def _run(self) -> None:
        priority.background(0, "live view")  # a frame can wait; the paths' threads of a realtime rig cannot
        if self.status_fn is None:
            self._run_pushed()
            return
        next_t = self._clock()
        while True:
            delay = next_t - self._clock()
            if self._stop.wait(max(0.0, delay)):
                self._frame(self._final_status)
                return
            self._frame(None)
            next_t += self.period_s
            now = self._clock()
            if next_t < now:  # a late frame is not caught up with a burst
                next_t = now + self.period_s

    def _run_pushed(self) -> None:
        last = None
        while True:
            self._wake.wait()
            self._wake.clear()
            status, self._pushed = self._pushed, None
            if self._stop.is_set():
                final = self._final_status if self._final_status is not None else status
                if final is not None or self.frames == 0:
                    self._frame(final if final is not None else {})
                return
            if status is None:
                continue
            t = self._clock()
            if last is not None and t - last < 0.9 * self.period_s:
                if self.mode == "plain":  # between log lines a new problem is still told at once
                    self._problems_only(status)
                continue
            last = t
            self._frame(status)

    def _problems_only(self, status: dict) -> None:
        c0 = time.thread_time()
        try:
            lines = self._problem_lines(teleop_view(status))
            if lines:
                self._write(lines)
        except Exception:  # noqa: BLE001 - as in _frame: a render bug must not end the view
            self.render_errors += 1
            log.warning("live view: rendering the status failed", exc_info=True)
        finally:
            with self._lock:
                self.cpu_s += time.thread_time() - c0

    def _frame(self, status: dict | None) -> None:
        c0 = time.thread_time()
        try:
            if status is None:
                try:
                    status = self.status_fn()
                except Exception as exc:  # noqa: BLE001 - a status that fails once must not end the view
                    self.status_errors += 1
                    log.debug("status() failed", exc_info=True)
                    status = dict(self.last_view or {})
                    status.setdefault("faults", [])
                    status["faults"] = [*status["faults"], f"status unavailable: {type(exc).__name__}: {exc}"]
            try:
                view = teleop_view(status)
                if self.ui_fn is not None:
                    view["ui"] = self.ui_fn()
                self.last_view = view
                if self.mode == "tui":
                    from glovity.view.dashboard import render

                    self._live.update(render(view), refresh=True)
                elif self.mode == "plain":
                    self._write_plain(view)
            except Exception:  # noqa: BLE001 - a render bug is logged once per message, the view goes on
                self.render_errors += 1
                log.warning("live view: rendering the status failed", exc_info=True)
        finally:
            dt = time.thread_time() - c0
            with self._lock:
                self.frames += 1
                self.cpu_s += dt
                self._frame_cpu_s.append(dt)

    def _write_plain(self, view: dict) -> None:
        from glovity.view.dashboard import plain_line

        self._write([*self._problem_lines(view), plain_line(view)])

    CLEAR_AFTER_S = 2.0  # a problem is "cleared" once it stayed away this long

    def _problem_lines(self, view: dict) -> list[str]:
        """PROBLEM once when a problem appears, cleared once it stayed away CLEAR_AFTER_S. A device that flaps
        (back within that time), or a message whose figures change ("for 62 ms", "for 71 ms"), is one
        problem, not a PROBLEM/cleared pair per frame; its clear line says how often it came back."""
        lines = []
        t = self._clock()
        now = {_problem_key(p): p for p in problems(view)}
        for key, text in sorted(now.items()):
            shown = self._shown_problems.get(key)
            if shown is None:
                lines.append(f"PROBLEM: {text}")
                self._shown_problems[key] = {"text": text, "t_seen": t, "away": False, "returns": 0}
            else:
                if shown["away"]:
                    shown["returns"] += 1
                shown.update(t_seen=t, away=False)
        for key in sorted(set(self._shown_problems) - set(now)):
            shown = self._shown_problems[key]
            shown["away"] = True
            if t - shown["t_seen"] >= self.CLEAR_AFTER_S:
                n = shown["returns"]
                lines.append(f"cleared: {shown['text']}" + (f" (it came back {n} times)" if n else ""))
                del self._shown_problems[key]
        return lines

    def _write(self, lines: list[str]) -> None:
        try:
            self.out.write("\n".join(lines) + "\n")
            self.out.flush()
        except (OSError, ValueError):  # the reader went away: the control paths go on
            self.mode = "off"

    # -- figures ---------------------------------------------------------------------------------------
    def stats(self) -> dict:
        """Frames drawn, the view thread's CPU time, its share of one core over the run, CPU per frame."""
        import numpy as np

        with self._lock:
            per = np.array(self._frame_cpu_s, dtype=float)
            frames, cpu = self.frames, self.cpu_s
        t0 = self._t_start
        t1 = self._t_stop if self._t_stop is not None else self._clock()
        wall = (t1 - t0) if t0 is not None else 0.0
        return {
            "mode": self.mode,
            "frames": frames,
            "status_errors": self.status_errors,
            "render_errors": self.render_errors,
            "cpu_s": round(cpu, 4),
            "wall_s": round(wall, 3),
            "cpu_share_pct": round(100.0 * cpu / wall, 2) if wall > 0 else None,
            "frame_cpu_ms_p50": round(float(np.percentile(per, 50)) * 1e3, 3) if per.size else None,
            "frame_cpu_ms_p99": round(float(np.percentile(per, 99)) * 1e3, 3) if per.size else None,
        }


KEYS_HELP = (("e", "re-engage the arm"), ("q", "quit (stop safe, summary)"))


class TeleopView:
    """The runtime's `StatusView` seam (runtime/teleop.py: `start(runtime)`, `update(status)`, `stop()`)
    for the dashboard, the plain log and, with a `VizConfig`, the 3D view.

    `update(status)` hands the status the runtime's loop took to the dashboard's thread (push: the loop
    never waits for a render, and `Runtime.status()` is taken once per period, not twice); with
    `pull=True` (a command that has only a status function and calls no update) the view's thread
    calls `runtime.status()` itself. The 3D view reads `runtime.status()` and the newest world snapshot
    (`runtime.world_state()`, the twin's; else it draws the arm from FK of the measured joints) at its
    own rate. `stop()` draws the last frame and keeps `cost_lines()` (what the views cost) for the summary.

    On a terminal (the dashboard) with a terminal on stdin, keys act at once: `e` re-engages the arm
    (`runtime.engage_arm()`: the arm path resumes on the next fresh pose), `q` asks the run to end
    (`quit_requested`: the caller's `stop_when`; every device is made safe as at the end of
    --duration-s). Ctrl-C stops as always. `extra` views (e.g. the runtime's JsonView) get every call too.
    """

    def __init__(
        self,
        print_hz: float | None = 4.0,
        mode: str = "auto",
        viz=None,
        out=None,
        console=None,
        keys: bool = True,
        stdin=None,
        extra=(),
        pull: bool = False,
    ) -> None:
        self.print_hz = print_hz
        self.mode = mode
        self.viz_config = viz
        self.out = out if out is not None else sys.stdout
        self.console = console
        self.keys_wanted = keys
        self.stdin = stdin
        self.extra = list(extra)
        self.pull = pull
        self.live: LiveView | None = None
        self.viz = None
        self.keys = None
        self.runtime = None
        self.quit_requested = False
        self.engage_requests = 0
        self.notice: str | None = None
        self._last: dict | None = None

    def start(self, runtime) -> None:
        self.runtime = runtime
        for v in self.extra:
            v.start(runtime)
        mode = resolve_mode(self.mode, self.out)
        if mode == "plain" and getattr(runtime, "config", None) is not None:
            self._line(f"teleop: {runtime.config.summary()}; ports {getattr(runtime, 'ports', {})}")
        ui_fn = None
        if mode == "tui" and self.keys_wanted:
            from glovity.view.keys import KeyReader

            reader = KeyReader(self.stdin if self.stdin is not None else sys.stdin, self._on_key)
            if reader.start():
                self.keys = reader
                ui_fn = self._ui
        status_fn = runtime.status if self.pull else None
        hz = self.print_hz or (4.0 if mode == "tui" else 1.0)  # None: the dashboard 4 Hz, a log 1 line/s
        self.live = LiveView(status_fn, hz, mode, self.out, self.console, ui_fn=ui_fn).start()
        if self.viz_config is not None:
            from glovity.view.viz import VizView

            world_fn = getattr(runtime, "world_state", None)
            try:
                self.viz = VizView(runtime.status, self.viz_config, world_fn=world_fn if callable(world_fn) else None)
                self.viz.start()
            except BaseException:
                self.viz = None
                self._stop_keys()
                self.live.stop()
                raise

    def update(self, status: dict) -> None:
        self._last = status
        if self.live is not None and not self.pull:
            self.live.push(status)
        for v in self.extra:
            v.update(status)

    def stop(self) -> None:
        self._stop_keys()
        if self.viz is not None:
            self.viz.stop()
        if self.live is not None:
            self.live.stop(self._last)
        for v in self.extra:
            v.stop()

    def stop_when(self, runtime=None) -> bool:
        """For `run_teleop(stop_when=...)`: true once the operator pressed the quit key."""
        return self.quit_requested

    # -- keys ------------------------------------------------------------------------------------------
    def _ui(self) -> dict:
        return {"keys": KEYS_HELP, "engage_key": "e", "notice": self.notice}

    def _on_key(self, ch: str) -> None:
        k = ch.lower()
        if k == "e":
            engage = getattr(self.runtime, "engage_arm", None)
            if engage is None or getattr(self.runtime, "arm_teleop", True) is None:
                self.notice = "e: this rig has no arm path to re-engage"
                return
            engage()
            self.engage_requests += 1
            self.notice = f"re-engage requested ({self.engage_requests}x): the arm follows from the next fresh pose"
        elif k == "q":
            self.quit_requested = True
            self.notice = "quit: stopping, every device is made safe and read back"
        elif ch in ("\n", "\r", " "):
            pass
        else:
            self.notice = f"key {ch!r}: e re-engages the arm, q quits, Ctrl-C stops"
        if self.live is not None and self._last is not None and not self.pull:
            self.live.push(self._last)  # show the notice now, not at the next period

    def _stop_keys(self) -> None:
        if self.keys is not None:
            self.keys.stop()
            self.keys = None

    def _line(self, text: str) -> None:
        try:
            self.out.write(text + "\n")
            self.out.flush()
        except (OSError, ValueError):
            pass

    def cost_lines(self) -> list[str]:
        """One line per view: frames and the CPU it took (its thread's time), as a share of one core."""
        lines = []
        if self.live is not None and self.live.mode != "off":
            s = self.live.stats()
            lines.append(
                f"  view     {s['mode']}: {s['frames']} frames, {s['cpu_s']:.2f} s CPU "
                f"({_pct(s['cpu_share_pct'])} of one core), {_ms(s['frame_cpu_ms_p50'])} per frame"
            )
        if self.viz is not None:
            s = self.viz.stats()
            where = self.viz.config.save_path or "the viewer"
            lines.append(
                f"  3D view  {s['frames']} frames to {where}, {s['cpu_s']:.2f} s CPU ({_pct(s['cpu_share_pct'])} "
                "of one core)" + (f", {s['errors']} failed" if s["errors"] else "")
            )
        if self.engage_requests:
            lines.append(f"  keys     arm re-engaged {self.engage_requests}x from the dashboard")
        return lines


def _problem_key(text: str) -> str:
    return _NUMBER.sub("#", text)


_NUMBER = re.compile(r"\d+(?:\.\d+)?")


def _pct(x) -> str:
    return "-" if x is None else f"{x:.1f}%"


def _ms(x) -> str:
    return "-" if x is None else f"{x:.2f} ms"
