"""Fuzzing the inputs (Hypothesis, derandomized: the same examples on every run).

Cycle CSVs, plant/DP YAML, MCAP bags and .npz archives are mutated (truncation, bit flips,
random bytes, other encodings, a BOM, duplicate keys, aliases, huge numbers, NaN, wrong
types, empty files) and fed to the command line in-process. Every input must end in exit
0 or exit 2 with one line on stderr naming the file: never a traceback, never more than a
few seconds, never a changed input or a destroyed output.

The named regression cases of the issue are in test_yaml_safety.py, test_textfiles.py,
bag/test_verify.py, test_npz.py and test_simulate.py.
"""
from __future__ import annotations

import itertools
import json
import os
import resource
import sys
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from mhems.bag import cli as bag_cli
from mhems.bag.reader import read_messages
from mhems_app.cli import main as mhems_main
from mhems.errors import FileFormatError, MhemsError
from mhems.npz import read_npz
from mhems.params import DEFAULT_PLANT_FILE
from mhems.paths import PARAMS_DIR

REPO = Path(__file__).resolve().parents[2]
SECONDS = 60.0  # per command: catches hangs and blow-ups (0.01-0.3 s idle; 26 s seen with a sweep and a DP running beside it)
# one place for the budget: derandomized (reproducible in CI), no example database
FUZZ = dict(derandomize=True, database=None, deadline=None, print_blob=False,
            suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                   HealthCheck.data_too_large])

CYCLE = "\n".join((REPO / "cycles" / "nedc.csv").read_text().splitlines()[:21]) + "\n"
PLANT = Path(DEFAULT_PLANT_FILE).read_text()
DP = (PARAMS_DIR / "dp.yaml").read_text()
_counter = itertools.count()


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("fuzz")
    (d / "short.csv").write_text(CYCLE)
    return d


def _new(workdir: Path, name: str, data: bytes) -> Path:
    """A fresh file per example (load_cycle caches by path and mtime)."""
    d = workdir / f"x{next(_counter)}"
    d.mkdir()
    p = d / name
    p.write_bytes(data)
    return p


