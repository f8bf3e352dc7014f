"""Argument types shared by the command groups: comma-separated numbers and id sets."""

from __future__ import annotations

import argparse
import re

# The FT300 tool pointing straight down in the arm's base frame, as roll, pitch, yaw (deg).
SENSOR_DOWN_RPY = (180.0, 0.0, 0.0)


def int_list(text: str) -> list[int]:
    """'1,2,3' -> [1, 2, 3]."""
    try:
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def float_vector(n: int, what: str):
    """An argparse type: exactly `n` comma-separated numbers."""

    def parse(text: str) -> list[float]:
        try:
            vals = [float(v) for v in text.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what}: expected {n} comma-separated numbers, got {text!r}") from None
        if len(vals) != n:
            raise argparse.ArgumentTypeError(f"{what}: expected {n} comma-separated numbers, got {len(vals)}")
        return vals

    return parse


def id_set(text: str) -> list[int]:
    """'1-4' or '1,3,7' -> ids 0..252."""
    ids: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part:
                a, b = (int(v) for v in part.split("-", 1))
                ids.extend(range(a, b + 1))
            else:
                ids.append(int(part))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ids like 1-4 or 1,3,7, got {text!r}") from None
    if not ids or not all(0 <= i <= 252 for i in ids):
        raise argparse.ArgumentTypeError(f"ids must be 0..252, got {text!r}")
    return ids


# argparse reads "-0.3,0.2,0.5" as an unknown option (its negative-number pattern has no commas), so
# `--pose -0.3,0.2,...` failed with "expected one argument". Every command parser accepts a
# comma-separated list of numbers that starts with a minus as a value instead.
NEGATIVE_VECTOR = re.compile(r"^-\d*\.?\d+(?:[eE][-+]?\d+)?(?:,[-+]?\d*\.?\d+(?:[eE][-+]?\d+)?)*$")


def allow_negative_vectors(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser._negative_number_matcher = NEGATIVE_VECTOR  # noqa: SLF001 - argparse has no public hook for this
    return parser
