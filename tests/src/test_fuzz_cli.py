"""Fuzzing the command line and the sweep specs (Hypothesis, derandomized), issue 26.

Two categories the file fuzz (test_fuzz.py) lacks:

- **CLI arguments**: generated argv for simulate, solve, evaluate, preview, route, cycles
  import, bag, sweep, identify, paper, converge, tradeoff: huge, negative, NaN, inf, empty
  and wrong-type numbers, unknown choices, paths that are folders, FIFOs or missing;
- **sweep specs**: mutated YAML specs of ``mhems sweep --dry-run``.

Hypothesis generates the inputs here; one child process runs them all in-process, under
``RLIMIT_AS`` (an address-space cap high enough for numba), each under an alarm. Every
input must end in exit 0, 1 (a documented "ran, but infeasible / invalid fuel") or 2, with
no traceback, within ``SECONDS``; no file of the work folder may change or vanish; a
number that is physically impossible or beyond its documented limit (``mhems.limits``)
must be refused (exit 2); the child's peak RSS must stay under ``MAX_RSS_MIB``.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

REPO = Path(__file__).resolve().parents[2]
SECONDS = 30  # per input (alarm in the child): a hang
#: Address space of the child [bytes]: numba/LLVM reserve ~1.5 GB of it at start; 6 GB
#: leaves room for every legal input here while a 443 GiB allocation fails at once.
ADDRESS_SPACE_BYTES = 6 << 30
MAX_RSS_MIB = 2048
FUZZ = dict(derandomize=True, database=None, deadline=None, print_blob=False,
            suppress_health_check=list(HealthCheck))
N_ARGV = 160
N_SPECS = 60

CYCLE = "\n".join((REPO / "cycles" / "nedc.csv").read_text().splitlines()[:21]) + "\n"
SPEC = """name: fz
cycles: [CYCLE]
settings: [hybrid-cold]
with_theta: [true]
params:
  flywheel.energy_max_j: {start: 100000, stop: 150000, step: 50000}
