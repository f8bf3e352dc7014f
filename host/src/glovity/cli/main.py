"""Entry point of the `glovity` console script.

`main` parses (every value through `cli/_args.py`), then `run` calls the command with the exit-code
convention every command follows:

    0    done
    1    a device error, a device lost and not recovered, a safe action that failed
    2    bad input: an argument or a config value (one line naming the option or dotted key,
         the value and the allowed range), or a prompt that got no answer (stdin closed)
    130  stopped by Ctrl-C or SIGTERM (both unwind the same way, leaving the devices safe)

Errors are one line on stderr; `-v` (accepted before or after the noun and the verb) adds the
traceback and info logging, `-vv` debug logging.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import pkgutil
import select
import sys
import threading
from collections.abc import Callable

from glovity import __version__
from glovity.cli._args import GlovityArgumentParser
from glovity.errors import ConfigError, GlovityError

NOUN_HELP = {
    "glove": "the haptic glove: monitor, calibrate, haptics test",
    "twin": "serve an emulated device (a twin) on a pseudo-terminal",
    "ft": "the Robotiq FT300 force-torque sensor",
    "wrench": "wrench feedback on the forearm device (FT300 -> 4x XL330)",
    "hand": "the Inspire RH56 dexterous hand: retargeting and haptics",
    "arm": "the UR5e arm and wrist tracking",
    "tracker": "wrist tracking",
    "record": "recording demonstrations",
    "ports": "list serial ports and which device each is; save which adapter is which (--assign)",
    "dataset": "recorded demonstrations: info, plot, export to LeRobot",
}

VERBOSE_HELP = "more log output and tracebacks (-v info, -vv debug)"


def _add_verbose(p: argparse.ArgumentParser, dest: str) -> None:
    p.add_argument("-v", "--verbose", dest=dest, action="count", default=0, help=VERBOSE_HELP)


def _command_parser(sub, name: str, help: str, description: str | None, epilog: str | None):
    p = sub.add_parser(
        name,
        help=help,
        description=description or help,
        epilog=epilog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_verbose(p, "verbose_verb")
    return p


class CommandTree:
    """Collects `noun verb` subcommands (and verb-less nouns such as `ports`) from the command modules."""

    def __init__(self, parser: argparse.ArgumentParser):
        self._nouns = parser.add_subparsers(dest="noun", metavar="<noun>")
        self._verbs: dict[str, argparse._SubParsersAction] = {}
        self._noun_parsers: dict[str, argparse.ArgumentParser] = {}

    def add(
        self, noun: str, verb: str, help: str, description: str | None = None, epilog: str | None = None
    ) -> argparse.ArgumentParser:
        if noun not in self._verbs:
            np = self._nouns.add_parser(noun, help=NOUN_HELP.get(noun, ""), description=NOUN_HELP.get(noun, ""))
            _add_verbose(np, "verbose_noun")
            self._noun_parsers[noun] = np
            self._verbs[noun] = np.add_subparsers(dest="verb", metavar="<verb>")
        return _command_parser(self._verbs[noun], verb, help, description, epilog)

    def add_command(
        self, noun: str, help: str, description: str | None = None, epilog: str | None = None
    ) -> argparse.ArgumentParser:
        """A command without verbs (`glovity ports`)."""
        p = _command_parser(self._nouns, noun, help, description, epilog)
        self._noun_parsers[noun] = p
        return p

    def noun_parser(self, noun: str) -> argparse.ArgumentParser | None:
        return self._noun_parsers.get(noun)

    def parsers(self) -> list[tuple[str, argparse.ArgumentParser]]:
        """Every command's parser, as ("noun verb", parser)."""
        out = []
        for noun, np in self._noun_parsers.items():
            sub = self._verbs.get(noun)
            if sub is None:
                out.append((noun, np))
            else:
                out.extend((f"{noun} {verb}", p) for verb, p in sub.choices.items())
        return out


def build_parser() -> argparse.ArgumentParser:
    parser = GlovityArgumentParser(
        prog="glovity",
        description="Glovity teleoperation stack: glove, forearm wrench feedback, RH56 hand, UR5e.\n"
        "Every device has a twin (`glovity twin <device>`) so everything runs without hardware.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"glovity {__version__}")
    _add_verbose(parser, "verbose")
    tree = CommandTree(parser)
    import glovity.cli as pkg

    for mod in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda m: m.name):
        if mod.name == "main" or mod.name.startswith("_"):
            continue
        module = importlib.import_module(f"glovity.cli.{mod.name}")
        register: Callable | None = getattr(module, "register", None)
        if register is not None:
            register(tree)
    parser._glovity_tree = tree  # type: ignore[attr-defined]
    return parser


# -- logging: one line per message, each message once ----------------------------------------------


