#!/usr/bin/env python3
"""Fuzzing benchmark of every glove entry point that takes bytes from outside (issue 9).

Entry points (>= 10^6 inputs each by default; tests/bench/fuzzlib.py mixes random bytes,
mutations of valid inputs and valid inputs embedded in garbage, in random chunk sizes):

  host stream      glovity.protocol.codec.StreamDecoder (device -> host frames)
  fw parser        glovefw.link.Link.poll, the firmware's command parser, on CPython
  fw parser (unix) the same inputs' first --mp-inputs on the MicroPython unix port, compiled
                   with mpy-cross -march=xtensawin: no crash, and the very same frames accepted
  config file      glovefw.config.Config.load on any file content (the glove's /config.json)
  CONFIG_SET       glovefw.config.Config.set_text on any "key=value" text: every input either
                   applies (and the config still passes the full check) or is refused with
                   result BAD_ARGUMENT or UNKNOWN_KEY and a message; nothing else

For each it prints inputs, crashes, hangs, corrupt inputs accepted and the rate, and the
recovery of a command sent after line noise with and without the 0x00 that protocol 1.1
puts in front of host frames. Exit 1 on any crash, hang, disagreement between the
interpreters, or an accepted config that fails the check (tests/bench/targets.py).

usage: bench_fuzz_glove.py [--inputs N] [--mp-inputs N] [--seed S]
"""

from __future__ import annotations

import argparse
import io
import json
import random
import struct
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(REPO / "firmware"))
sys.path.insert(0, str(REPO / "tests" / "firmware"))

import fuzzlib  # noqa: E402
from targets import Report  # noqa: E402

from glovefw import link as fw_link  # noqa: E402
from glovefw import wire  # noqa: E402
from glovefw.config import Config, ConfigError, check  # noqa: E402
from glovefw.defaults import DEFAULTS  # noqa: E402
from glovity.protocol import codec  # noqa: E402

CLEAR_CODES = (wire.RESULT_BAD_ARGUMENT, wire.RESULT_UNKNOWN_KEY)
HANG_S = 2.0  # one input slower than this is a hang (generous: the machine is shared and loaded)


def _messages(direction: str, rng: random.Random, n: int) -> list[tuple[str, int, dict, str]]:
    msgs = [m for m in codec.MESSAGES.values() if m.dir == direction]
    out = []
    for k in range(n):
        m = msgs[k % len(msgs)]
        values = {f.name: rng.randint(f.min, f.max) for f in m.fields}
        text = ""
        if m.text is not None:
            text = "".join(chr(rng.randrange(32, 127)) for _ in range(rng.randrange(0, m.text.max_len + 1)))
        out.append((m.name, rng.randrange(65536), values, text))
    return out


def _report(rep: Report, r: fuzzlib.FuzzResult, extra: str = "") -> None:
    print(
        f"  {r.name:<18} inputs {r.inputs:>9,}  bytes {r.bytes_fed:>12,}  crashes {r.crashes}  hangs {r.hangs}  "
        f"corrupt accepted {r.accepted_bad}  valid accepted {r.accepted_good:,}  "
        f"rate {r.rate:,.0f} inputs/s  slowest {1e3 * r.slowest_s:.1f} ms{extra}",
        flush=True,
    )
    if r.first_crash:
        print("    first crash:", r.first_crash.replace("\n", "\n    "))
    rep.check(f"{r.name}: inputs", r.inputs, ">=", N_MIN, "inputs")
    rep.check(f"{r.name}: crashes", r.crashes, "==", 0)
    rep.check(f"{r.name}: hangs", r.hangs, "==", 0)
    rep.figure(f"{r.name}: corrupt accepted", r.accepted_bad)
    rep.figure(f"{r.name}: rate", r.rate, "inputs/s")


# -- host stream decoder ------------------------------------------------------------


def fuzz_host_stream(n: int, seed: int) -> fuzzlib.FuzzResult:
    rng = random.Random(seed)
    valid = [codec.frame_device(codec.pack(*m)) for m in _messages("device_to_host", rng, 300)]
    dec = [codec.StreamDecoder()]

    def reset():
        dec[0] = codec.StreamDecoder()

    known = set(valid)

    def is_valid(d, good):
        # a mutation may leave (or duplicate) a whole valid frame: only a frame no valid input holds is corrupt
        return codec.frame_device(codec.pack(d.name, d.seq, d.as_dict(), d.text or "")) in known

    return fuzzlib.run("host stream", n, valid, lambda c: dec[0].feed(c), reset, is_valid, seed=seed, hang_s=HANG_S)


