"""Fuzzing harness shared by the decoder benchmarks (bench_fuzz_*.py).

Inputs mix three kinds, fed in random chunk sizes: random bytes, mutations of
valid frames (bit flips, byte changes, truncation, duplication, splices), and
valid frames embedded in garbage. For each decoder the harness counts inputs,
crashes (any exception escaping the decoder), hangs (one input slower than
`hang_s`), and corrupt frames accepted (the `accepted_bad` callback says
which accepted frames were not among the valid ones that were sent).
"""

from __future__ import annotations

import random
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field


@dataclass
class FuzzResult:
    name: str
    inputs: int = 0
    bytes_fed: int = 0
    crashes: int = 0
    hangs: int = 0
    accepted_bad: int = 0
    accepted_good: int = 0
    seconds: float = 0.0
    first_crash: str = ""
    slowest_s: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def rate(self) -> float:
        return self.inputs / self.seconds if self.seconds > 0 else 0.0


def mutate(rng: random.Random, frame: bytes) -> bytes:
    b = bytearray(frame)
    kind = rng.randrange(6)
    if not b:
        return bytes(rng.randbytes(rng.randrange(1, 16)))
    if kind == 0:  # one bit flip
        i = rng.randrange(len(b))
        b[i] ^= 1 << rng.randrange(8)
    elif kind == 1:  # a few random bytes changed
        for _ in range(rng.randrange(1, 4)):
            b[rng.randrange(len(b))] = rng.randrange(256)
    elif kind == 2:  # truncation
        del b[rng.randrange(len(b)) :]
    elif kind == 3:  # duplicated slice
        i = rng.randrange(len(b))
        j = rng.randrange(i, len(b) + 1)
        b[i:i] = b[i:j]
    elif kind == 4:  # splice with random bytes
        i = rng.randrange(len(b))
        b[i:i] = rng.randbytes(rng.randrange(1, 8))
    else:  # length-ish fields: set a byte to an extreme
        b[rng.randrange(len(b))] = rng.choice((0x00, 0xFF, 0x7F, 0x80))
    return bytes(b)


def make_input(rng: random.Random, valid: Sequence[bytes], max_len: int = 512) -> tuple[bytes, list[bytes]]:
    """(stream, the valid frames it contains intact)."""
    kind = rng.randrange(3)
    if kind == 0 or not valid:
        return rng.randbytes(rng.randrange(1, max_len)), []
    if kind == 1:
        return b"".join(mutate(rng, rng.choice(valid)) for _ in range(rng.randrange(1, 4))), []
    parts, good = [], []
    for _ in range(rng.randrange(1, 5)):
        parts.append(rng.randbytes(rng.randrange(0, 40)))
        f = rng.choice(valid)
        parts.append(f)
        good.append(f)
    parts.append(rng.randbytes(rng.randrange(0, 40)))
    return b"".join(parts), good


def chunks(rng: random.Random, data: bytes) -> list[bytes]:
    out, i = [], 0
    while i < len(data):
        n = rng.choice((1, 1, 2, 3, 7, 16, 64, 512))
        out.append(data[i : i + n])
        i += n
    return out


def run(
    name: str,
    n_inputs: int,
    valid: Sequence[bytes],
    feed: Callable[[bytes], Sequence[object]],
    reset: Callable[[], None] | None = None,
    is_valid_output: Callable[[object, list[bytes]], bool] | None = None,
    seed: int = 1,
    hang_s: float = 0.5,
    max_len: int = 512,
    progress: Callable[[str], None] | None = None,
    whole: bool = False,
    make: Callable[[random.Random, Sequence[bytes], int], tuple[bytes, list[bytes]]] | None = None,
) -> FuzzResult:
    """Feed `n_inputs` generated streams to `feed(chunk) -> outputs`.

    `whole=True` feeds each input in one call (entry points that take a whole
    file or a whole command, not a stream). `make(rng, valid, max_len)` replaces
    `make_input` (e.g. to add structured mutations; it may call make_input).

    `reset()` restores a fresh decoder between inputs (None: keep state across
    inputs, which also tests recovery). `is_valid_output(out, good_frames)`
    says whether an accepted output corresponds to one of the intact valid
    frames sent in this input; anything else counts as accepted_bad.
    """
    rng = random.Random(seed)
    res = FuzzResult(name)
    t_start = time.perf_counter()
    step = max(1, n_inputs // 20)
    for k in range(n_inputs):
        data, good = (make or make_input)(rng, valid, max_len)
        if reset is not None:
            reset()
        t0 = time.perf_counter()
        try:
            for c in [data] if whole else chunks(rng, data):
                for out in feed(c) or ():
                    if is_valid_output is None or is_valid_output(out, good):
                        res.accepted_good += 1
                    else:
                        res.accepted_bad += 1
        except Exception:
            res.crashes += 1
            if not res.first_crash:
                res.first_crash = f"input {data[:64].hex()}...\n{traceback.format_exc(limit=4)}"
        dt = time.perf_counter() - t0
        res.slowest_s = max(res.slowest_s, dt)
        if dt > hang_s:
            res.hangs += 1
        res.inputs += 1
        res.bytes_fed += len(data)
        if progress is not None and (k + 1) % step == 0:
            progress(f"{name}: {k + 1}/{n_inputs} inputs, {res.crashes} crashes")
    res.seconds = time.perf_counter() - t_start
    return res


def run_transactions(
    name: str,
    n_inputs: int,
    valid: Sequence[bytes],
    transact: Callable[[list[bytes]], Sequence[object]],
    is_valid_output: Callable[[object, list[bytes]], bool] | None = None,
    seed: int = 1,
    hang_s: float = 0.5,
    max_len: int = 512,
    progress: Callable[[str], None] | None = None,
) -> FuzzResult:
    """Like `run`, for request/reply decoders: each generated input is one reply, delivered to
    `transact(chunks) -> outputs` as the list of chunks that arrive after the request (a driver's whole
    transaction: wait, parse, check). Anything `transact` raises counts as a crash: a transaction that
    handles a bad reply returns no output instead."""
    rng = random.Random(seed)
    res = FuzzResult(name)
    t_start = time.perf_counter()
    step = max(1, n_inputs // 20)
    for k in range(n_inputs):
        data, good = make_input(rng, valid, max_len)
        t0 = time.perf_counter()
        try:
            for out in transact(chunks(rng, data)) or ():
                if is_valid_output is None or is_valid_output(out, good):
                    res.accepted_good += 1
                else:
                    res.accepted_bad += 1
        except Exception:
            res.crashes += 1
            if not res.first_crash:
                res.first_crash = f"input {data[:64].hex()}...\n{traceback.format_exc(limit=6)}"
        dt = time.perf_counter() - t0
        res.slowest_s = max(res.slowest_s, dt)
        if dt > hang_s:
            res.hangs += 1
        res.inputs += 1
        res.bytes_fed += len(data)
        if progress is not None and (k + 1) % step == 0:
            progress(f"{name}: {k + 1}/{n_inputs} inputs, {res.crashes} crashes")
    res.seconds = time.perf_counter() - t_start
    return res
