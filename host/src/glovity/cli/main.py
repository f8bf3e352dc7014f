"""Entry point of the `glovity` console script."""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys
from collections.abc import Callable

from glovity import __version__
from glovity.cli._args import allow_negative_vectors
from glovity.errors import ConfigError, GlovityError

NOUN_HELP = {
    "glove": "the haptic glove: monitor, calibrate, haptics test",
    "twin": "serve an emulated device (a twin) on a pseudo-terminal",
    "ft": "the Robotiq FT300 force-torque sensor",
    "wrench": "wrench feedback on the forearm device (FT300 -> 4x XL330)",
    "hand": "the Inspire RH56 dexterous hand: retargeting and haptics",
    "arm": "the UR5e arm and wrist tracking",
    "record": "recording demonstrations",
    "dataset": "recorded demonstrations: info, plot, export to LeRobot",
}


class CommandTree:
    """Collects `noun verb` subcommands from the command modules."""

    def __init__(self, parser: argparse.ArgumentParser):
        self._nouns = parser.add_subparsers(dest="noun", metavar="<noun>")
        self._verbs: dict[str, argparse._SubParsersAction] = {}
        self._noun_parsers: dict[str, argparse.ArgumentParser] = {}

    def add(
        self, noun: str, verb: str, help: str, description: str | None = None, epilog: str | None = None
    ) -> argparse.ArgumentParser:
        if noun not in self._verbs:
            np = self._nouns.add_parser(noun, help=NOUN_HELP.get(noun, ""), description=NOUN_HELP.get(noun, ""))
            self._noun_parsers[noun] = np
            self._verbs[noun] = np.add_subparsers(dest="verb", metavar="<verb>")
        p = self._verbs[noun].add_parser(
            verb,
            help=help,
            description=description or help,
            epilog=epilog,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        return allow_negative_vectors(p)

    def noun_parser(self, noun: str) -> argparse.ArgumentParser | None:
        return self._noun_parsers.get(noun)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="glovity",
        description="Glovity teleoperation stack: glove, forearm wrench feedback, RH56 hand, UR5e.\n"
        "Every device has a twin (`glovity twin <device>`) so everything runs without hardware.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"glovity {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-v info, -vv debug)")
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


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    func = getattr(args, "func", None)
    if func is None:
        tree = parser._glovity_tree  # type: ignore[attr-defined]
        noun = getattr(args, "noun", None)
        sub = tree.noun_parser(noun) if noun else None
        (sub or parser).print_help()
        return 2
    try:
        rc = func(args)
    except KeyboardInterrupt:
        return 130
    except ConfigError as exc:  # bad input (an argument or a config value): exit 2, as the conventions say
        print(f"glovity: error: {exc}", file=sys.stderr)
        return 2
    except GlovityError as exc:
        print(f"glovity: error: {exc}", file=sys.stderr)
        return 1
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
