"""Fuzzing the RH56 reply path: >= 10^6 inputs through the matcher the driver uses for every reply.

`RH56._once` feeds every byte it reads during a transaction to a `codec.ReplyMatcher` set to the
outstanding request (`codec.Expect`: hand id, command, register address, payload length, plausible
values) and acts on the first frame it returns; this bench feeds the same object, with no port in
between, so 10^6 inputs take minutes instead of a timeout each.

Inputs (tests/bench/fuzzlib.py): random bytes, mutations of valid replies (bit flips, changed bytes,
truncation, duplicated slices, splices, extreme bytes), valid replies inside garbage, all fed in
random chunk sizes. Each input is one transaction: before it, the request is drawn from what the
bus asks (read FORCE_ACT, ANGLE_ACT, STATUS, ERROR, write ANGLE_SET).

"Corrupt frame accepted" = a frame returned as the reply whose bytes are not a reply the hand sent
(not in the pool of valid replies): wrong content that the driver would act on. The same chunks
also go through two baselines, so before and after come from one run on the same inputs:
  - parser alone: every frame with a good checksum (what the issue measured: 1,076 from garbage);
  - old driver rule: id, command and address matched (read length checked), values not checked.
A sum checksum is 8 bits: 1 in 256 corrupt candidates passes it, so the parser alone cannot reach
zero on garbage; matching the request leaves only corruptions that keep the id, command, address,
length, plausible values and the sum, i.e. a few payload bytes changed so that the sum is unchanged.

Then two focused runs: pure random bytes, and streams of valid replies with exactly one bit flipped.
Exits non-zero on any crash or hang (and when a target below is missed).

    .venv/bin/python tests/bench/bench_fuzz_hand.py [--inputs 1000000] [--seed 1]
"""

from __future__ import annotations

import argparse
import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "host" / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import fuzzlib  # noqa: E402
from targets import Report  # noqa: E402

from glovity.devices.rh56 import codec as c  # noqa: E402

HAND_ID = 1
READS = (c.FORCE_ACT, c.ANGLE_ACT, c.STATUS, c.ERROR)


def requests() -> list[c.Expect]:
    """What the bus asks, as the matcher is set for each (write acks with the default config)."""
    return [c.Expect.read(HAND_ID, r) for r in READS] + [
        c.Expect.ack(HAND_ID, c.ANGLE_SET.addr, c.ANGLE_SET.nbytes, None, "write ANGLE_SET")
    ]


def old_rule(e: c.Expect) -> c.Expect:
    """The previous driver: id, command and address; a read of the wrong length raised (not acted on),
    an ack of any length was taken; no check of the values."""
    return c.Expect(e.hand_id, e.cmd, e.addr, e.payload_len if e.cmd == c.CMD_READ else (0, 255), None, e.what)


def valid_pool(rng: random.Random, n_per_kind: int = 60) -> list[bytes]:
    """Replies a hand sends to those requests, with realistic values."""
    pool = []
    for _ in range(n_per_kind):
        pool.append(
            c.build_reply(
                HAND_ID,
                c.CMD_READ,
                c.FORCE_ACT.addr,
                c.encode_values(c.FORCE_ACT, [rng.randint(-50, 1200) for _ in range(6)]),
            )
        )
        pool.append(
            c.build_reply(
                HAND_ID,
                c.CMD_READ,
                c.ANGLE_ACT.addr,
                c.encode_values(c.ANGLE_ACT, [rng.randint(0, 1000) for _ in range(6)]),
            )
        )
        pool.append(
            c.build_reply(HAND_ID, c.CMD_READ, c.STATUS.addr, bytes(rng.choice((0, 1, 2, 3)) for _ in range(6)))
        )
        pool.append(
            c.build_reply(HAND_ID, c.CMD_READ, c.ERROR.addr, bytes(rng.choice((0, 0, 0, 1, 4)) for _ in range(6)))
        )
    pool.append(c.build_reply(HAND_ID, c.CMD_WRITE, c.ANGLE_SET.addr, b"\x01"))
    return pool  # fmt: skip


class Decoders:
    """The matcher under test and the two baselines, fed the same chunks."""

    def __init__(self, pool: list[bytes], seed: int):
        self.pool = set(pool)
        self.reqs = requests()
        self.rng = random.Random(seed + 7)
        self.new = c.ReplyMatcher()
        self.old = c.ReplyMatcher()
        self.parser = c.FrameParser(c.REPLY_HEADER)
        self.bad = {"parser": 0, "old": 0}
        self.accepted = {"parser": 0, "old": 0}

    def reset(self) -> None:
        e = self.rng.choice(self.reqs)
        self.new.start(e)
        self.old.start(old_rule(e))
        self.parser.reset()

    def wrong(self, f: c.Frame) -> bool:
        return c.build_reply(f.hand_id, f.cmd, f.addr, f.payload) not in self.pool

    def feed(self, chunk: bytes):
        for f in self.parser.feed(chunk):
            self.accepted["parser"] += 1
            self.bad["parser"] += self.wrong(f)
        f = self.old.feed(chunk)
        if f is not None:
            self.accepted["old"] += 1
            self.bad["old"] += self.wrong(f)
        f = self.new.feed(chunk)
        return () if f is None else (f,)

    def is_valid_output(self, f: c.Frame, good) -> bool:
        return not self.wrong(f)