# -- firmware command parser ----------------------------------------------------------


class _Rx:
    def __init__(self):
        self.b = b""
        self.i = 0

    def load(self, data):
        self.b = data
        self.i = 0

    def read_byte(self):
        if self.i >= len(self.b):
            return -1
        self.i += 1
        return self.b[self.i - 1]


class _Sink:
    def write(self, mv):
        return len(mv)


def _host_wire(rng: random.Random, legacy_share: float = 0.25) -> list[bytes]:
    """Host frames as protocol 1.1 sends them, and some without the leading 0x00 (a 1.0 host)."""
    out = []
    for m in _messages("host_to_device", rng, 300):
        w = codec.encode_command(m[0], m[1], m[2], m[3])
        out.append(w[1:] if rng.random() < legacy_share else w)
    return out


def fuzz_fw_parser(n: int, seed: int) -> fuzzlib.FuzzResult:
    rng = random.Random(seed)
    valid = _host_wire(rng)
    rx = _Rx()
    lk = [fw_link.Link(_Sink(), rx)]

    def reset():
        lk[0] = fw_link.Link(_Sink(), rx)

    def feed(chunk):
        rx.load(chunk)
        out = []
        link = lk[0]
        while True:
            if link.poll():
                f = bytes(link.cmd[: link.cmd_len])
                out.append(f)
            elif rx.i >= len(rx.b):
                return out

    known = {codec.unframe_host(w) for w in valid}

    def is_valid(frame, good):
        return frame in known

    return fuzzlib.run("fw parser", n, valid, feed, reset, is_valid, seed=seed, hang_s=HANG_S)


_MP_PARSER = r"""
from glovefw import link as L
class Rx:
    def __init__(self): self.b = b""; self.i = 0
    def read_byte(self):
        if self.i >= len(self.b): return -1
        self.i += 1
        return self.b[self.i - 1]
class Sink:
    def write(self, mv): return len(mv)
f = open("inputs.bin", "rb")
data = f.read()
f.close()
rx = Rx()
pos = 0
n = crashes = accepted = 0
digest = 0xFFFF
while pos < len(data):
    m = data[pos] | (data[pos + 1] << 8)
    pos += 2
    rx.b = data[pos:pos + m]
    rx.i = 0
    pos += m
    n += 1
    lk = L.Link(Sink(), rx)
    try:
        while True:
            if lk.poll():
                accepted += 1
                digest = L.crc16(lk.cmd, lk.cmd_len, digest)
            elif rx.i >= len(rx.b):
                break
    except Exception as e:
        crashes += 1
print("RESULT", n, crashes, accepted, digest)
"""


def fuzz_fw_parser_on_micropython(n: int, seed: int) -> dict:
    """The first n parser inputs, whole, on the unix port; the same run on CPython for comparison."""
    import run_mp

    rng = random.Random(seed)
    valid = _host_wire(rng)
    inputs = []
    for _ in range(n):
        data, _good = fuzzlib.make_input(rng, valid)
        inputs.append(data[:65535])
    blob = b"".join(struct.pack("<H", len(d)) + d for d in inputs)
    # the reference: the same parser code on CPython over the same inputs
    rx = _Rx()
    ref_accepted = 0
    digest = 0xFFFF
    for d in inputs:
        rx.load(d)
        lk = fw_link.Link(_Sink(), rx)
        while True:
            if lk.poll():
                ref_accepted += 1
                digest = fw_link.crc16(lk.cmd, lk.cmd_len, digest)
            elif rx.i >= len(rx.b):
                break
    with tempfile.TemporaryDirectory() as tmp:
        lib = run_mp.compile_tree(Path(tmp) / "lib")
        t0 = time.perf_counter()
        res = run_mp.run_code(_MP_PARSER, "unix", lib, data={"inputs.bin": blob}, timeout_s=600)
        dt = time.perf_counter() - t0
    out = {"inputs": 0, "crashes": -1, "accepted": -1, "digest": -1, "seconds": dt}
    for line in res.stdout.splitlines():
        if line.startswith("RESULT"):
            _, a, b, c, d = line.split()
            out.update(inputs=int(a), crashes=int(b), accepted=int(c), digest=int(d))
    if out["crashes"] < 0:
        print(res.stdout[-2000:], res.stderr[-2000:])
    out["ref_accepted"] = ref_accepted
    out["ref_digest"] = digest
    return out


