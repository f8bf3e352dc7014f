"""Signal handling shared by every long-running command."""

from __future__ import annotations

import contextlib
import signal
import sys
import threading


@contextlib.contextmanager
def sigterm_as_interrupt():
    """SIGTERM unwinds like Ctrl-C, so every device is still left safe on the way out. Inside
    `stop_on_signals` (every `glovity` command) it changes nothing: that handler already does it, once."""
    if threading.current_thread() is not threading.main_thread() or getattr(
        signal.getsignal(signal.SIGTERM), "glovity_once", False
    ):
        yield
        return

    def _raise(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, _raise)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


@contextlib.contextmanager
def stop_on_signals(notice=None):
    """Ctrl-C (SIGINT) and SIGTERM both raise KeyboardInterrupt, once: the code then unwinds and leaves
    every device safe (neutral, torque off, ERMs off). A second signal while it does so is reported and
    ignored, so an impatient second Ctrl-C cannot cut a torque-off short; a third one forces the exit."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    say = notice or (lambda msg: print(msg, file=sys.stderr, flush=True))
    count = 0

    def _handler(signum, frame):
        nonlocal count
        count += 1
        if count == 2:
            say("glovity: stopping: leaving the devices safe first (send the signal once more to force)")
            return
        raise KeyboardInterrupt

    _handler.glovity_once = True
    old_int = signal.signal(signal.SIGINT, _handler)
    old_term = signal.signal(signal.SIGTERM, _handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