mode: product
baseline: true
store_policies: false
window_s: 10
"""

# --- the values --------------------------------------------------------------------------
#: (text, physically possible and within every limit of the options it is given to?)
NUMBERS = ["nan", "NaN", "inf", "-inf", "1e400", "-1", "0", "-0", "1e308", "1e-300", "9" * 30, "1e9", "100000000",
           "", " ", "abc", "0x10", "1_000", "1,2", "[1]", "true", "3.5", "2", "5", "15", "1"]
LISTS = ["", ",", "1,2,3", "nan", "1," * 40, "0,1e9", "-1,2", "5", "10,20", "inf,1", "a,b"]
CHOICES = ["hybrid", "conventional", "cold", "warm", "nope", "", "HYBRID", "hybrid-cold", "hybrid-warm",
           "conventional-cold", "nope-cold", "sdp", "ecms", "mpc", "rule-based", "perfect", "noisy", "route",
           "markov", "lookahead", "nearest", "kmh", "mph", "m/s", "furlong/fortnight"]
PATHS = ["@cycle", "@dir", "@fifo", "@missing", "@empty", "nedc", "@policy_missing", "@plant"]


def _flag_values(flag: str, kind: str) -> st.SearchStrategy[tuple[str, str]]:
    pool = {"num": NUMBERS, "list": LISTS, "choice": CHOICES, "path": PATHS}[kind]
    return st.tuples(st.just(flag), st.sampled_from(pool))


#: command -> (fixed argv, [(flag, kind)])
COMMANDS: dict[str, tuple[list[str], list[tuple[str, str]]]] = {
    "simulate": (["simulate", "--cycle", "@cycle", "--powertrain", "hybrid", "--start", "cold"],
                 [("--cycle", "path"), ("--powertrain", "choice"), ("--start", "choice"), ("--params", "path"),
                  ("--strategy", "choice"), ("--policy", "path")]),
    "solve": (["solve", "--cycle", "@cycle", "--setting", "hybrid-cold", "--out", "@out/p.npz", "--grid",
               "50000,30,0.5"],
              [("--grid", "list"), ("--e-step", "num"), ("--theta-step", "num"), ("--sigma-step", "num"),
               ("--setting", "choice"), ("--cycle", "path"), ("--dp-params", "path"), ("--lookup", "choice")]),
    "evaluate": (["evaluate", "--strategy", "rule-based", "--cycle", "@cycle", "--setting", "hybrid-cold", "--no-dp"],
                 [("--speed-noise", "num"), ("--seed", "num"), ("--horizon", "num"), ("--preview-seed", "num"),
                  ("--preview-sigma-kmh", "num"), ("--preview", "choice"), ("--strategy-file", "path"),
                  ("--strategy", "choice")]),
    "preview": (["preview", "--strategy-file", "@policy_missing", "--cycle", "@cycle", "--setting", "hybrid-cold"],
                [("--horizons", "list"), ("--noise-kmh", "list"), ("--noise-horizon", "num"), ("--seed", "num"),
                 ("--strategy-file", "path")]),
    "route": (["route", "@cycle"], [("--zone-length-m", "num"), ("--out", "path")]),
    "cycles import": (["cycles", "import", "@cycle", "--out", "@out/c.csv"],
                      [("--max-gap-s", "num"), ("--speed-unit", "choice"), ("--time-col", "choice")]),
    "bag": (["bag", "info", "@dir"], [("--rate", "num"), ("--timeout", "num"), ("--domain-id", "num")]),
    "sweep": (["sweep", "@spec", "--dry-run"], [("--workers", "num"), ("--threads", "num")]),
    "identify": (["identify", "synth", "--out", "@out/syn"],
                 [("--engine-points", "num"), ("--transmission-points", "num"), ("--noise", "num"),
                  ("--seed", "num"), ("--cycle", "path")]),
    "paper": (["paper", "--out", "@out/paper", "--cycles", "@missing"],
              [("--jobs", "num"), ("--error-levels", "num"), ("--grid", "list")]),
    "converge": (["converge", "--cycle", "@missing", "--setting", "hybrid-cold"], [("--levels", "num")]),
    "tradeoff": (["tradeoff", "--cycle", "@missing", "--setting", "hybrid-cold"],
                 [("--penalties", "list"), ("--off-dwells", "list"), ("--on-dwells", "list")]),
}
#: option -> (lo, hi, integer): a value outside, or not finite, must be refused with exit 2
LIMITS = {"--seed": (0, 2**32 - 1, True), "--preview-seed": (0, 2**32 - 1, True), "--speed-noise": (0, 10, False),
          "--horizon": (1, 120, False), "--noise-horizon": (1, 120, False), "--preview-sigma-kmh": (0, 100, False),
          "--zone-length-m": (0, 1e5, False), "--max-gap-s": (1, 3600, False), "--rate": (1e-3, 1e3, False),
          "--timeout": (1e-9, 3600, False), "--domain-id": (0, 232, True), "--workers": (1, 64, True),
          "--threads": (1, 64, True), "--engine-points": (4, 10**6, True), "--transmission-points": (4, 10**6, True),
          "--noise": (0, 1, False), "--jobs": (1, 64, True), "--error-levels": (0, 3, True), "--levels": (1, 8, True),
          "--e-step": (1e-6, 1e7, False), "--theta-step": (1e-6, 1e3, False), "--sigma-step": (1e-6, 1, False)}


def _impossible(flag: str, text: str) -> bool:
    """True when ``text`` given to ``flag`` is not a number in the option's documented range."""
    if flag not in LIMITS:
        return False
    lo, hi, integer = LIMITS[flag]
    try:
        v = int(text.strip()) if integer else float(text.strip())
    except ValueError:
        return True
    return not (math.isfinite(v) and lo <= v <= hi)