def recovery_after_noise(n: int, seed: int) -> tuple[float, float]:
    """Share of commands recovered when line noise arrived just before them."""
    rng = random.Random(seed)
    got = {True: 0, False: 0}
    for _ in range(n):
        m = _messages("host_to_device", rng, 1)[0]
        w = codec.encode_command(*m)
        noise = rng.randbytes(rng.randrange(1, 40))  # line noise: any bytes, 0x00 included
        for lead in (True, False):
            rx = _Rx()
            rx.load(noise + (w if lead else w[1:]))
            lk = fw_link.Link(_Sink(), rx)
            ok = False
            while True:
                if lk.poll():
                    ok = bytes(lk.cmd[: lk.cmd_len]) == codec.unframe_host(w)
                elif rx.i >= len(rx.b):
                    break
            got[lead] += ok
    return got[True] / n, got[False] / n


# -- firmware config file loader --------------------------------------------------------


class _MemFs:
    """The Config filesystem over one in-memory file (the fuzzed /config.json)."""

    def __init__(self):
        self.data = b""

    def open(self, path, mode):
        if "w" in mode:
            raise OSError(30)  # load() never writes the config itself
        if path != "/config.json":
            raise OSError(2)
        return io.BytesIO(self.data)

    def rename(self, a, b):
        raise OSError(2)

    def remove(self, path):
        raise OSError(2)

    def size(self, path):
        return len(self.data) if path == "/config.json" else -1


def _valid_configs(rng: random.Random) -> list[bytes]:
    out = [json.dumps(DEFAULTS).encode(), b"{}", b'{"hall": {"h_low_uv": 1700000, "h_high_uv": 2100000}}']
    for _ in range(30):
        c = Config()
        for key, val in (
            ("loop_hz", rng.choice((50, 100, 200))),
            ("fusion.time_constant_s", round(rng.uniform(0.2, 2.0), 3)),
            ("hall.h_low_uv", rng.randrange(1_500_000, 1_800_000)),
            ("erm.gain.2", round(rng.uniform(0, 2), 2)),
            ("glove_id", "glove-%d" % rng.randrange(1000)),
        ):
            if rng.random() < 0.6:
                c.set(key, val)
        out.append(json.dumps(c.data if rng.random() < 0.5 else {"fusion": c.data["fusion"]}).encode())
    return out


def _structured_config(rng: random.Random, valid, max_len):
    """A config file changed at the JSON level: a leaf set to a nasty value, an unknown key, a wrong shape."""
    if rng.random() < 0.7:
        return fuzzlib.make_input(rng, valid, max_len)
    d = json.loads(rng.choice(valid))
    for _ in range(rng.randrange(1, 4)):
        key = rng.choice(_leaf_keys()).split(".")
        node = d
        for p in key[:-1]:
            if isinstance(node, dict):
                node = node.setdefault(p, {})
            elif isinstance(node, list) and p.isdigit() and int(p) < len(node):
                node = node[int(p)]
        r = rng.random()
        try:
            if r < 0.7:
                node[key[-1] if isinstance(node, dict) else int(key[-1])] = json.loads(rng.choice(_NASTY))
            elif r < 0.85:
                node["bogus_%d" % rng.randrange(9)] = 1
            else:
                node[key[-1] if isinstance(node, dict) else int(key[-1])] = {"deep": [[[1]]]}
        except (TypeError, IndexError, ValueError, AttributeError):
            pass
    return json.dumps(d).encode(), []


