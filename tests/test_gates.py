"""Gates that can fail (issue 10): `make test` with a selection that matches nothing is red, and no
benchmark can print a missed target and still exit 0."""

from __future__ import annotations

import ast
import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "tests" / "bench"


def test_make_test_fails_when_the_selection_matches_no_test():
    # The outer `make test` must not leak its own variables (PYTEST_ARGS, jobserver) into this one.
    env = {k: v for k, v in os.environ.items() if not k.startswith("MAKE") and k not in ("MFLAGS", "PYTEST_ARGS")}
    r = subprocess.run(
        ["make", "--no-print-directory", "test", "PYTEST_ARGS=-k nothing-matches"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert r.returncode != 0, r.stdout[-2000:]
    assert "error: pytest collected no tests (check PYTEST_ARGS)" in r.stderr, r.stdout[-2000:] + r.stderr[-2000:]


def test_make_firmware_test_has_the_same_empty_selection_guard():
    """The guard proved above by running `make test`, in the firmware-test recipe too (not re-run: it
    would cost another collection)."""
    text = (REPO / "Makefile").read_text()

    def recipe(target: str) -> str:
        return text[text.index(f"\n{target}:") :].split("\n\n")[0]

    guard = 'if [ $$rc -eq 5 ]; then echo "error: pytest collected no tests (check PYTEST_ARGS)" >&2; fi; exit $$rc'
    for target in ("test", "firmware-test"):
        assert guard in recipe(target), target
        assert "$(PYTEST_ARGS); rc=$$?;" in recipe(target), target


# -- every benchmark's exit code follows its checks ----------------------------------------------------------

VERDICT_WORDS = ("MISS", "FAIL", "PASS")


def bench_exit_problems(source: str) -> list[str]:
    """Why a benchmark could print a missed target and exit 0 (empty: it cannot, structurally).

    The rules: targets are checked with targets.Report (`.check(...)`); a printed verdict (PASS, FAIL,
    MISSED) comes from a check's result in the same function; the script ends in `sys.exit(...)` /
    `raise SystemExit(...)` of `<report>.finish()` or of a function of its own whose every return is a
    `.finish()` result (or a non-zero constant), and that never falls off its end (an implicit None would
    exit 0). One exception: `if args.json: ... return 0`, the machine-readable rows a parent process
    (the same bench) checks."""
    tree = ast.parse(source)
    problems = []
    funcs = {n.name: n for n in tree.body if isinstance(n, ast.FunctionDef)}
    imports_report = any(
        (isinstance(n, ast.ImportFrom) and n.module == "targets" and any(a.name == "Report" for a in n.names))
        or (isinstance(n, ast.Import) and any(a.name == "targets" for a in n.names))
        for n in ast.walk(tree)
    )
    if not imports_report:
        problems.append("does not use targets.Report")
    if not any(
        isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr == "check" for n in ast.walk(tree)
    ):
        problems.append("checks no target (no Report.check call)")

    def check_call(e) -> bool:
        return any(
            isinstance(c, ast.Call) and isinstance(c.func, ast.Attribute) and c.func.attr == "check"
            for c in ast.walk(e)
        )

    scopes = [tree, *[n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]]
    for scope in scopes:
        body = scope.body
        # names that carry a Report check's verdict in this function: `ok = rep.check(...)`, `ok &= rep.check(...)`
        backed = {
            t.id
            for n in body
            for n in ast.walk(n)
            if isinstance(n, (ast.Assign, ast.AugAssign)) and check_call(n.value)
            for t in (n.targets if isinstance(n, ast.Assign) else [n.target])
            if isinstance(t, ast.Name)
        }
        for n in (n for stmt in body for n in ast.walk(stmt)):
            if not (isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id == "print"):
                continue
            words = [
                c.value for a in n.args for c in ast.walk(a) if isinstance(c, ast.Constant) and isinstance(c.value, str)
            ]
            hit = [w for w in VERDICT_WORDS if any(w in s for s in words)]
            names = {c.id for a in n.args for c in ast.walk(a) if isinstance(c, ast.Name)}
            if hit and not names & backed:
                problems.append(f"line {n.lineno}: prints a verdict ({', '.join(hit)}) that no Report check decided")

    def finish_call(e) -> bool:
        return isinstance(e, ast.Call) and isinstance(e.func, ast.Attribute) and e.func.attr == "finish"

    def exit_value_ok(e, seen: frozenset) -> bool:
        if finish_call(e):
            return True
        if isinstance(e, ast.Constant) and isinstance(e.value, int) and not isinstance(e.value, bool):
            return e.value != 0
        if isinstance(e, ast.BoolOp):
            return all(exit_value_ok(v, seen) for v in e.values)
        if isinstance(e, ast.Call) and isinstance(e.func, ast.Name) and e.func.id in funcs:
            return function_ok(funcs[e.func.id], seen)
        return False

    def function_ok(f: ast.FunctionDef, seen: frozenset) -> bool:
        if f.name in seen:
            return False
        seen = seen | {f.name}
        finished = {
            t.id
            for n in ast.walk(f)
            if isinstance(n, ast.Assign) and finish_call(n.value)
            for t in n.targets
            if isinstance(t, ast.Name)
        }
        # `if args.json: ...; return 0`: rows for a parent process that checks them (bench_wrench per baud)
        json_rows = {
            id(r)
            for n in ast.walk(f)
            if isinstance(n, ast.If) and isinstance(n.test, ast.Attribute) and n.test.attr == "json"
            for r in n.body
            if isinstance(r, ast.Return) and isinstance(r.value, ast.Constant) and r.value.value == 0
        }
        returns = [n for n in ast.walk(f) if isinstance(n, ast.Return) and id(n) not in json_rows]
        for r in returns:
            v = r.value
            if v is None or not (exit_value_ok(v, seen) or (isinstance(v, ast.Name) and v.id in finished)):
                problems.append(f"{f.name}(): line {r.lineno} returns something other than a Report's finish()")
                return False
        if not f.body or not isinstance(f.body[-1], (ast.Return, ast.Raise)):
            problems.append(f"{f.name}(): can fall off its end (exit 0 whatever the checks said)")
            return False
        return True

    mains = [
        n
        for n in tree.body
        if isinstance(n, ast.If) and "__name__" in ast.unparse(n.test) and "__main__" in ast.unparse(n.test)
    ]
    if not mains:
        problems.append('has no `if __name__ == "__main__":` block')
        return problems
    last = mains[-1].body[-1]
    value = None
    if isinstance(last, ast.Raise) and isinstance(last.exc, ast.Call) and ast.unparse(last.exc.func) == "SystemExit":
        value = last.exc.args[0] if last.exc.args else None
    elif isinstance(last, ast.Expr) and isinstance(last.value, ast.Call) and ast.unparse(last.value.func) == "sys.exit":
        value = last.value.args[0] if last.value.args else None
    if value is None:
        problems.append("does not end in sys.exit(<checks>) or raise SystemExit(<checks>)")
    elif not exit_value_ok(value, frozenset()):
        problems.append(f"exits with {ast.unparse(value)}, which does not follow the checks")
    return list(dict.fromkeys(problems))


GOOD = """
import sys
from targets import Report

def main(argv=None):
    rep = Report("x")
    rep.check("rate", 5.0, ">=", 1.0, "Hz")
    if argv == ["--quick"]:
        return rep.finish()
    code = rep.finish()
    return code

if __name__ == "__main__":
    sys.exit(main())
"""

BAD = {
    "prints a miss and returns 0": """
import sys
from targets import Report

def main():
    rep = Report("x")
    ok = rep.check("rate", 5.0, ">=", 1.0)
    print("all targets met" if ok else "SOME TARGETS MISSED")
    return 0

if __name__ == "__main__":
    raise SystemExit(main())
""",
    "falls off its end": """
import sys
from targets import Report

def main():
    rep = Report("x")
    rep.check("rate", 5.0, ">=", 1.0)
    rep.finish()

if __name__ == "__main__":
    sys.exit(main())
""",
    "exits 0 in the end": """
import sys
from targets import Report

rep = Report("x")
rep.check("rate", 5.0, ">=", 1.0)
if __name__ == "__main__":
    rep.finish()
    sys.exit(0)
""",
    "prints a verdict no check decided": """
import sys
from targets import Report

def main():
    rep = Report("x")
    rep.check("frames", 10, ">=", 1)
    rate = 0.5
    print("rate >= 1 Hz: " + ("PASS" if rate >= 1 else "FAIL"))
    return rep.finish()

if __name__ == "__main__":
    sys.exit(main())
""",
    "checks nothing": """
import sys

def main():
    print("rate 5 Hz, target >= 1")
    return 1

if __name__ == "__main__":
    sys.exit(main())
""",
}


def test_the_bench_check_accepts_a_bench_whose_exit_follows_its_report():
    assert bench_exit_problems(GOOD) == []


@pytest.mark.parametrize("name", sorted(BAD))
def test_the_bench_check_catches_a_bench_that_can_miss_and_exit_0(name):
    assert bench_exit_problems(BAD[name]), name


BENCHES = sorted(BENCH.glob("bench_*.py"))


def test_there_are_benchmarks_to_check():
    assert len(BENCHES) >= 4


@pytest.mark.parametrize("path", BENCHES, ids=[p.name for p in BENCHES])
def test_every_benchmark_exits_non_zero_when_a_target_is_missed(path):
    problems = bench_exit_problems(path.read_text())
    assert not problems, f"{path.name}: " + "; ".join(problems)