@st.composite
def argv_cases(draw) -> dict:
    name = draw(st.sampled_from(sorted(COMMANDS)))
    fixed, flags = COMMANDS[name]
    extra = draw(st.lists(st.sampled_from(flags).flatmap(lambda fk: _flag_values(*fk)), min_size=1, max_size=3))
    argv = list(fixed)
    for flag, value in extra:
        argv += [flag, value]
    wrong = any(_impossible(f, v) for f, v in extra)
    return {"category": "cli", "command": name, "argv": argv, "must_refuse": wrong}


def spec_cases() -> st.SearchStrategy[dict]:
    from test_fuzz import YAML_TOKENS, text_mutations

    return text_mutations(SPEC, YAML_TOKENS + ["1e-300", "-50000", "1e12", "[nedc, nedc]", "[]", "{}"]).map(
        lambda b: {"category": "sweep spec", "command": "sweep", "spec": b.decode("latin-1"), "must_refuse": False})


def _collect(strategy: st.SearchStrategy[dict], n: int) -> list[dict]:
    out: list[dict] = []

    @settings(max_examples=n, **FUZZ)
    @given(case=strategy)
    def gen(case: dict) -> None:
        out.append(case)

    gen()
    seen, unique = set(), []
    for c in out:  # Hypothesis shrinks and replays: keep each input once
        key = json.dumps(c, sort_keys=True)
        if key not in seen:
            seen.add(key)
            unique.append(c)
    return unique


# --- the child: runs every input in-process under the caps -------------------------------
def _materialise(case: dict, work: Path, i: int) -> list[str]:
    """The argv with its @placeholders made real in ``work`` (the folder that is hashed)."""
    out = work / "out" / f"c{i}"
    out.mkdir(parents=True, exist_ok=True)
    spec = work / "specs" / f"s{i}.yaml"
    if case.get("spec") is not None:
        spec.parent.mkdir(exist_ok=True)
        spec.write_text(case["spec"].replace("CYCLE", str(work / "short.csv")), encoding="latin-1")
    subst = {"@cycle": str(work / "short.csv"), "@dir": str(work / "a_dir"), "@fifo": str(work / "a_fifo"),
             "@missing": str(work / "missing.csv"), "@empty": str(work / "empty.csv"),
             "@policy_missing": str(work / "missing.npz"), "@plant": str(work / "plant.yaml"), "@spec": str(spec)}
    argv = []
    for a in case.get("argv") or ["sweep", "@spec", "--dry-run"]:
        if a.startswith("@out/"):
            a = str(out / a[5:])
        argv.append(subst.get(a, a))
    return argv


