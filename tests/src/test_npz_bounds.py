"""Policy files are refused before anything large is inflated, in bounded memory (issue 26).

Each forged file is built here, small on disk, and loaded by ``load_policy`` in a fresh
Python process whose peak RSS is taken from ``getrusage(RUSAGE_CHILDREN)`` of a wrapper
process that has no other child. The bound: the refusal costs at most 64 MiB above the
same process loading a legal policy, where the bombs declare or inflate to 1 GiB (the
issue saw 2.3 GB for a 1.3 MB map bomb and 3.1 GB for a 1.2 MB metadata bomb).
"""
from __future__ import annotations

import io
import json
import subprocess
import sys
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest

from mhems.errors import PolicyError
from mhems.npz import MAX_TEXT_MEMBER_BYTES, MemberSpec, read_npz_headers
from mhems.policy import load_policy, make_metadata
from mhems.policy.format import MAX_METADATA_BYTES, MAX_POLICY_STEPS, read_members

from test_npz import _npy_header, _policy, _zip_raw  # tests/src: the policy of 5 steps and the raw zip writer

MiB = 1 << 20
#: What a refusal may cost above loading a legal policy in the same kind of process [MiB].
RSS_MARGIN_MIB = 64
BOMB_BYTES = 1024 * MiB

_WRAPPER = r"""
import json, resource, subprocess, sys
code = sys.argv[1]
p = subprocess.run([sys.executable, "-c", code, *sys.argv[2:]], capture_output=True, text=True)
peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss  # KiB on Linux; the only child
print(json.dumps({"rc": p.returncode, "out": p.stdout, "err": p.stderr, "peak_kib": peak}))
"""

_LOADER = r"""
import sys
from mhems.errors import {error}
from {module} import {func}
try:
    {func}(sys.argv[1])
except {error} as exc:
    print(exc)
    sys.exit(2)
print("loaded")
"""
_LOAD = _LOADER.format(error="PolicyError", module="mhems.policy", func="load_policy")
_LOAD_STRATEGY = _LOADER.format(error="StrategyFileError", module="mhems.strategy_file", func="load_strategy_file")


def _peak_rss(path: Path, loader: str = _LOAD) -> tuple[int, str, float]:
    """(exit code, stdout, peak RSS [MiB]) of a fresh process that loads ``path`` with
    ``loader`` (a policy: ``_LOAD``; a strategy file: ``_LOAD_STRATEGY``)."""
    p = subprocess.run([sys.executable, "-c", _WRAPPER, loader, str(path)], capture_output=True, text=True,
                       timeout=120)
    got = json.loads(p.stdout)
    assert "Traceback" not in got["err"], got["err"]
    return got["rc"], got["out"].strip(), got["peak_kib"] / 1024.0


def _raw_deflate(data: bytes) -> tuple[bytes, int]:
    co = zlib.compressobj(6, zlib.DEFLATED, -15)
    return co.compress(data) + co.flush(), zlib.crc32(data)