# --- mutations --------------------------------------------------------------------------
def _spread(i: int, n: int) -> int:
    """Position ``i`` scrambled over 0..n-1: Hypothesis favours small integers, which would
    put most mutations into the first bytes (the magic) of a file."""
    return (i * 7919 + n // 3) % n if n else 0


def _apply(data: bytes, ops: list[tuple]) -> bytes:
    b = bytearray(data)
    for op, *args in ops:
        n = len(b)
        if op == "truncate":
            del b[_spread(args[0], n + 1):]
        elif op == "flip" and n:
            b[_spread(args[0], n)] ^= 1 << args[1]
        elif op == "overwrite" and n:
            i = _spread(args[0], n)
            b[i:i + len(args[1])] = args[1]
        elif op == "insert":
            i = _spread(args[0], n + 1)
            b[i:i] = args[1]
        elif op == "delete" and n:
            i = _spread(args[0], n)
            del b[i:i + args[1]]
    return bytes(b)


def byte_mutations(data: bytes, max_ops: int = 3) -> st.SearchStrategy[bytes]:
    pos = st.integers(0, max(0, len(data)))
    op = st.one_of(
        st.tuples(st.just("truncate"), pos),
        st.tuples(st.just("flip"), pos, st.integers(0, 7)),
        st.tuples(st.just("overwrite"), pos, st.binary(min_size=1, max_size=16)),
        st.tuples(st.just("insert"), pos, st.binary(min_size=1, max_size=16)),
        st.tuples(st.just("delete"), pos, st.integers(1, 64)),
    )
    return st.lists(op, min_size=1, max_size=max_ops).map(lambda ops: _apply(data, ops))


BAD_TOKENS = [".nan", ".inf", "-.inf", "nan", "inf", "1e400", "-1", "0", "9" * 400, "9" * 5000, "true", "null", "~",
              "[1, 2]", "{a: 1}", "&a 1", "*a", "'str'", "2001-01-01", "!!binary aGk=", "!!python/none ''",
              "[" * 100 + "]" * 100, "x" * 5000, "", " ", "'", "\"", "\t", "é", "\x00", "0x10", "1_000", "1,2,3"]


def _encode(text: str, encoding: str) -> bytes:
    if encoding == "bom":
        return b"\xef\xbb\xbf" + text.encode()
    return text.encode(encoding, "replace")


def text_mutations(text: str, tokens: list[str]) -> st.SearchStrategy[bytes]:
    """Line-level edits (replace a value, duplicate, delete, swap lines), then an encoding."""
    lines = text.splitlines()
    idx = st.integers(0, len(lines) - 1)
    edit = st.one_of(
        st.tuples(st.just("value"), idx, st.sampled_from(tokens)),
        st.tuples(st.just("dup"), idx),
        st.tuples(st.just("del"), idx),
        st.tuples(st.just("swap"), idx, idx),
    )

    def apply(args: tuple[list[tuple], str]) -> bytes:
        edits, encoding = args
        out = list(lines)
        for e in edits:
            i = e[1] % len(out) if out else 0
            if not out:
                break
            if e[0] == "value":
                key, sep, _ = out[i].partition(":")
                out[i] = f"{key}{sep} {e[2]}" if sep else out[i].split(",")[0] + "," + e[2]
            elif e[0] == "dup":
                out.insert(i, out[i])
            elif e[0] == "del":
                del out[i]
            else:
                j = e[2] % len(out)
                out[i], out[j] = out[j], out[i]
        return _encode("\n".join(out) + "\n", encoding)

    return st.tuples(st.lists(edit, min_size=1, max_size=3),
                     st.sampled_from(["utf-8", "utf-8", "utf-8", "bom", "latin-1", "utf-16", "cp1252"])).map(apply)


# --- the check every input goes through ----------------------------------------------
def _run(capsys: pytest.CaptureFixture[str], fn, *, inputs: list[Path], names: list[str],
         outputs: list[Path] = (), codes: tuple[int, ...] = (0, 2)) -> int:
    before_in = {p: p.read_bytes() for p in inputs}
    before_out = {p: p.read_bytes() for p in outputs if p.is_file()}
    t0 = time.perf_counter()
    try:
        rc = fn()  # an exception here is a traceback: the test fails with it
    except BaseException:
        _log("traceback", time.perf_counter() - t0)
        raise
    elapsed = time.perf_counter() - t0
    err = capsys.readouterr().err
    lost = any(p.read_bytes() != d for p, d in before_in.items()) or (
        rc != 0 and any(p.read_bytes() != d for p, d in before_out.items()))
    _log("hang" if elapsed >= SECONDS else "traceback" if "Traceback" in err else "files lost" if lost
         else "clear error" if rc != 0 else "accepted", elapsed)
    assert elapsed < SECONDS, f"{elapsed:.1f} s"
    assert rc in codes, (rc, err)
    if rc != 0:
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
        assert any(n in err for n in names), (names, err)
        assert len(err) < 1000, err
    for p, data in before_in.items():
        assert p.read_bytes() == data, f"input {p} changed"
    if rc != 0:
        for p, data in before_out.items():
            assert p.read_bytes() == data, f"output {p} destroyed"
    for p in [*inputs, *outputs]:
        assert not [q for q in p.parent.iterdir() if q.name.endswith(".tmp")], "temporary file left"
    event(f"exit {rc}" + (f": {_kind(err)}" if rc else ""))
    return rc


def _log(outcome: str, elapsed: float) -> None:
    """One line per input into ``$MHEMS_FUZZ_LOG`` (scripts/fuzz_table.py counts them)."""
    path = os.environ.get("MHEMS_FUZZ_LOG")
    if path:
        test = os.environ.get("PYTEST_CURRENT_TEST", "?").split("::")[-1].split(" ")[0]
        with open(path, "a") as f:
            f.write(json.dumps({"test": test, "outcome": outcome, "elapsed_s": round(elapsed, 3),
                                "peak_rss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}) + "\n")


def _kind(err: str) -> str:
    """A coarse class of the message, for --hypothesis-show-statistics."""
    import re

    text = re.sub(r"\S*/\S*", "", err)  # paths vary
    text = re.sub(r"\d+", "N", text)
    return text.split(":", 2)[-1].strip()[:40]


def _simulate(cycle: Path, params: Path | None = None) -> int:
    argv = ["simulate", "--cycle", str(cycle), "--powertrain", "hybrid", "--start", "cold"]
    return mhems_main(argv + (["--params", str(params)] if params else []))


def _rc(fn) -> int:
    """Library call -> CLI-like exit code (MhemsError = 2, printed on one line)."""
    try:
        fn()
    except MhemsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


# --- cycle CSVs ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def warm_solver(workdir: Path) -> None:
    """One solve first: numba's compilation (or cache load) is not the input's doing."""
    assert mhems_main(["solve", "--cycle", str(workdir / "short.csv"), "--setting", "hybrid-cold",
                       "--grid", "50000,30,0.5", "--out", str(workdir / "warm.npz")]) == 0


CSV_TOKENS = ["nan", "inf", "-1", "1e400", "9" * 5000, "abc", "", " ", "0x10", "1,2", "1;2", "é", "\x00", "3.6e1"]


@pytest.mark.slow
@settings(max_examples=200, **FUZZ)
@given(data=st.one_of(byte_mutations(CYCLE.encode()), text_mutations(CYCLE, CSV_TOKENS),
                      st.binary(max_size=300), st.just(b"")))
def test_fuzz_cycle_csv(workdir: Path, warm_solver: None, capsys: pytest.CaptureFixture[str], data: bytes) -> None:
    p = _new(workdir, "cycle.csv", data)
    if _run(capsys, lambda: _simulate(p), inputs=[p], names=["cycle.csv"]) == 0:
        argv = ["solve", "--cycle", str(p), "--setting", "hybrid-cold", "--grid", "50000,30,0.5",
                "--out", str(p.parent / "p.npz")]
        # exit 1: solved, but infeasible (a trace faster than the car), with a warning line
        _run(capsys, lambda: mhems_main(argv), inputs=[p], names=["cycle.csv", "warning:"], codes=(0, 1, 2))


def _fuel_map() -> str:
    rows = ["speed_rpm,torque_nm,fuel_power_w"]
    rows += [f"{s},{t},{1000 + 2 * s + 300 * t}" for s in (800, 3000, 6000) for t in (0, 100, 200)]
    return "\n".join(rows) + "\n"


@settings(max_examples=80, **FUZZ)
@given(data=st.one_of(byte_mutations(_fuel_map().encode()), text_mutations(_fuel_map(), CSV_TOKENS)))
def test_fuzz_fuel_map_csv(workdir: Path, capsys: pytest.CaptureFixture[str], data: bytes) -> None:
    m = _new(workdir, "map.csv", data)
    y = m.parent / "plant.yaml"
    y.write_text(PLANT.replace("fuel_model: willans", "fuel_model: map").replace("fuel_map_csv: null",
                                                                                 "fuel_map_csv: map.csv"))
    _run(capsys, lambda: _simulate(workdir / "short.csv", y), inputs=[m, y], names=["map.csv"])


# --- YAML ----------------------------------------------------------------------------------
def _bomb() -> str:
    parts = ["&a [x, x, x, x, x, x, x, x, x]"]
    parts += [f"&{chr(98 + i)} [" + ", ".join([f"*{chr(97 + i)}"] * 9) + "]" for i in range(8)]
    return "[" + ", ".join(parts) + "]"


YAML_TOKENS = BAD_TOKENS + [_bomb()]


@pytest.mark.slow
@settings(max_examples=300, **FUZZ)
@given(data=st.one_of(text_mutations(PLANT, YAML_TOKENS), byte_mutations(PLANT.encode())))
def test_fuzz_params_yaml(workdir: Path, capsys: pytest.CaptureFixture[str], data: bytes) -> None:
    p = _new(workdir, "plant.yaml", data)
    _run(capsys, lambda: _simulate(workdir / "short.csv", p), inputs=[p], names=["plant.yaml"])


@settings(max_examples=80, **FUZZ)
@given(data=st.one_of(text_mutations(DP, YAML_TOKENS), byte_mutations(DP.encode())))
def test_fuzz_dp_yaml(workdir: Path, warm_solver: None, capsys: pytest.CaptureFixture[str], data: bytes) -> None:
    p = _new(workdir, "dp.yaml", data)
    out = p.parent / "policy.npz"
    argv = ["solve", "--cycle", str(workdir / "short.csv"), "--setting", "hybrid-cold", "--dp-params", str(p),
            "--grid", "50000,30,0.5", "--out", str(out)]
    _run(capsys, lambda: mhems_main(argv), inputs=[p], names=["dp.yaml"])


@settings(max_examples=80, **FUZZ)
@given(data=text_mutations((PARAMS_DIR / "settings.yaml").read_text(), YAML_TOKENS))
def test_fuzz_settings_yaml(workdir: Path, capsys: pytest.CaptureFixture[str], data: bytes) -> None:
    from mhems.settings import load_settings

    p = _new(workdir, "settings.yaml", data)
    _run(capsys, lambda: _rc(lambda: load_settings(p)), inputs=[p], names=["settings.yaml"])


# --- MCAP ------------------------------------------------------------------------------------
_BAGS: dict[str, bytes] = {}


def _base_bag(compression: str) -> bytes:
    if compression not in _BAGS:
        import tempfile

        from test_roundtrip import _write_bag  # tests/src/bag: on sys.path (fixture below)

        with tempfile.TemporaryDirectory() as d:
            p = Path(d) / "b.mcap"
            _write_bag(p, compression, n=8, chunk_size_bytes=512)
            _BAGS[compression] = p.read_bytes()
    return _BAGS[compression]


def _bag_cases() -> st.SearchStrategy[bytes]:
    """A mutated bag of each compression: mostly bit flips (a chunk, an index, the footer),
    else any byte mutation (truncation, overwritten or inserted bytes)."""
    from mhems.bag import available_compressions

    def mutated(compression: str) -> st.SearchStrategy[bytes]:
        base = _base_bag(compression)
        flip = st.tuples(st.just("flip"), st.integers(0, len(base) - 1), st.integers(0, 7))
        return st.one_of(st.lists(flip, min_size=1, max_size=3).map(lambda ops: _apply(base, ops)),
                         byte_mutations(base, max_ops=2))

    return st.sampled_from(available_compressions()).flatmap(mutated)


def _bag_inputs() -> st.SearchStrategy[bytes]:
    """80 % mutated bags; else random bytes, two magics, an intact bag."""
    from mhems.bag import available_compressions

    other = st.one_of(st.binary(max_size=200), st.just(b"\x89MCAP0\r\n" * 2),
                      st.sampled_from(available_compressions()).map(_base_bag))
    return st.integers(0, 9).flatmap(lambda k: _bag_cases() if k < 8 else other)


@pytest.fixture(autouse=True, scope="module")
def _bag_tests_on_path():
    sys.path.insert(0, str(Path(__file__).parent / "bag"))
    yield
    sys.path.remove(str(Path(__file__).parent / "bag"))


@pytest.mark.slow
@settings(max_examples=200, **FUZZ)
@given(data=_bag_inputs())
def test_fuzz_mcap(workdir: Path, capsys: pytest.CaptureFixture[str], data: bytes) -> None:
    p = _new(workdir, "run.mcap", data)
    csv = p.parent / "existing.csv"
    csv.write_text("log_time_s,publish_time_s,precious\n")  # an earlier export: the output rule lets it be replaced
    rec = p.parent / "run.recovered.mcap"
    _run(capsys, lambda: bag_cli.main(["info", str(p)]), inputs=[p], names=["run.mcap"])
    _run(capsys, lambda: bag_cli.main(["export", str(p), "--topic", "/mhems/state", "--csv", str(csv)]),
         inputs=[p], names=["run.mcap", "/mhems/state"], outputs=[csv])

    def replay() -> int:  # the launcher's --replay reads the reference this way
        return _rc(lambda: [(m.step, m.cycle_name, m.n_steps) for _, _, m in read_messages(p, "/mhems/reference")])

    _run(capsys, replay, inputs=[p], names=["run.mcap"])
    if _run(capsys, lambda: bag_cli.main(["recover", str(p)]), inputs=[p], names=["run.mcap"]) == 0:
        # what recover writes is whole and passes every check
        assert _run(capsys, lambda: bag_cli.main(["info", str(rec)]), inputs=[rec], names=[]) == 0
    else:
        assert not rec.exists()


@settings(max_examples=15, **FUZZ)
@given(data=_bag_cases())
def test_fuzz_mcap_plot(workdir: Path, capsys: pytest.CaptureFixture[str], data: bytes) -> None:
    p = _new(workdir, "run.mcap", data)
    png = p.parent / "run.png"
    png.write_bytes(b"\x89PNG precious")
    _run(capsys, lambda: bag_cli.main(["plot", str(p), "--out", str(png)]), inputs=[p],
         names=["run.mcap", "/mhems/state"], outputs=[png])


# --- npz -------------------------------------------------------------------------------------
def _policy_bytes() -> bytes:
    import tempfile

    from test_npz import _policy

    with tempfile.TemporaryDirectory() as d:
        return _policy(Path(d)).read_bytes()


def _npz_cases() -> st.SearchStrategy[bytes]:
    import io
    import zipfile

    import numpy as np

    base = _policy_bytes()
    shapes = st.lists(st.sampled_from([0, 1, 3, 10**6, 10**12, 2**40]), max_size=4).map(tuple)
    dtypes = st.sampled_from(["|u1", "<f8", ">f8", "<i8", "|O", "<U10", "|b1", "<c16"])

    def member(args: tuple) -> bytes:
        name, dtype, shape, extra = args
        buf = io.BytesIO()
        np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False, "shape": shape})
        out = io.BytesIO()
        with zipfile.ZipFile(io.BytesIO(base)) as src, zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as dst:
            for info in src.infolist():
                dst.writestr(info.filename, buf.getvalue() + extra if info.filename == name else src.read(info))
        return out.getvalue()

    names = st.sampled_from(["metadata.npy", "control_map.npy", "control_mode.npy", "energy_axis_j.npy"])
    return st.one_of(byte_mutations(base), st.tuples(names, dtypes, shapes, st.binary(max_size=64)).map(member))


@settings(max_examples=300, **FUZZ)
@given(data=_npz_cases())
def test_fuzz_npz(workdir: Path, capsys: pytest.CaptureFixture[str], data: bytes) -> None:
    from test_npz import POLICY_MEMBERS

    p = _new(workdir, "policy.npz", data)

    def read() -> int:
        try:
            arrays = read_npz(p, POLICY_MEMBERS, max_bytes=1 << 24, where=str(p))
        except FileFormatError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        assert set(arrays) == set(POLICY_MEMBERS)
        return 0

    _run(capsys, read, inputs=[p], names=["policy.npz"])