class _OncePerMessage(logging.Filter):
    """Each distinct message is printed once (a warning repeated by a 60 Hz loop is one line)."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: set[tuple[int, str]] = set()
        self.suppressed = 0

    def filter(self, record: logging.LogRecord) -> bool:
        key = (record.levelno, record.getMessage())
        if key in self.seen:
            self.suppressed += 1
            return False
        self.seen.add(key)
        return True


class _OneLineFormatter(logging.Formatter):
    """`glovity: warning: message`; an attached exception is named, its traceback only with -v."""

    def format(self, record: logging.LogRecord) -> str:
        msg = record.getMessage()
        if record.exc_info and record.exc_info[1] is not None:
            exc = record.exc_info[1]
            msg = f"{msg}: {type(exc).__name__}: {exc}"
        return f"glovity: {record.levelname.lower()}: {msg}"


_log_state: dict = {}


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever sys.stderr is at the time of the record, not the stream of the first call (a
    driver thread that logs after main() returned, in tests or an embedding program, would otherwise write
    to a closed file: 'I/O operation on closed file')."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


def setup_logging(verbose: int) -> None:
    """Default: warnings and errors, one line each, each distinct message once. -v: info and
    tracebacks with timestamps; -vv: debug."""
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_glovity", False):
            root.removeHandler(h)
    handler = _StderrHandler()
    handler._glovity = True  # type: ignore[attr-defined]
    if verbose:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        _log_state["once"] = None
    else:
        handler.setFormatter(_OneLineFormatter())
        once = _OncePerMessage()
        handler.addFilter(once)
        _log_state["once"] = once
    root.addHandler(handler)
    root.setLevel(logging.WARNING - 10 * min(verbose, 2))
    threading.excepthook = _thread_died


def _thread_died(hook_args) -> None:
    """A driver thread that dies of an exception is one error line (its traceback with -v)."""
    if hook_args.exc_type is SystemExit:
        return
    name = hook_args.thread.name if hook_args.thread is not None else "?"
    logging.getLogger("glovity").error(
        "thread %s stopped", name, exc_info=(hook_args.exc_type, hook_args.exc_value, hook_args.exc_traceback)
    )


def _report_suppressed() -> None:
    once = _log_state.get("once")
    if once is not None and once.suppressed:
        _err(f"glovity: ({once.suppressed} repeated log messages not shown; -v shows every one)")
        once.suppressed = 0


# -- running a command ------------------------------------------------------------------------------


def _err(line: str) -> None:
    try:
        print(line, file=sys.stderr, flush=True)
    except (OSError, ValueError):  # stderr gone too: nothing left to tell
        pass


def _stdout_is_broken() -> bool:
    """True when our stdout is a pipe whose reader went away (`glovity ... --json | head`)."""
    try:
        fd = sys.stdout.fileno()
        p = select.poll()
        p.register(fd, select.POLLOUT)
        for _, ev in p.poll(0):
            if ev & (select.POLLERR | select.POLLHUP):
                return True
    except (OSError, ValueError, AttributeError):
        pass
    try:
        sys.stdout.flush()
    except (OSError, ValueError):
        return True
    return False


def _silence_stdout() -> None:
    """Point stdout at /dev/null so the interpreter's final flush cannot raise again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass


def _device_io_message(exc: BaseException) -> str:
    where = f" on {exc.filename}" if getattr(exc, "filename", None) else ""
    return (
        f"device I/O failed{where}: {exc}. A device was unplugged, lost power or stopped answering: "
        "check its USB cable and power, then run the command again"
    )


def _fail(exc: BaseException, message: str, code: int, verbose: int) -> int:
    if verbose:
        import traceback

        traceback.print_exception(exc)
    _err(f"glovity: error: {message}")
    return code


def run(func: Callable[[argparse.Namespace], int | None], args: argparse.Namespace, verbose: int = 0) -> int:
    """Call one command; every expected error becomes one line and the exit code of the convention."""
    import termios

    from glovity.runtime.signals import stop_on_signals

    try:
        with stop_on_signals():
            try:
                return int(func(args) or 0)
            finally:
                _report_suppressed()
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError as exc:
        if _stdout_is_broken():  # the reader of our output went away: nothing is wrong, stop quietly
            _silence_stdout()
            return 0
        return _fail(exc, _device_io_message(exc), 1, verbose)
    except EOFError as exc:
        return _fail(
            exc,
            "this command waits for an answer at a prompt, but stdin is closed (no terminal): run it in a "
            "terminal, or pass --yes where the command has it",
            2,
            verbose,
        )
    except ConfigError as exc:
        return _fail(exc, str(exc), 2, verbose)
    except GlovityError as exc:
        return _fail(exc, str(exc), 1, verbose)
    except (OSError, termios.error) as exc:  # serial.SerialException is an OSError
        return _fail(exc, _device_io_message(exc), 1, verbose)
    except ImportError as exc:  # an optional SDK (require_package names the extra to install)
        return _fail(exc, str(exc), 1, verbose)
    except Exception as exc:  # a bug: say so in one line; -v shows where
        return _fail(
            exc,
            f"internal error: {type(exc).__name__}: {exc} (run with -v for the traceback, and please report it)",
            1,
            verbose,
        )


def verbosity(args: argparse.Namespace) -> int:
    return sum(int(getattr(args, k, 0) or 0) for k in ("verbose", "verbose_noun", "verbose_verb"))


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        if exc.code in (0, None):  # --help, --version: argparse's own exit
            raise
        return int(exc.code) if isinstance(exc.code, int) else 2  # a refused value, already told in one line
    verbose = verbosity(args)
    setup_logging(verbose)
    func = getattr(args, "func", None)
    if func is None:
        tree = parser._glovity_tree  # type: ignore[attr-defined]
        noun = getattr(args, "noun", None)
        sub = tree.noun_parser(noun) if noun else None
        (sub or parser).print_help()
        return 2
    return run(func, args, verbose)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