def _inflating(prefix: bytes, total: int) -> tuple[bytes, int]:
    """A raw deflate stream of ``prefix`` + zeros, ``total`` bytes inflated, built 1 MiB at a
    time (a full-flushed block of zeros is self-contained, so one block is repeated)."""
    co = zlib.compressobj(9, zlib.DEFLATED, -15)
    first = co.compress(prefix + bytes(MiB - len(prefix))) + co.flush(zlib.Z_FULL_FLUSH)
    block = co.compress(bytes(MiB)) + co.flush(zlib.Z_FULL_FLUSH)
    crc = zlib.crc32(prefix + bytes(MiB - len(prefix)))
    for _ in range(total // MiB - 1):
        crc = zlib.crc32(bytes(MiB), crc)
    return first + block * (total // MiB - 1) + co.flush(zlib.Z_FINISH), crc


def _forge(base: Path, out: Path, members: dict[str, tuple[bytes, int, int]],
           metadata: dict | None = None) -> Path:
    """The policy ``base`` with members replaced by (raw deflate data, crc, declared size),
    and optionally another metadata; written to ``out``."""
    parts = []
    with zipfile.ZipFile(base) as src:
        for info in src.infolist():
            name = info.filename
            if name in members:
                parts.append((name, *members[name]))
                continue
            data = src.read(name)
            if name == "metadata.npy" and metadata is not None:
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.array(json.dumps(metadata)))
                data = buf.getvalue()
            raw, crc = _raw_deflate(data)
            parts.append((name, raw, crc, len(data)))
    out.write_bytes(_zip_raw(parts))
    return out


@pytest.fixture(scope="module")
def legal(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, float]:
    """A legal policy (5 steps) and the peak RSS of a process that loads it."""
    path = _policy(tmp_path_factory.mktemp("legal"))
    rc, out, peak = _peak_rss(path)
    assert (rc, out) == (0, "loaded")
    return path, peak


def _refused(path: Path, legal_peak_mib: float, match: str) -> float:
    assert path.stat().st_size < 8 * MiB  # small on disk
    rc, out, peak = _peak_rss(path)
    assert rc == 2 and match in out, out
    assert peak <= legal_peak_mib + RSS_MARGIN_MIB, (peak, legal_peak_mib)
    return peak


@pytest.mark.slow
def test_a_metadata_bomb_is_refused_from_the_zip_directory(legal, tmp_path: Path) -> None:
    """1 GiB of metadata declared honestly: refused from its declared size, nothing inflated."""
    base, peak0 = legal
    n_chars = (BOMB_BYTES - 128) // 4
    header = _npy_header(f"<U{n_chars}", ())
    header = header if len(header) == 128 else pytest.fail("header must be 128 bytes")
    data, crc = _inflating(header, BOMB_BYTES)
    bomb = _forge(base, tmp_path / "meta_bomb.npz", {"metadata.npy": (data, crc, BOMB_BYTES)})
    _refused(bomb, peak0, f"member metadata.npy declares {BOMB_BYTES} bytes uncompressed; it may hold at most "
                          f"{MAX_METADATA_BYTES} bytes")


@pytest.mark.slow
@pytest.mark.parametrize("member", ["metadata.npy", "control_map.npy"])
def test_a_member_lying_about_its_size_is_cut_off(legal, tmp_path: Path, member: str) -> None:
    """The zip directory and the .npy header declare the legal size; the stream inflates to
    1 GiB. The bounded reader stops at the declared size: a clear error, no 1 GiB."""
    base, peak0 = legal
    with zipfile.ZipFile(base) as zf:
        honest = zf.read(member)
    data, crc = _inflating(honest[:128] if member == "control_map.npy" else honest, BOMB_BYTES)
    bomb = _forge(base, tmp_path / "liar.npz", {member: (data, crc, len(honest))})
    _refused(bomb, peak0, f"member {member}")


@pytest.mark.slow
def test_a_policy_declaring_too_many_steps_is_refused_before_its_map(legal, tmp_path: Path) -> None:
    """A forged policy whose metadata and map agree on 10^7 steps (240 MB of map, 240 kB on
    disk): refused by its step count before the map is inflated."""
    base, peak0 = legal
    n = 10**7
    with zipfile.ZipFile(base) as zf:
        md = json.loads(str(np.load(io.BytesIO(zf.read("metadata.npy")))[()]))
    header = _npy_header("|u1", (n, 4, 3, 2))
    size = 128 + n * 24
    data, crc = _inflating(header, size - size % MiB)  # the stream: whole MiBs; declared: the honest size
    bomb = _forge(base, tmp_path / "steps.npz", {"control_map.npy": (data, crc, size)},
                  metadata=dict(md, cycle_n_steps=n))
    _refused(bomb, peak0, f"metadata cycle_n_steps {n} is not a whole number of steps in 1 .. {MAX_POLICY_STEPS}")


@pytest.mark.parametrize("value", [0, -1, 8000.5, True, "200", None, 10**30])
def test_cycle_n_steps_must_be_a_whole_number_in_range(tmp_path: Path, value: object) -> None:
    base = _policy(tmp_path)
    with zipfile.ZipFile(base) as zf:
        md = json.loads(str(np.load(io.BytesIO(zf.read("metadata.npy")))[()]))
    bad = _forge(base, tmp_path / "bad.npz", {}, metadata=dict(md, cycle_n_steps=value))
    with pytest.raises(PolicyError, match="cycle_n_steps"):
        load_policy(bad)


def test_check_metadata_runs_before_the_map_is_inflated(tmp_path: Path) -> None:
    """``read_members(check_metadata=...)`` sees the metadata first: a map that would fail its
    CRC is never read when the check refuses the policy (5000 steps: a map larger than what
    reading its header inflates)."""
    base = _policy(tmp_path, n=5000)
    with zipfile.ZipFile(base) as zf:
        honest = zf.read("control_map.npy")
    raw, crc = _raw_deflate(honest)
    broken = _forge(base, tmp_path / "crc.npz", {"control_map.npy": (raw, crc ^ 1, len(honest))})
    seen: list[dict] = []

    def other_cycle(md: dict) -> None:
        seen.append(md)
        raise PolicyError(f"policy for cycle {md['cycle']!r}, the run drives 'nedc'")

    with pytest.raises(PolicyError, match="the run drives 'nedc'"):
        read_members(broken.read_bytes(), where="crc.npz", check_metadata=other_cycle)
    assert seen and seen[0]["cycle_n_steps"] == 5000
    with pytest.raises(PolicyError, match="control_map.npy: corrupt"):  # without the check: the CRC
        read_members(broken.read_bytes(), where="crc.npz")


def test_a_string_member_has_its_own_limit() -> None:
    """A string (metadata) member of any npz format is capped at MAX_TEXT_MEMBER_BYTES unless
    its MemberSpec says otherwise: refused from the directory."""
    big = MAX_TEXT_MEMBER_BYTES + 1
    archive = _zip_raw([("metadata.npy", b"", 0, big)])
    with pytest.raises(PolicyError, match=f"declares {big} bytes uncompressed; it may hold at most "
                                          f"{MAX_TEXT_MEMBER_BYTES}"):
        read_npz_headers(archive, {"metadata": MemberSpec("U", None, (0,))}, max_bytes=1 << 30, where="m.npz",
                         error=PolicyError)
    assert MemberSpec("U", None, (0,), max_bytes=big).limit_bytes() == big
    assert MemberSpec("f", (8,), (1,)).limit_bytes() is None


def test_the_step_limit_is_the_cycles_limit() -> None:
    from mhems.cycles import MAX_CYCLE_SAMPLES

    assert MAX_POLICY_STEPS == MAX_CYCLE_SAMPLES


def test_a_legal_policy_still_loads(tmp_path: Path) -> None:
    md = make_metadata(cycle="x")
    assert md["format_version"] == 3
    pol = load_policy(_policy(tmp_path, n=9))
    assert pol.n_steps == 9


@pytest.mark.slow
def test_a_strategy_file_whose_metadata_lies_about_its_size_is_cut_off(tmp_path: Path) -> None:
    """The strategy file's metadata member declares its real size and inflates to 512 MiB
    (this took 1.08 GB of RSS before the bounded read): refused, in bounded memory."""
    from test_strategy_file import ecms_file

    from mhems.params import load_plant_params
    from mhems.settings import get_setting

    plant = get_setting("hybrid-cold").plant(load_plant_params())
    legal = ecms_file(plant).save(tmp_path / "legal.npz")

    rc, out, peak0 = _peak_rss(legal, _LOAD_STRATEGY)
    assert (rc, out) == (0, "loaded")
    with zipfile.ZipFile(legal) as zf:
        honest = zf.read("metadata.npy")
    data, crc = _inflating(honest, 512 * MiB)
    bomb = _forge(legal, tmp_path / "liar.npz", {"metadata.npy": (data, crc, len(honest))})
    assert bomb.stat().st_size < 8 * MiB
    rc, out, got = _peak_rss(bomb, _LOAD_STRATEGY)
    assert rc == 2 and "corrupt" in out, out
    assert got <= peak0 + RSS_MARGIN_MIB, (got, peak0)


def test_a_policy_claiming_the_runs_cycle_with_other_steps_is_refused(tmp_path: Path, capsys) -> None:
    """The issue's forged policy: the run's cycle hash, but 30 steps declared (and a map of
    30 stages) for a 20-step cycle. It ran to exit 0; now `simulate` refuses it (exit 2)."""
    from mhems.cycles import load_cycle
    from mhems.params import load_plant_params
    from mhems.policy import Policy
    from mhems.settings import get_setting
    from mhems_app.cli import main

    rows = ["time_s,speed_kmh"] + [f"{t},{min(t, 10) * 2.0}" for t in range(21)]
    cyc = tmp_path / "c20.csv"
    cyc.write_text("\n".join(rows) + "\n")
    c = load_cycle(cyc)
    plant = get_setting("hybrid-cold").plant(load_plant_params())
    md = make_metadata(setting="hybrid-cold", powertrain="hybrid", with_theta=True, cycle=c.name,
                       cycle_sha256=c.sha256, cycle_n_steps=30, params_sha256=plant.sha256, grids={},
                       solver_version="test")
    rng = np.random.default_rng(0)
    forged = Policy(rng.integers(0, 3, (30, 4, 3, 2), dtype=np.uint8), np.array([1, 2, 3], np.uint8),
                    np.array([0.0, 0.5, 0.0]), np.linspace(0.0, 1.5e5, 4), np.array([1, 2, 3], np.uint8),
                    np.array([20.0, 80.0]), md).save(tmp_path / "forged.npz")
    code = main(["simulate", "--cycle", str(cyc), "--powertrain", "hybrid", "--start", "cold", "--strategy",
                 "dp-policy", "--policy", str(forged)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert f"policy declares 30 steps but {c.name!r} has 20" in err and "Traceback" not in err, err
