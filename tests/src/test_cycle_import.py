"""``mhems.cycle_import``: a GPS log -> a 1 Hz cycle, with known answers for every rule."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from mhems.cycle_import import (
    MAX_ACCEL_M_S2,
    RAMP_M_S2,
    check_output_path,
    import_log,
    read_provenance,
    summary_lines,
    write_cycle_csv,
)
from mhems.cycles import available_cycles, load_cycle, parse_cycle_csv
from mhems.errors import CycleError, OutputError
from mhems.paths import REPO_ROOT

MPH_KMH = 1.609344
EXAMPLE = REPO_ROOT / "docs" / "examples" / "gps_drive.csv"


def gps_log_text(*, cycle: str = "cadc_urban", start_s: float = 10.0, stop_s: float = 250.0,
                 rate_hz: float = 10.0, jitter_s: float = 0.02, dropouts=((60.0, 3.0), (150.0, 4.0)),
                 clock0_s: float = 12.47, seed: int = 0) -> str:
    """A GPS-style log of ``cycle`` seconds ``start_s..stop_s``: ``rate_hz`` samples with
    jittered timestamps (a logger's clock, starting at ``clock0_s``), speed in mph to 0.01,
    a satellites column, samples missing in each ``(at_s, length_s)`` dropout (seconds from
    the log's start), and a trip that ends while rolling (cadc_urban at 250 s: 33 km/h).

    ``docs/examples/gps_drive.csv`` is ``gps_log_text()`` (checked by a test below)."""
    c = load_cycle(cycle)
    rng = np.random.default_rng(seed)
    n = int(round((stop_s - start_s) * rate_hz)) + 1
    tt = np.arange(n) / rate_hz
    tt[1:-1] += rng.uniform(-jitter_s, jitter_s, n - 2)
    keep = np.ones(n, dtype=bool)
    for at, length in dropouts:
        keep &= ~((tt >= at) & (tt < at + length))
    v_mph = np.interp(start_s + tt, c.time_s, c.speed_kmh) / MPH_KMH
    sats = 7 + rng.integers(0, 5, n)
    rows = ["time,speed_mph,sats"] + [f"{clock0_s + t:.2f},{v:.2f},{s}"
                                      for t, v, s, k in zip(tt, v_mph, sats, keep) if k]
    return "\n".join(rows) + "\n"


def _log(tmp_path: Path, text: str, name: str = "log.csv") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _rows(header: str, times, speeds) -> str:
    return header + "\n" + "".join(f"{float(t)!r},{float(v)!r}\n" for t, v in zip(times, speeds))


# --- known answers ----------------------------------------------------------------------
def test_10hz_ramp_resamples_to_the_exact_1hz_values_then_ramps_down(tmp_path):
    rng = np.random.default_rng(3)
    t = np.arange(201) / 10.0
    t[1:-1] += rng.uniform(-0.03, 0.03, 199)        # jittered 10 Hz, first at 0, last at 20 s
    v = 0.5 * 3.6 * t                                  # 0.5 m/s^2 from standstill, km/h
    cycle, rep = import_log(_log(tmp_path, _rows("time_s,speed_kmh", t, v)))
    ends_at = 0.5 * 3.6 * 20                           # 36 km/h: the log ends rolling
    tail = np.maximum(ends_at - RAMP_M_S2 * 3.6 * np.arange(1, 8), 0.0)   # 7 s to standstill
    np.testing.assert_allclose(cycle.speed_kmh, np.concatenate([1.8 * np.arange(21), tail]), atol=1e-9)
    assert cycle.speed_kmh[-1] == 0.0 and cycle.speed_kmh[-2] == pytest.approx(3.6)
    np.testing.assert_array_equal(cycle.time_s, np.arange(28.0))
    assert rep["trims"] == {"start": {"kind": "none", "seconds": 0.0, "speed_kmh": 0.0},
                            "end": {"kind": "ramp", "seconds": 7.0, "speed_kmh": 36.0}}
    assert rep["samples_in"] == rep["samples_used"] == 201 and rep["samples_out"] == 28
    assert rep["gaps_filled"] == [] and rep["fixes"] == []
    assert rep["options"]["speed_unit"] == "kmh" and rep["options"]["time_format"] == "seconds"


def _drive(n: int = 40, *, hole=None, every: float = 1.0):
    """1 Hz samples: 2 s standing, a 1 m/s^2 ramp to 36 km/h, cruise, a stop, 2 s standing."""
    t = np.arange(0.0, n + 1, every)
    v = np.clip(3.6 * (t - 2), 0, 36) - np.clip(3.6 * (t - (n - 12)), 0, 36)
    if hole is not None:
        keep = ~((t > hole[0]) & (t < hole[0] + hole[1]))
        t, v = t[keep], v[keep]
    return t, v


def test_3s_dropout_interpolated_and_reported(tmp_path):
    t, v = _drive(hole=(5.0, 3.0))                     # samples at 6 and 7 s missing
    cycle, rep = import_log(_log(tmp_path, _rows("t,speed_kmh", t, v)))
    full_t, full_v = _drive()
    # the ramp is linear across the hole, so the interpolation gives the missing values back
    np.testing.assert_allclose(cycle.speed_kmh, full_v[2:-2], atol=1e-12)   # 2 standing seconds trimmed per end
    assert rep["gaps_filled"] == [{"start_s": 5.0, "length_s": 3.0, "line": 8}]   # line: the sample after
    assert rep["trims"]["start"] == {"kind": "trimmed", "seconds": 2.0, "speed_kmh": 0.0}
    assert rep["trims"]["end"] == {"kind": "trimmed", "seconds": 2.0, "speed_kmh": 0.0}


def test_30s_dropout_refused_with_its_time_and_every_gap_named(tmp_path):
    t, v = _drive(n=100, hole=(10.0, 30.0))
    keep = ~((t > 60.0) & (t < 67.0))                  # and a second one of 7 s
    p = _log(tmp_path, _rows("t,speed_kmh", t[keep], v[keep]))
    with pytest.raises(CycleError, match=r"log\.csv: 2 gap\(s\) longer than 5 s \(--max-gap-s\), seconds from "
                                         r"the first sample: at 10\.000 s for 30\.000 s \(lines 12-13\); "
                                         r"at 60\.000 s for 7\.000 s \(lines 33-34\)"):
        import_log(p)
    cycle, rep = import_log(p, max_gap_s=30.0)         # the limit is an option
    assert [g["length_s"] for g in rep["gaps_filled"]] == [30.0, 7.0]


def test_mph_to_kmh_exactly_and_unit_from_the_suffix(tmp_path):
    t = np.arange(6.0)
    mph = [0.0, 5.0, 10.0, 10.0, 5.0, 0.0]             # 1 mph = 1.609344 km/h (international mile)
    cycle, rep = import_log(_log(tmp_path, _rows("Time,Speed (mph)", t, mph)))
    np.testing.assert_array_equal(cycle.speed_kmh, [0.0, 8.04672, 16.09344, 16.09344, 8.04672, 0.0])
    assert rep["options"]["speed_unit"] == "mph" and rep["options"]["speed_col"] == "Speed (mph)"
    # the same numbers with the unit given instead: m/s
    cycle, rep = import_log(_log(tmp_path, _rows("t,speed", t, [0, 1, 2, 2, 1, 0])), speed_unit="m/s")
    np.testing.assert_array_equal(cycle.speed_kmh, [0.0, 3.6, 7.2, 7.2, 3.6, 0.0])


@pytest.mark.parametrize("header,unit", [("speed_kmh", "kmh"), ("Speed [km/h]", "kmh"), ("kph", "kmh"),
                                         ("speed_mph", "mph"), ("velocity_m_s", "m/s"), ("speed_m/s", "m/s"),
                                         ("GPS Speed (mps)", "m/s")])
def test_unit_suffixes(tmp_path, header, unit):
    _, rep = import_log(_log(tmp_path, _rows(f"timestamp,{header}", range(4), [0, 1.0, 1.0, 0])))
    assert rep["options"]["speed_unit"] == unit and rep["options"]["speed_col"] == header


def test_trims_and_ramp_from_a_rolling_start(tmp_path):
    # 5 s standing, a move, 4 s standing: one standing sample kept at each end
    v = [0.2, 0.0, 0.4, 0.0, 0.0, 3.6, 7.2, 3.6, 0.3, 0.0, 0.0, 0.0]
    cycle, rep = import_log(_log(tmp_path, _rows("t,v_kmh", range(len(v)), v)))
    np.testing.assert_array_equal(cycle.speed_kmh, [0.0, 3.6, 7.2, 3.6, 0.0])
    assert rep["trims"] == {"start": {"kind": "trimmed", "seconds": 4.0, "speed_kmh": 0.0},
                            "end": {"kind": "trimmed", "seconds": 3.0, "speed_kmh": 0.0}}
    # a log that starts at 20 km/h: a 1.5 m/s^2 ramp (5.4 km/h per s) up to it, 4 s long
    cycle, rep = import_log(_log(tmp_path, _rows("t,v_kmh", range(4), [20.0, 20.0, 10.0, 0.0])))
    np.testing.assert_allclose(cycle.speed_kmh, [0.0, 3.8, 9.2, 14.6, 20.0, 20.0, 10.0, 0.0], atol=1e-12)
    assert rep["trims"]["start"] == {"kind": "ramp", "seconds": 4.0, "speed_kmh": 20.0}
    assert rep["trims"]["end"]["kind"] == "none"


def test_impossible_acceleration_clipped_and_reported(tmp_path):
    # a GPS glitch: 20 -> 80 -> 20 km/h in 1 s steps (16.7 m/s^2 up)
    v = [0.0, 10.0, 20.0, 80.0, 20.0, 10.0, 0.0]
    cycle, rep = import_log(_log(tmp_path, _rows("t,speed_kmh", range(len(v)), v)))
    up = MAX_ACCEL_M_S2 * 3.6                          # 14.4 km/h in one second
    np.testing.assert_allclose(cycle.speed_kmh, [0.0, 10.0, 20.0, 20.0 + up, 20.0, 10.0, 0.0])
    assert rep["fixes"] == [{"time_s": 3.0, "log_time_s": 3.0, "before_kmh": 80.0, "after_kmh": 34.4,
                             "accel_m_s2": 16.667}]
    # a drop 60 -> 0 in 1 s (a dropout written as 0): -8 m/s^2 at most, carried forward
    v = [0.0, 14.0, 28.0, 42.0, 56.0, 60.0, 0.0, 60.0, 46.0, 32.0, 18.0, 4.0, 0.0]
    cycle, rep = import_log(_log(tmp_path, _rows("t,speed_kmh", range(len(v)), v)))
    assert [(f["time_s"], f["before_kmh"], f["after_kmh"]) for f in rep["fixes"]] == [
        (6.0, 0.0, 31.2), (7.0, 60.0, 45.6)]
    assert np.all(np.diff(cycle.speed_kmh) / 3.6 <= MAX_ACCEL_M_S2 + 1e-9)


def test_duplicates_dropped_and_empty_speeds_skipped(tmp_path):
    text = "time_s,speed_kmh\n0,0\n1,3.6\n1,3.6\n2,7.2\n3,\n4,3.6\n5,0\n"
    cycle, rep = import_log(_log(tmp_path, text))
    np.testing.assert_allclose(cycle.speed_kmh, [0, 3.6, 7.2, 5.4, 3.6, 0])
    assert rep["duplicates_dropped"] == [4] and rep["rows_without_speed"] == [6]
    assert rep["samples_in"] == 7 and rep["samples_used"] == 5


def test_iso_8601_timestamps(tmp_path):
    text = ("timestamp,speed_m_s\n2026-05-01T08:00:00.0Z,0\n2026-05-01T08:00:00.5Z,0.5\n"
            "2026-05-01T08:00:01.0Z,1\n2026-05-01T08:00:02.5Z,2.5\n2026-05-01T08:00:03Z,0\n")
    cycle, rep = import_log(_log(tmp_path, text))
    np.testing.assert_allclose(cycle.speed_kmh, [0.0, 3.6, 7.2, 0.0])   # 7.2 at 2 s: 3.6..9 over 1..2.5 s
    assert rep["options"]["time_format"] == "iso8601"
    # an offset: the clock is UTC inside; a log crossing midnight is fine
    text = "time,speed_kmh\n2026-05-01T23:59:59+02:00,0\n2026-05-02T00:00:00+02:00,5\n2026-05-02T00:00:01+02:00,0\n"
    assert import_log(_log(tmp_path, text))[0].n_steps == 2


# --- the file ---------------------------------------------------------------------------
def test_written_cycle_reads_back_with_the_same_sha256_and_its_provenance(tmp_path):
    log = _log(tmp_path, gps_log_text(stop_s=120.0))
    cycle, rep = import_log(log, name="mine")
    out = write_cycle_csv(tmp_path / "mine.csv", cycle, rep)
    assert out.sha256 == cycle.sha256 == rep["sha256"] == load_cycle(tmp_path / "mine.csv").sha256
    prov = read_provenance(tmp_path / "mine.csv")
    assert prov == json.loads(json.dumps(rep))          # every key, every fix
    import hashlib
    assert prov["source"] == "log.csv" and prov["source_sha256"] == hashlib.sha256(log.read_bytes()).hexdigest()
    text = (tmp_path / "mine.csv").read_text()
    assert text.startswith("# tool: ") and "\ntime_s,speed_kmh\n0,0.0\n1," in text
    # the same samples without the comments: the same hash
    bare = tmp_path / "bare.csv"
    bare.write_text(text[text.index("time_s,"):])
    assert parse_cycle_csv(bare).sha256 == cycle.sha256
    assert not list(tmp_path.glob(".*tmp"))


def test_comment_lines_do_not_change_a_shipped_cycles_hash(tmp_path):
    for name in available_cycles():
        c = load_cycle(name)
        p = tmp_path / f"{name}.csv"
        p.write_text("# a comment\n#another: {}\n" + Path(c.path).read_text())
        assert parse_cycle_csv(p).sha256 == c.sha256, name
    p.write_text("# only a comment\n")
    with pytest.raises(CycleError, match=r":2: header must be 'time_s,speed_kmh', got \(empty file\)"):
        parse_cycle_csv(p)
    p.write_text("# c\nt,v\n0,0\n")
    with pytest.raises(CycleError, match=r":2: header must be"):
        parse_cycle_csv(p)


def test_the_shipped_example_log_is_the_generator_and_imports_as_documented(tmp_path):
    assert EXAMPLE.read_text() == gps_log_text()         # docs/examples/gps_drive.csv: remade by gps_log_text()
    assert EXAMPLE.stat().st_size < 60_000
    cycle, rep = import_log(EXAMPLE)
    assert rep["options"]["speed_col"] == "speed_mph" and rep["options"]["speed_unit"] == "mph"
    assert [round(g["length_s"]) for g in rep["gaps_filled"]] == [3, 4]
    assert rep["trims"]["start"]["kind"] == "trimmed" and rep["trims"]["end"]["kind"] == "ramp"
    assert rep["fixes"] == []
    # the drive is cadc_urban seconds 20..250 (the log starts at 10 s, 10 s standing trimmed to
    # one sample): the 1 Hz samples come back within 0.15 km/h (10 Hz points straddle the
    # trace's kinks; mph to 0.01), within 3 km/h in the two interpolated dropouts
    ref = load_cycle("cadc_urban").speed_kmh[20:251]
    n = ref.size
    err = np.abs(cycle.speed_kmh[:n] - ref)
    in_gap = np.zeros(n, dtype=bool)
    for g in rep["gaps_filled"]:   # log time -> cycle time: 10 s earlier
        in_gap[int(g["start_s"]) - 10:int(g["start_s"] + g["length_s"]) - 9] = True
    assert in_gap.sum() == 10 and err[~in_gap].max() < 0.15 and err[in_gap].max() < 3.0
    assert cycle.speed_kmh[n - 1] == pytest.approx(ref[-1], abs=0.3)
    assert "\n".join(summary_lines("x.csv", rep)).count("\n") == 6


# --- the output path --------------------------------------------------------------------
def test_check_output_path(tmp_path):
    """The project's output rule, and an existing file only with force."""
    log = _log(tmp_path, "t,speed_kmh\n0,0\n")
    check_output_path(log, tmp_path / "new.csv", force=False)
    with pytest.raises(OutputError, match=r"log\.csv: is the input"):
        check_output_path(log, log, force=True)
    os.link(log, tmp_path / "hard.csv")
    with pytest.raises(OutputError, match=r"hard\.csv: is the input"):
        check_output_path(log, tmp_path / "hard.csv", force=True)
    (tmp_path / "link.csv").symlink_to(tmp_path / "elsewhere.csv")
    with pytest.raises(OutputError, match=r"link\.csv: is a symbolic link"):
        check_output_path(log, tmp_path / "link.csv", force=False)
    old = _log(tmp_path, "time_s,speed_kmh\n0,0\n1,0\n", "old.csv")
    with pytest.raises(OutputError, match=r"old\.csv: exists; give --force to replace it"):
        check_output_path(log, old, force=False)
    check_output_path(log, old, force=True)
    with pytest.raises(OutputError, match=r"is a directory"):
        check_output_path(log, tmp_path, force=True)
    check_output_path(log, tmp_path / "nope" / "x.csv", force=False)  # a missing folder is made


# --- bad logs ---------------------------------------------------------------------------
OK = "time_s,speed_kmh\n0,0\n1,3.6\n2,0\n"


@pytest.mark.parametrize("text,kwargs,match", [
    ("", {}, r"log\.csv:1: empty GPS log"),
    ("# only\n\n", {}, r"log\.csv:1: empty GPS log"),
    ("time_s,speed_kmh\n", {}, r"log\.csv:2: GPS log has a header but no data rows"),
    ("time_s,speed_kmh\n0,0\n1,fast\n", {}, r"log\.csv:3: column 2 'speed_kmh': not a number: 'fast'"),
    ("time_s,speed_kmh\n0,0\nsoon,3\n", {}, r"log\.csv:3: column 1 'time_s': not a time \(seconds or ISO 8601"),
    ("time_s,speed_kmh\n0,0\n,3\n", {}, r"log\.csv:3: column 1 'time_s': empty time"),
    ("time_s,speed_kmh\n0,0\nnan,3\n", {}, r"log\.csv:3: column 1 'time_s': time must be finite, got 'nan'"),
    ("time_s,speed_kmh\n0,0\n1,inf\n", {}, r"log\.csv:3: column 2 'speed_kmh': speed must be finite, got 'inf'"),
    ("time_s,speed_kmh\n0,0\n1,NaN\n", {}, r"log\.csv:3: column 2 'speed_kmh': speed must be finite"),
    ("time_s,speed_kmh\n0,0\n1,-2\n", {}, r"log\.csv:3: column 2 'speed_kmh': speed must be >= 0"),
    ("time_s,speed_mph\n0,0\n1,200\n", {}, r"log\.csv:3: column 2 'speed_mph': speed 321\.9 km/h is above 250"),
    ("time_s,speed_kmh\n0,0\n1\n", {}, r"log\.csv:3: 1 column\(s\), the header has 2"),
    ("time_s,speed_kmh\n0,0\n2,3\n1,3\n", {}, r"log\.csv:4: column 1 'time_s': time goes backwards: '1' after the "
                                              r"time of line 3"),
    ("time_s,speed_kmh\n0,0\n1,3\n1,4\n", {}, r"log\.csv:4: column 1 'time_s': two speeds at the same time '1' "
                                              r"\(lines 3 and 4\)"),
    ("time_s,speed_kmh\n0,0\n2026-05-01T08:00:00Z,3\n", {}, r"log\.csv:3: column 1 'time_s': .* is a date-time, "
                                                            r"but the log's first time is a number of seconds"),
    ("t,v\n2026-05-01T08:00:00Z,0\n2026-05-01T08:00:01,3\n", {"speed_unit": "kmh"},
     r"log\.csv:3: column 1 't': .* has no UTC offset, unlike the log's first time"),
    ("time_s,speed_kmh\n0,0\n0.5,3\n", {}, r"log\.csv: GPS log covers 0\.5 s; at least 1 s"),
    ("time_s,speed_kmh\n0,0\n", {}, r"log\.csv: GPS log has 1 sample\(s\)"),
    ("time_s,speed_kmh\n0,0\n1,0.4\n2,0\n", {}, r"log\.csv: the speed never exceeds 0\.5 km/h"),
    ("a,b\n0,0\n", {}, r"log\.csv:1: no time column found among 'a', 'b'; name it with --time-col"),
    ("time,speed_kmh,speed_mph\n0,0,0\n", {}, r"log\.csv:1: 2 columns could be the speed: 'speed_kmh' \(column 2\), "
                                             r"'speed_mph' \(column 3\); choose one with --speed-col"),
    ("# logger v2\ntime,t,speed_kmh\n0,0,0\n", {}, r"log\.csv:2: 2 columns could be the time: 'time' \(column 1\)"),
    ("time,speed\n0,0\n", {}, r"log\.csv:1: column 2 'speed': cannot tell the speed unit from the name; give "
                              r"--speed-unit kmh\|mph\|m/s"),
    ("time,speed_mph\n0,0\n", {"speed_unit": "kmh"}, r"log\.csv:1: column 2 'speed_mph' says mph, but the speed "
                                                     r"unit given is kmh"),
    (OK, {"speed_col": "kmh"}, r"log\.csv:1: no column 'kmh' \(--speed-col\); the columns are 'time_s', 'speed_kmh'"),
    (OK, {"speed_unit": "knots"}, r"speed unit must be one of kmh, mph, m/s, got 'knots'"),
    (OK, {"max_gap_s": float("nan")}, r"max gap must be a finite number >= 1 s, got nan"),
    (OK, {"time_col": "speed_kmh"}, r"log\.csv:1: time and speed are the same column 'speed_kmh'"),
])
def test_bad_log_names_file_line_and_column(tmp_path, text, kwargs, match):
    p = _log(tmp_path, text)
    with pytest.raises(CycleError, match=match):
        import_log(p, **kwargs)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["log.csv"]   # nothing written


def test_not_utf8_names_the_line(tmp_path):
    p = tmp_path / "log.csv"
    p.write_bytes(b"time_s,speed_kmh\n0,0\n1,3\xe9\n")
    with pytest.raises(CycleError, match=r"log\.csv:3: not UTF-8 text \(byte 0xe9 at offset 24\); save the GPS log"):
        import_log(p)


def test_missing_file(tmp_path):
    with pytest.raises(CycleError, match=r"nope\.csv: cannot read GPS log"):
        import_log(tmp_path / "nope.csv")