def fuzz_config_file(n: int, seed: int) -> fuzzlib.FuzzResult:
    rng = random.Random(seed)
    valid = _valid_configs(rng)
    fs = _MemFs()
    applied = [0]

    def feed(data):
        fs.data = data
        c = Config("/config.json", fs)
        if c.load():
            applied[0] += 1
            return [c.data]
        return [c.data] if c.data != DEFAULTS else []

    def is_valid(data, good):
        try:
            check(data)  # whatever load kept must pass the full check
            return True
        except ConfigError:
            return False

    res = fuzzlib.run(
        "config file",
        n,
        valid,
        feed,
        None,
        is_valid,
        seed=seed,
        max_len=3000,
        whole=True,
        make=_structured_config,
        hang_s=HANG_S,
    )
    res.extra["applied"] = applied[0]
    return res


# -- CONFIG_SET values -----------------------------------------------------------------


def _leaf_keys() -> list[str]:
    return list(DEFAULTS_LEAF)


def _leaves_of(tree) -> dict:
    out = {}

    def walk(v, path):
        if isinstance(v, dict):
            for k, x in v.items():
                walk(x, f"{path}.{k}" if path else k)
        elif isinstance(v, list):
            for i, x in enumerate(v):
                walk(x, f"{path}.{i}")
        else:
            out[path] = v

    walk(tree, "")
    return out


DEFAULTS_LEAF = _leaves_of(DEFAULTS)


_NASTY = (
    "1e-320",
    "5e-324",
    "1e308",
    "1e309",
    "-1e309",
    "NaN",
    "Infinity",
    "-0.0",
    "0",
    "-1",
    "1",
    "3",
    "0.5",
    "10",
    "1000",
    "65536",
    str(2**31),
    str(2**64),
    "9" * 40,
    "true",
    "null",
    '"x"',
    '"' + "y" * 40 + '"',
    "[]",
    "[1, 2, 3, 4, 5]",
    "{}",
    "[" * 200 + "]" * 200,
    '"\\ud800"',
    '"caf\\u00e9"',
)


def _set_texts(rng: random.Random) -> list[bytes]:
    from glovefw.config import _range_for

    keys = _leaf_keys() + ["fusion", "hall", "erm", "imus.2", "pins.hall", "erm.gain", "nope", "imus.9.addr", ""]
    out = []
    for k in keys:
        for _ in range(3):
            out.append(f"{k}={rng.choice(_NASTY)}".encode())
        v = Config().get(k) if k and not k.startswith(("nope", "imus.9")) else 1
        out.append(f"{k}={json.dumps(v)}".encode())
        rng_ = _range_for(k) if k else None
        if rng_ is not None:
            lo, hi = rng_
            for _ in range(4):  # in range: applies unless a rule between keys or the derived check refuses it
                x = rng.uniform(lo, hi) if isinstance(DEFAULTS_LEAF.get(k), float) else rng.randint(int(lo), int(hi))
                out.append(f"{k}={json.dumps(x)}".encode())
    return out


def _structured_set(rng: random.Random, valid, max_len):
    """Half the inputs from fuzzlib, half a valid "key=value" kept whole or with its value changed."""
    r = rng.random()
    if r < 0.5:
        return fuzzlib.make_input(rng, valid, max_len)
    text = rng.choice(valid)
    if r < 0.75:
        return text, []
    key = text.split(b"=", 1)[0]
    return key + b"=" + rng.choice(_NASTY).encode(), []


def fuzz_config_set(n: int, seed: int) -> fuzzlib.FuzzResult:
    rng = random.Random(seed)
    valid = _set_texts(rng)
    cfg = [Config()]
    counts = {"applied": 0, "refused": 0, "not_utf8": 0}

    def reset():
        if counts["applied"] % 1000 == 999:
            cfg[0] = Config()  # now and then back to DEFAULTS, so the state does not wander off for good

    def feed(data):
        try:
            text = data.decode()
        except UnicodeError:
            # the app answers BAD_ARGUMENT "text is not UTF-8" before Config sees such bytes; Config itself
            # must take any str, so the bytes go in one character each
            counts["not_utf8"] += 1
            text = data.decode("latin-1")
        try:
            cfg[0].set_text(text)
        except ConfigError as e:
            counts["refused"] += 1
            return [("refused", e.code, e.msg)]
        counts["applied"] += 1
        return [("applied", cfg[0].data, "")]

    def is_valid(out, good):
        kind, v, msg = out
        if kind == "refused":
            return v in CLEAR_CODES and bool(msg)
        try:
            check(v)
            return True
        except ConfigError:
            return False

    res = fuzzlib.run(
        "CONFIG_SET",
        n,
        valid,
        feed,
        reset,
        is_valid,
        seed=seed,
        max_len=220,
        whole=True,
        make=_structured_set,
        hang_s=HANG_S,
    )
    res.extra.update(counts)
    return res


