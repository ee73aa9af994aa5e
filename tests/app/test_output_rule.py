"""The one output rule (mhems.outputs) on every command with an output flag: an output is
never an input, never written through a symbolic link, never an existing file of another
kind (unless --force), and it is refused before any work (a solve, a node) starts.

Each row of COMMANDS is the cheapest invocation of one command with its output flag; the
refused cases are instant because the check comes first.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable

import pytest

from mhems.errors import OutputError
from mhems.outputs import check_output
from mhems_app.cli import main as mhems_main

MCAP_MAGIC = b"\x89MCAP0\r\n"
CYCLE = "time_s,speed_kmh\n0,0\n1,3.6\n2,7.2\n3,10.8\n4,7.2\n5,3.6\n6,0\n7,0\n"
COARSE = "10000,10,0.5"


@pytest.fixture
def files(tmp_path: Path) -> dict[str, Path]:
    """The inputs of the commands: a tiny cycle, rig data, a sweep spec, a (fake) bag, a
    foreign file, and a victim outside the output folder."""
    d = tmp_path / "work"
    d.mkdir()
    (d / "c.csv").write_text(CYCLE)
    (d / "rig.csv").write_text("temp_c,mu_e\n20,1.2\n80,1.0\n")
    (d / "spec.yaml").write_text(
        "cycles: [c.csv]\nsettings: [hybrid-cold]\nparams: {flywheel.energy_max_j: [50000]}\n"
        "grids: {rotor_energy_step_j: 10000, temp_step_k: 10, sigma_step: 0.5}\nstore_policies: false\n")
    (d / "b.mcap").write_bytes(MCAP_MAGIC + b"\x00" * 64 + MCAP_MAGIC)  # read only after the check
    (d / "thesis.tex").write_text("\\documentclass{article}\n")
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "victim.txt").write_text("precious\n")
    return {"dir": d, "cycle": d / "c.csv", "rig": d / "rig.csv", "spec": d / "spec.yaml", "bag": d / "b.mcap",
            "foreign": d / "thesis.tex", "victim": outside / "victim.txt"}


Argv = Callable[[dict[str, Path], str], list[str]]
#: name -> (argv for an output path, the input that case (a) points the output at, file kind)
COMMANDS: dict[str, tuple[Argv, str, str]] = {
    "simulate --trace": (lambda f, o: ["simulate", "--cycle", str(f["cycle"]), "--powertrain", "hybrid",
                                       "--start", "cold", "--trace", o], "cycle", "file"),
    "solve --out": (lambda f, o: ["solve", "--cycle", str(f["cycle"]), "--setting", "hybrid-cold", "--grid", COARSE,
                                  "--out", o], "cycle", "file"),
    "paper --out": (lambda f, o: ["paper", "--cycles", str(f["cycle"]), "--grid", COARSE, "--no-cache", "--jobs", "1",
                                  "--out", o], "cycle", "dir"),
    "tradeoff --plot": (lambda f, o: ["tradeoff", "--cycle", str(f["cycle"]), "--setting", "hybrid-cold", "--grid",
                                      COARSE, "--plot", o], "cycle", "file"),
    "identify engine --out": (lambda f, o: ["identify", "engine", "--data", str(f["rig"]), "--out", o], "rig", "file"),
    "identify engine --plot": (lambda f, o: ["identify", "engine", "--data", str(f["rig"]), "--plot", o], "rig",
                               "file"),
    "identify synth --out": (lambda f, o: ["identify", "synth", "--cycle", str(f["cycle"]), "--out", o], "cycle",
                             "dir"),
    "sweep --out": (lambda f, o: ["sweep", str(f["spec"]), "--out", o], "spec", "dir"),
    "train --out": (lambda f, o: ["train", "--strategy", "ecms", "--cycles", str(f["cycle"]), "--setting",
                                  "hybrid-cold", "--out", o], "cycle", "file"),
    "causal --out": (lambda f, o: ["causal", "--cycles", str(f["cycle"]), "--unseen", "none", "--out", o], "cycle",
                     "dir"),
    "bag export --csv": (lambda f, o: ["bag", "export", str(f["bag"]), "--topic", "/mhems/state", "--csv", o], "bag",
                         "file"),
    "bag plot --out": (lambda f, o: ["bag", "plot", str(f["bag"]), "--out", o], "bag", "file"),
    "bag recover --out": (lambda f, o: ["bag", "recover", str(f["bag"]), "--out", o], "bag", "file"),
    "emulate --record": (lambda f, o: ["emulate", "--cycle", str(f["cycle"]), "--setting", "hybrid-cold",
                                       "--strategy", "rule-based", "--clock", "lockstep", "--record", o], "cycle",
                         "file"),
    "emulate --log-dir": (lambda f, o: ["emulate", "--cycle", str(f["cycle"]), "--setting", "hybrid-cold",
                                        "--strategy", "rule-based", "--clock", "lockstep", "--no-record",
                                        "--log-dir", o], "cycle", "dir"),
}


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, float]:
    t0 = time.monotonic()
    rc = mhems_main(argv)
    took = time.monotonic() - t0
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return rc, err, took


def _snapshot(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file() and not p.is_symlink()}


@pytest.mark.parametrize("name", list(COMMANDS))
def test_output_that_is_an_input_is_refused(name: str, files: dict[str, Path], capsys) -> None:
    argv, input_key, _kind = COMMANDS[name]
    before = _snapshot(files["dir"])
    rc, err, took = _run(argv(files, str(files[input_key])), capsys)
    assert rc == 2 and "is the input" in err, err
    assert _snapshot(files["dir"]) == before, "no file changed, none written"
    if name.startswith("emulate"):
        assert took < 5.0, "refused before any node starts"


@pytest.mark.parametrize("name", list(COMMANDS))
def test_output_through_a_symlink_is_refused(name: str, files: dict[str, Path], capsys) -> None:
    argv, _input, kind = COMMANDS[name]
    link = files["dir"] / ("link" if kind == "dir" else "link.out")
    os.symlink(files["victim"], link)
    rc, err, _took = _run(argv(files, str(link)), capsys)
    assert rc == 2 and ("symbolic link" in err or "not a folder" in err or "existing file" in err), err
    assert files["victim"].read_text() == "precious\n" and link.is_symlink()


@pytest.mark.parametrize("name", list(COMMANDS))
def test_existing_foreign_file_is_refused(name: str, files: dict[str, Path], capsys) -> None:
    argv, _input, kind = COMMANDS[name]
    rc, err, took = _run(argv(files, str(files["foreign"])), capsys)
    assert rc == 2, err
    assert ("existing file, not a folder" if kind == "dir" else "--force replaces it") in err, err
    assert files["foreign"].read_text() == "\\documentclass{article}\n"
    if name.startswith("emulate"):
        assert took < 5.0 and not any(files["dir"].glob("*.log"))


@pytest.mark.parametrize("name", ["paper --out", "identify synth --out", "sweep --out", "causal --out"])
def test_folder_with_foreign_files_is_refused(name: str, files: dict[str, Path], capsys) -> None:
    argv, _input, _kind = COMMANDS[name]
    out = files["dir"] / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep\n")
    rc, err, _took = _run(argv(files, str(out)), capsys)
    assert rc == 2 and "notes.txt" in err and "--force" in err, err
    assert (out / "notes.txt").read_text() == "keep\n"


def test_force_replaces_a_foreign_file_and_the_right_kind_is_replaced(files: dict[str, Path], capsys) -> None:
    argv, _input, _kind = COMMANDS["simulate --trace"]
    out = files["foreign"]
    rc, err, _took = _run([*argv(files, str(out)), "--force"], capsys)
    assert rc == 0, err
    header = out.read_text().splitlines()[0]
    assert header.startswith("time_s,speed_kmh,mode,")
    out.write_text(header + "\n")  # an old trace: of the kind simulate writes
    rc, err, _took = _run(argv(files, str(out)), capsys)
    assert rc == 0, err
    assert len(out.read_text().splitlines()) == 9  # header + 8 samples: replaced


def test_solve_replaces_a_policy(files: dict[str, Path], capsys) -> None:
    import zipfile

    argv, _input, _kind = COMMANDS["solve --out"]
    out = files["dir"] / "p.npz"
    with zipfile.ZipFile(out, "w") as zf:  # what the kind test looks at: the member names
        zf.writestr("metadata.npy", b"old")
        zf.writestr("control_map.npy", b"old")
    old = out.read_bytes()
    rc, err, _took = _run(argv(files, str(out)), capsys)
    assert rc == 0, err
    assert out.read_bytes() != old and out.read_bytes()[:4] == b"PK\x03\x04"


def test_hard_link_to_an_input_is_the_input(tmp_path: Path) -> None:
    src = tmp_path / "c.csv"
    src.write_text(CYCLE)
    os.link(src, tmp_path / "alias.csv")
    with pytest.raises(OutputError, match="is the input"):
        check_output(tmp_path / "alias.csv", kind="csv", inputs=[src], force=True)


def test_unmakeable_folder_is_a_clear_error() -> None:
    with pytest.raises(OutputError, match=r"/proc/nope/p\.npz: cannot create the folder /proc/nope"):
        check_output("/proc/nope/p.npz", kind="policy")


@pytest.mark.parametrize("kind,content,ok", [
    ("bag", MCAP_MAGIC + b"rest", True), ("bag", b"PK\x03\x04", False),
    ("png", b"\x89PNG\r\n\x1a\nrest", True), ("png", b"GIF89a", False),
    ("json", b'  {"a": 1}', True), ("json", b"a: 1", False),
    ("yaml", b"# mhems parameter overlay: c_e1\nthermal: {}\n", True), ("yaml", b"thermal: {}\n", False),
    ("csv", b"time_s,speed_kmh\n0,0\n", True), ("csv", b"\\documentclass{article}\n", False),
    ("policy", b"PK\x03\x04 not a zip", False),
])
def test_kind_tests(tmp_path: Path, kind: str, content: bytes, ok: bool) -> None:
    p = tmp_path / "x"
    p.write_bytes(content)
    if ok:
        assert check_output(p, kind=kind) == p
    else:
        with pytest.raises(OutputError, match="not a .* file this command writes"):
            check_output(p, kind=kind)
    assert p.read_bytes() == content


def test_symlinked_parent_folder_pointing_elsewhere_is_refused(tmp_path: Path) -> None:
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "out").mkdir()
    os.symlink(tmp_path / "elsewhere", tmp_path / "out" / "linked")
    with pytest.raises(OutputError, match="is a symbolic link to .*elsewhere"):
        check_output(tmp_path / "out" / "linked" / "p.npz", kind="policy")