def _child(cases_file: str, results_file: str, work_dir: str) -> None:
    import contextlib
    import io
    import resource
    import signal
    import time

    resource.setrlimit(resource.RLIMIT_AS, (ADDRESS_SPACE_BYTES, ADDRESS_SPACE_BYTES))
    from mhems_app.cli import main as mhems_main

    class Hang(BaseException):
        pass

    def alarm(*_):
        raise Hang()

    signal.signal(signal.SIGALRM, alarm)
    work = Path(work_dir)
    cases = json.loads(Path(cases_file).read_text())
    results = []
    for i, case in enumerate(cases):
        argv = _materialise(case, work, i)
        err, out = io.StringIO(), io.StringIO()
        rc, trace, hang = None, None, False
        t0 = time.perf_counter()
        signal.alarm(SECONDS)
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
                rc = mhems_main(argv)
        except SystemExit as exc:  # argparse outside a parse() wrapper
            rc = exc.code if isinstance(exc.code, int) else 2
        except Hang:
            hang = True
        except BaseException as exc:  # noqa: BLE001 - a traceback is what this counts
            import traceback

            trace = "".join(traceback.format_exception_only(type(exc), exc)).strip()[:300]
        finally:
            signal.alarm(0)
        text = err.getvalue()
        results.append({"i": i, "argv": argv[:12], "rc": rc, "trace": trace or ("Traceback" in text and text[-300:])
                        or None, "hang": hang, "elapsed_s": time.perf_counter() - t0, "err": text[-600:],
                        "err_head": text[:600], "err_chars": len(text),
                        "category": case["category"], "command": case["command"],
                        "must_refuse": case["must_refuse"]})
        Path(results_file).write_text(json.dumps(results))
    results.append({"peak_rss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss})
    Path(results_file).write_text(json.dumps(results))


def _hash_tree(root: Path, skip: str = "out") -> dict[str, str]:
    """sha256 of every regular file under ``root`` except the scratch ``out``/``specs`` folders."""
    got = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root)
        if rel.parts[0] in (skip, "specs") or not p.is_file() or p.is_fifo():
            continue
        got[str(rel)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return got


def run_cases(cases: list[dict], tmp: Path) -> tuple[list[dict], int, dict[str, list[str]]]:
    """Run ``cases`` in one capped child; (results, peak RSS [KiB], files changed or lost)."""
    work = tmp / "work"
    work.mkdir()
    (work / "short.csv").write_text(CYCLE)
    (work / "empty.csv").write_text("")
    (work / "a_dir").mkdir()
    os.mkfifo(work / "a_fifo")
    from mhems.params import DEFAULT_PLANT_FILE

    (work / "plant.yaml").write_text(Path(DEFAULT_PLANT_FILE).read_text())
    before = _hash_tree(work)
    (tmp / "cases.json").write_text(json.dumps(cases))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")]))
    code = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import test_fuzz_cli as t; "
            f"t._child({str(tmp / 'cases.json')!r}, {str(tmp / 'results.json')!r}, {str(work)!r})")
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=SECONDS * len(cases) + 120)
    assert p.returncode == 0, p.stderr[-2000:]
    results = json.loads((tmp / "results.json").read_text())
    peak = results.pop()["peak_rss_kib"]
    after = _hash_tree(work)
    damage = {"lost": sorted(set(before) - set(after)),
              "changed": sorted(k for k in before if k in after and before[k] != after[k])}
    return results, peak, damage


def verdict(r: dict) -> str:
    """The outcome of one input: ok, traceback, hang, bad exit, accepted wrongly."""
    if r["hang"]:
        return "hang"
    if r["trace"]:
        return "traceback"
    if r["rc"] not in (0, 1, 2):
        return "bad exit"
    if r["must_refuse"] and r["rc"] != 2:
        return "accepted wrongly"
    return "ok"


@pytest.mark.slow
def test_fuzz_cli_arguments_and_sweep_specs(tmp_path: Path) -> None:
    cases = _collect(argv_cases(), N_ARGV) + _collect(spec_cases(), N_SPECS)
    assert len(cases) >= 150
    results, peak_kib, damage = run_cases(cases, tmp_path)
    assert len(results) == len(cases)
    bad = [(verdict(r), r["argv"], r["rc"], r["trace"] or r["err"][-200:]) for r in results if verdict(r) != "ok"]
    assert not bad, bad[:5]
    assert damage == {"lost": [], "changed": []}
    assert peak_kib / 1024 <= MAX_RSS_MIB, peak_kib
    refused = [r for r in results if r["rc"] == 2]
    assert len(refused) > len(results) // 3  # the generator does reach the checks
    for r in refused:  # a clear error: "<prog>: error: ..." (a usage error: after the usage lines)
        assert "error: " in r["err_head"] + r["err"], r
    # messages that echo a whole 5000-character value (sweep spec keys) are counted, not failed
    # here: the table reports them (scripts/fuzz_table.py)


def test_impossible_values_are_classified() -> None:
    assert _impossible("--seed", "-1") and _impossible("--seed", "nan") and not _impossible("--seed", "5")
    assert _impossible("--horizon", "1e400") and not _impossible("--horizon", "15")
    assert not _impossible("--cycle", "nan")  # not a number option
