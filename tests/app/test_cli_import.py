"""``mhems cycles import`` end to end: a GPS-style log in, a cycle out that ``simulate``
runs; bad logs and bad ``--out`` paths exit 2 with one line and write nothing; ``mhems
cycles [--json]`` unchanged."""

from __future__ import annotations

import json
import shutil

import pytest

from mhems.cycles import available_cycles, load_cycle
from mhems.cycle_import import read_provenance
from mhems.paths import REPO_ROOT
from mhems_app.cli import main

EXAMPLE = REPO_ROOT / "docs" / "examples" / "gps_drive.csv"   # 10 Hz, mph, two dropouts, ends rolling


@pytest.fixture
def log(tmp_path):
    p = tmp_path / "gps_drive.csv"
    shutil.copy(EXAMPLE, p)
    return p


def test_import_then_simulate(tmp_path, log, capsys):
    out = tmp_path / "my_drive.csv"
    assert main(["cycles", "import", str(log), "--out", str(out), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["out"] == str(out) and rep["source"] == "gps_drive.csv"
    assert rep["samples_in"] == 2333 and rep["samples_out"] == 238 and rep["duration_s"] == 237.0
    assert [round(g["length_s"]) for g in rep["gaps_filled"]] == [3, 4]
    assert rep["trims"]["end"] == {"kind": "ramp", "seconds": 7.0, "speed_kmh": 33.0076}
    cycle = load_cycle(out)
    assert cycle.name == "my_drive" and cycle.sha256 == rep["sha256"] and cycle.n_steps == 237
    assert read_provenance(out)["fixes"] == rep["fixes"] == []
    assert main(["simulate", "--cycle", str(out), "--powertrain", "hybrid", "--start", "cold", "--json"]) == 0
    sim = json.loads(capsys.readouterr().out)
    assert sim["infeasible_steps"] == 0 and sim["distance_km"] == pytest.approx(rep["distance_km"], abs=1e-3)
    assert sim["fuel_g"] > 0


def test_text_summary(tmp_path, log, capsys):
    out = tmp_path / "d.csv"
    assert main(["cycles", "import", str(log), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.startswith(f"imported gps_drive.csv -> {out}: 237 s, 1.185 km, 2333 samples in, 238 out (1 Hz)\n")
    assert "gaps filled (<= 5 s): 2: at 59.99 s for 3.02 s; at 150 s for 4.02 s" in text
    assert "start: 10 s of standstill trimmed; end: ramp to standstill added, 7 s at 1.5 m/s2" in text


def _one_error_line(capsys, *needles):
    err = capsys.readouterr().err
    assert err.startswith("mhems: error: ") and err.count("\n") == 1, err
    for n in needles:
        assert n in err, err
    return err


def test_existing_out_needs_force_and_the_input_is_never_the_out(tmp_path, log, capsys):
    out = tmp_path / "d.csv"
    out.write_text("keep me\n")
    assert main(["cycles", "import", str(log), "--out", str(out)]) == 2
    _one_error_line(capsys, "d.csv: exists and is not a csv file this command writes")
    assert out.read_text() == "keep me\n"
    assert main(["cycles", "import", str(log), "--out", str(out), "--force", "--json"]) == 0
    assert load_cycle(out).n_steps == 237
    before = log.read_bytes()
    for target in (log, tmp_path / "." / log.name):
        assert main(["cycles", "import", str(log), "--out", str(target), "--force"]) == 2
        _one_error_line(capsys, "is the input")
    link = tmp_path / "link.csv"
    link.symlink_to(tmp_path / "elsewhere.csv")
    assert main(["cycles", "import", str(log), "--out", str(link)]) == 2
    _one_error_line(capsys, "link.csv: is a symbolic link")
    # --force replaces the link itself, never its target
    assert main(["cycles", "import", str(log), "--out", str(link), "--force"]) == 0
    assert not link.is_symlink() and load_cycle(link).n_steps == 237
    assert log.read_bytes() == before and not (tmp_path / "elsewhere.csv").exists()


@pytest.mark.parametrize("body,args,needles", [
    (b"time,speed_mph\n0,0\n1,12\n2,x\n", [], ["log.csv:4: column 2 'speed_mph': not a number: 'x'"]),
    (b"time,speed_mph\n0,0\n1,12\n0.5,3\n", [], ["log.csv:4: column 1 'time': time goes backwards"]),
    (b"time,speed_mph\n0,0\n1,12\n40,3\n41,0\n", [], ["gap(s) longer than 5 s", "at 1.000 s for 39.000 s (lines 3-4)"]),
    (b"time,speed_mph\n0,0\n1,nan\n", [], ["log.csv:3: column 2 'speed_mph': speed must be finite"]),
    (b"time,speed_mph\n0,0\n1,1\xff\n", [], ["log.csv:3: not UTF-8 text"]),
    (b"", [], ["log.csv:1: empty GPS log"]),
    (b"time,lat,lon\n0,1,2\n", [], ["log.csv:1: no speed column found among 'time', 'lat', 'lon'"]),
    (b"time,speed_mph\n0,0\n1,12\n", ["--speed-col", "v"], ["log.csv:1: no column 'v' (--speed-col)"]),
])
def test_bad_log_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, body, args, needles):
    p = tmp_path / "log.csv"
    p.write_bytes(body)
    assert main(["cycles", "import", str(p), "--out", str(tmp_path / "out.csv"), *args]) == 2
    _one_error_line(capsys, *needles)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["log.csv"]   # no output, no temporary file


def test_a_max_gap_out_of_range_is_refused_as_the_arguments_are_parsed(tmp_path, capsys):
    """--max-gap-s is bounded by mhems.limits (1 .. 3600 s): a usage error before the log is read."""
    p = tmp_path / "log.csv"
    p.write_bytes(b"time,speed_mph\n0,0\n1,12\n2,0\n")
    assert main(["cycles", "import", str(p), "--out", str(tmp_path / "out.csv"), "--max-gap-s", "0.5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert "argument --max-gap-s: 0.5 is below the lower limit 1 (allowed 1 .. 3600)" in err, err
    assert sorted(x.name for x in tmp_path.iterdir()) == ["log.csv"]


def test_cycles_listing_unchanged(capsys):
    assert main(["cycles", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows["cycles"]] == available_cycles() and rows["missing"][0]["name"] == "ehv"
    assert main(["cycles"]) == 0
    text = capsys.readouterr().out
    assert text.startswith("cycle ") and "cadc_urban" in text and "ehv" in text