N_MIN = 1_000_000
ENTRY_POINTS = {
    "host stream": fuzz_host_stream,
    "fw parser": fuzz_fw_parser,
    "config file": fuzz_config_file,
    "CONFIG_SET": fuzz_config_set,
}


def _run_entry(name: str, n: int, seed: int) -> fuzzlib.FuzzResult:
    return ENTRY_POINTS[name](n, seed)


def main(argv: list[str] | None = None) -> int:
    global N_MIN
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--inputs", type=int, default=1_000_000, help="inputs per entry point (default 10^6)")
    ap.add_argument("--mp-inputs", type=int, default=50_000, help="parser inputs on the MicroPython unix port")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=2, help="entry points fuzzed in parallel (processes)")
    args = ap.parse_args(argv)
    N_MIN = min(N_MIN, args.inputs)
    n = args.inputs
    rep = Report(f"glove fuzzing ({n:,} inputs per entry point)")
    t0 = time.perf_counter()
    print(f"glove fuzzing: {n:,} inputs per entry point, seed {args.seed}, {args.jobs} processes", flush=True)

    from concurrent.futures import ProcessPoolExecutor

    seeds = {name: args.seed + k for k, name in enumerate(ENTRY_POINTS)}
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        # the slowest first, so the others fill the second process meanwhile
        order = ("config file", "fw parser", "host stream", "CONFIG_SET")
        futures = {name: pool.submit(_run_entry, name, n, seeds[name]) for name in order}
        mp = fuzz_fw_parser_on_micropython(args.mp_inputs, args.seed + 7)
        with_lead, without = recovery_after_noise(20_000, args.seed + 8)
        results = {name: f.result() for name, f in futures.items()}

    _report(rep, results["host stream"])
    _report(rep, results["fw parser"], "  (CRC-16 passes a random corruption at 2**-16)")
    rate = mp["inputs"] / mp["seconds"] if mp["seconds"] else 0
    print(
        f"  {'fw parser (unix)':<18} inputs {mp['inputs']:>9,}  crashes {mp['crashes']}  accepted {mp['accepted']} "
        f"(CPython {mp['ref_accepted']})  digest {mp['digest']:#06x} (CPython {mp['ref_digest']:#06x})  "
        f"rate {rate:,.0f} inputs/s",
        flush=True,
    )
    rep.check("fw parser (unix): inputs", mp["inputs"], ">=", args.mp_inputs, "inputs")
    rep.check("fw parser (unix): crashes", mp["crashes"], "==", 0)
    rep.check("fw parser (unix): frames accepted as on CPython", mp["accepted"], "==", mp["ref_accepted"])
    rep.check("fw parser (unix): same frames (digest) as on CPython", mp["digest"], "==", mp["ref_digest"])
    print(
        f"  command after line noise: {100 * with_lead:.1f} % recovered with the leading 0x00 (protocol 1.1), "
        f"{100 * without:.1f} % without (1.0)",
        flush=True,
    )
    rep.check("command recovered after line noise (leading 0x00)", 100 * with_lead, "==", 100.0, "%")
    rep.figure("command recovered after line noise (no leading 0x00)", 100 * without, "%")

    r = results["config file"]
    _report(rep, r, f"  (files whose saved values were used: {r.extra['applied']:,})")
    rep.check("config file: loaded configs failing the check", r.accepted_bad, "==", 0)
    r = results["CONFIG_SET"]
    e = r.extra
    _report(rep, r, f"  (applied {e['applied']:,}, refused {e['refused']:,}, not UTF-8 {e['not_utf8']:,})")
    rep.check("CONFIG_SET: applied-but-invalid or unclear refusals", r.accepted_bad, "==", 0)
    rep.figure("total time", time.perf_counter() - t0, "s")
    return rep.finish()


if __name__ == "__main__":
    sys.exit(main())
