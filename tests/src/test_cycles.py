"""Cycles: statistics against SOURCES.md, validation of user CSVs."""

import re
from pathlib import Path

import numpy as np
import pytest

from mhems.cycles import available_cycles, load_cycle, parse_cycle_csv
from mhems.errors import CycleError
from mhems.paths import CYCLES_DIR


def _sources_table():
    rows = {}
    for line in (Path(CYCLES_DIR) / "SOURCES.md").read_text().splitlines():
        m = re.match(r"\| (\w+)\.csv \| [^|]+ \| (\d+) \| ([\d.]+)(?: \(official [\d.]+\))? \| ([\d.]+) \| ([\d.]+) \|", line)
        if m:
            rows[m.group(1)] = tuple(float(g) for g in m.groups()[1:])
    return rows


def test_every_cycle_matches_sources_md():
    table = _sources_table()
    assert set(table) == set(available_cycles())
    for name, (dur, dist, vmax, vmean) in table.items():
        s = load_cycle(name).stats()
        assert s["duration_s"] == dur
        assert s["distance_km"] == pytest.approx(dist, abs=6e-4)
        assert s["v_max_kmh"] == pytest.approx(vmax, abs=0.05)
        assert s["v_mean_kmh"] == pytest.approx(vmean, abs=0.006)


def test_step_mean_speed_gives_cycle_distance():
    c = load_cycle("nedc")
    assert c.n_steps == 1180
    assert np.sum(c.step_speed_m_s) / 1000 == pytest.approx(c.distance_km, rel=1e-12)
    assert c.step_accel_m_s2[11] == pytest.approx(15 / 3.6 / 4)  # 0 -> 15 km/h in 4 s


def test_user_csv_by_path(tmp_path):
    p = tmp_path / "mine.csv"
    p.write_text("time_s,speed_kmh\n0,0\n1,3.6\n2,0\n")
    c = load_cycle(p)
    assert c.name == "mine" and c.n_steps == 2 and c.distance_km == pytest.approx(0.001)


@pytest.mark.parametrize("body,match", [
    ("t,v\n0,0\n", r"bad\.csv:1: header must be 'time_s,speed_kmh'"),
    ("", r"bad\.csv:1: header"),
    ("time_s,speed_kmh\n0,0\n2,5\n", r"bad\.csv:3: time_s must be 1 \(1 Hz from 0\)"),
    ("time_s,speed_kmh\n1,0\n2,5\n", r"bad\.csv:2: time_s must be 0"),
    ("time_s,speed_kmh\n0,0\n1,-5\n", r"bad\.csv:3: speed_kmh must be finite and >= 0"),
    ("time_s,speed_kmh\n0,0\n1,nan\n", r"bad\.csv:3: speed_kmh must be finite"),
    ("time_s,speed_kmh\n0,0\n1,fast\n", r"bad\.csv:3: not a number"),
    ("time_s,speed_kmh\n0,0\n1,2,3\n", r"bad\.csv:3: expected 2 columns"),
    ("time_s,speed_kmh\n0,0\n", r"bad\.csv: a cycle needs at least 2 samples"),
])
def test_bad_csv_names_file_and_line(tmp_path, body, match):
    p = tmp_path / "bad.csv"
    p.write_text(body)
    with pytest.raises(CycleError, match=match):
        parse_cycle_csv(p)


def test_unknown_and_missing_cycles():
    with pytest.raises(CycleError, match="unknown cycle 'nedcc'.*nedc"):
        load_cycle("nedcc")
    with pytest.raises(CycleError, match="'ehv' is not available: sportive Eindhoven"):
        load_cycle("ehv")
    with pytest.raises(CycleError, match="no such cycle file"):
        load_cycle("/nonexistent/dir/x.csv")


def test_hash_depends_on_content_only(tmp_path):
    a = tmp_path / "a.csv"
    b = tmp_path / "b.csv"
    a.write_text("time_s,speed_kmh\n0,0\n1,3.6\n")
    b.write_text("time_s, speed_kmh\n0.0,0.00\n1,3.60\n")
    assert load_cycle(a).sha256 == load_cycle(b).sha256
    assert load_cycle(a).sha256 != load_cycle("nedc").sha256


def test_a_cycle_longer_than_48_hours_is_refused_with_the_limit(tmp_path) -> None:
    from mhems.cycles import MAX_CYCLE_SAMPLES, parse_cycle_csv

    ok = tmp_path / "two_days.csv"
    ok.write_text("time_s,speed_kmh\n" + "".join(f"{i},0\n" for i in range(MAX_CYCLE_SAMPLES)))
    assert parse_cycle_csv(ok).n_steps == MAX_CYCLE_SAMPLES - 1
    bad = tmp_path / "too_long.csv"
    bad.write_text(ok.read_text() + f"{MAX_CYCLE_SAMPLES},0\n")
    with pytest.raises(CycleError, match=f"too_long.csv:{MAX_CYCLE_SAMPLES + 2}: more than {MAX_CYCLE_SAMPLES} "
                                         r"samples \(48 h at 1 Hz"):
        parse_cycle_csv(bad)