def one_bit_flips(rng: random.Random, pool: list[bytes], n: int):
    """Streams of 1-4 valid replies back to back with exactly one bit flipped somewhere."""
    for _ in range(n):
        s = bytearray(b"".join(rng.choice(pool) for _ in range(rng.randint(1, 4))))
        s[rng.randrange(len(s))] ^= 1 << rng.randrange(8)
        yield bytes(s)


def run_flips(dec: Decoders, pool, n: int, seed: int) -> tuple[int, int, int, int]:
    rng = random.Random(seed + 99)
    crashes = accepted_bad = 0
    slowest = 0.0
    for data in one_bit_flips(rng, pool, n):
        dec.reset()
        t0 = time.perf_counter()
        try:
            for ch in fuzzlib.chunks(rng, data):
                for f in dec.feed(ch):
                    accepted_bad += dec.wrong(f)
        except Exception:
            crashes += 1
        slowest = max(slowest, time.perf_counter() - t0)
    return crashes, int(slowest > 0.5), accepted_bad, n


def report_run(rep: Report, label: str, res: fuzzlib.FuzzResult, dec: Decoders) -> None:
    print(
        f"{label}: {res.inputs} inputs ({res.bytes_fed / 1e6:.1f} MB) in {res.seconds:.0f} s = {res.rate:.0f} inputs/s; "
        f"crashes {res.crashes}, hangs {res.hangs} (slowest input {res.slowest_s * 1e3:.1f} ms)"
    )
    print(
        f"  corrupt frames accepted (wrong content acted on): matcher {res.accepted_bad} | old driver rule "
        f"{dec.bad['old']} | parser alone {dec.bad['parser']}   (good replies accepted by the matcher: "
        f"{res.accepted_good})"
    )
    if res.first_crash:
        print("  first crash:\n" + res.first_crash)
    rep.check(f"{label}: crashes", res.crashes, "==", 0)
    rep.check(f"{label}: hangs", res.hangs, "==", 0)
    rep.figure(f"{label}: corrupt accepted, matcher", res.accepted_bad, "frames")
    rep.figure(f"{label}: corrupt accepted, old driver rule", dec.bad["old"], "frames")
    rep.figure(f"{label}: corrupt accepted, parser alone", dec.bad["parser"], "frames")
    rep.figure(f"{label}: rate", round(res.rate), "inputs/s")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--inputs", type=int, default=1_000_000, help="inputs of the mixed run (>= 10^6 for the gate)")
    ap.add_argument("--garbage-inputs", type=int, default=1_000_000, help="inputs of the pure random bytes run")
    ap.add_argument("--flip-inputs", type=int, default=1_000_000, help="inputs of the one-bit-flip run")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()

    rep = Report("RH56 reply path fuzzing (codec.ReplyMatcher, as RH56._once uses it)")
    pool = valid_pool(random.Random(args.seed))
    progress = lambda m: print("  " + m, file=sys.stderr, flush=True)  # noqa: E731

    dec = Decoders(pool, args.seed)
    res = fuzzlib.run(
        "mixed", args.inputs, pool, dec.feed, dec.reset, dec.is_valid_output, args.seed, progress=progress
    )
    report_run(rep, "mixed (random, mutations, replies in garbage)", res, dec)
    rep.check("mixed: inputs", res.inputs, ">=", 1_000_000 if args.inputs >= 1_000_000 else args.inputs, "inputs")
    if res.accepted_good == 0:
        print("  the matcher accepted no good reply: the bench itself is broken")
    rep.check("mixed: good replies accepted by the matcher", res.accepted_good, ">", 0)
    # Matching the request must cut what the checksum alone lets through drastically.
    rep.check(
        "mixed: matcher / parser alone (corrupt accepted)", res.accepted_bad / max(1, dec.bad["parser"]), "<=", 0.05
    )

    dec_g = Decoders(pool, args.seed + 1)
    res_g = fuzzlib.run(
        "garbage", args.garbage_inputs, [], dec_g.feed, dec_g.reset, dec_g.is_valid_output, args.seed + 1
    )
    report_run(rep, "pure random bytes", res_g, dec_g)
    rep.check("pure random bytes: corrupt accepted, matcher", res_g.accepted_bad, "==", 0, "frames")

    dec_f = Decoders(pool, args.seed + 2)
    t0 = time.perf_counter()
    crashes, hangs, bad, n = run_flips(dec_f, pool, args.flip_inputs, args.seed)
    dt = time.perf_counter() - t0
    print(
        f"one bit flipped in a stream of valid replies: {n} inputs in {dt:.0f} s; crashes {crashes}, hangs {hangs}; "
        f"corrupt accepted: matcher {bad} | old driver rule {dec_f.bad['old']} | parser alone {dec_f.bad['parser']}"
    )
    rep.check("one bit flip: crashes", crashes, "==", 0)
    rep.check("one bit flip: hangs", hangs, "==", 0)
    rep.check("one bit flip: corrupt accepted, matcher", bad, "==", 0, "frames")
    rep.figure("one bit flip: corrupt accepted, old driver rule", dec_f.bad["old"], "frames")
    rep.figure("one bit flip: corrupt accepted, parser alone", dec_f.bad["parser"], "frames")
    rep.figure("matcher drops by reason (mixed run)", str(dict(dec.new.mismatched)))
    return rep.finish()


if __name__ == "__main__":
    sys.exit(main())
