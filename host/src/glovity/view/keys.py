"""Single keys from the operator's terminal while the dashboard runs (the re-engage key, quit).

    keys = KeyReader(sys.stdin, on_key).start()     # False when stdin is not a terminal in the foreground
    ...                                             # on_key("e") on the reader's thread, per key pressed
    keys.stop()                                     # the terminal's mode restored

The terminal is put in cbreak mode (no line buffering, no echo; Ctrl-C still raises SIGINT, so the
runtime's safe stop is unchanged) and restored on stop(), also at interpreter exit. The reader waits
in select() with a short timeout, so stop() never waits for a key.
"""

from __future__ import annotations

import atexit
import logging
import os
import select
import threading
from collections.abc import Callable

log = logging.getLogger(__name__)


def _foreground(fd: int) -> bool:
    """A background job must not change its terminal (tcsetattr would stop it with SIGTTOU); a terminal
    that is not this process's controlling one has no job control."""
    try:
        return os.tcgetpgrp(fd) == os.getpgrp()
    except OSError:
        return True


class KeyReader:
    def __init__(self, stream, on_key: Callable[[str], None], poll_s: float = 0.1) -> None:
        self.stream = stream
        self.on_key = on_key
        self.poll_s = poll_s
        self._fd: int | None = None
        self._saved = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.keys = 0

    def start(self) -> bool:
        """Start reading keys; False (and nothing changed) when the stream is not a terminal we may own."""
        try:
            import termios
            import tty

            fd = self.stream.fileno()
            if not os.isatty(fd) or not _foreground(fd):
                return False
            self._saved = termios.tcgetattr(fd)
            tty.setcbreak(fd, termios.TCSANOW)
        except (AttributeError, ValueError, OSError, ImportError) as exc:
            log.debug("no key input: %s", exc)
            return False
        self._fd = fd
        atexit.register(self._restore)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="view-keys", daemon=True)
        self._thread.start()
        return True

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._restore()

    def _restore(self) -> None:
        if self._fd is None or self._saved is None:
            return
        import termios

        try:
            termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)
        except (OSError, termios.error):
            pass
        self._saved = None
        atexit.unregister(self._restore)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._fd], [], [], self.poll_s)
                if not ready:
                    continue
                data = os.read(self._fd, 64)
            except (OSError, ValueError):
                return  # the terminal went away: no more keys, the run goes on
            if not data:
                return
            for ch in data.decode("utf-8", "replace"):
                self.keys += 1
                try:
                    self.on_key(ch)
                except Exception:  # noqa: BLE001 - a key handler's bug must not end key input
                    log.warning("key %r: handler failed", ch, exc_info=True)
