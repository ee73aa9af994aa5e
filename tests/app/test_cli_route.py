"""``mhems route CYCLE``: the stops, segment speeds and typical rates of a cycle (exit 0),
the JSON a route preview reads back, and one-line errors (exit 2)."""

from __future__ import annotations

import json

import pytest

from mhems.route import load_route
from mhems_app.cli import main


def test_route_cadc_urban_json(capsys):
    assert main(["route", "cadc_urban", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["format"] == "mhems-route" and d["name"] == "cadc_urban"
    stops, segs = d["stops"], d["segments"]
    assert len(stops) >= 10 and len(segs) == len(stops) - 1
    assert stops[0]["distance_m"] == 0.0
    assert all(b["distance_m"] > a["distance_m"] for a, b in zip(stops, stops[1:]))
    assert all(0.0 < s["cruise_speed_m_s"] <= 57.7 / 3.6 for s in segs)  # its top speed is 57.7 km/h
    assert 0.2 < d["accel_m_s2"] < 2.0 and 0.2 < d["decel_m_s2"] < 2.0
    assert stops[-1]["distance_m"] == pytest.approx(4869.8, abs=0.1)  # the cycle's distance


def test_route_text_and_out_file(tmp_path, capsys):
    out = tmp_path / "nedc_route.json"
    assert main(["route", "nedc", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.startswith("route of nedc: 14 stops over 11.013 km")
    assert "(destination)" in text and f"wrote {out}" in text
    r = load_route(out)
    assert r.n_stops == 14 and r.cruise_speed_m_s[:3] * 3.6 == pytest.approx([15.0, 32.0, 50.0])


def test_route_errors_are_one_line(tmp_path, capsys):
    assert main(["route", "no_such_cycle"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown cycle 'no_such_cycle'" in err
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,speed_kmh\n0,0\n1,x\n")
    assert main(["route", str(bad), "--json"]) == 2
    assert "bad.csv:3: not a number" in capsys.readouterr().err


def test_route_speed_zones(capsys):
    assert main(["route", "nedc", "--zone-length-m", "1000", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    eudc = d["segments"][-1]["zones"]
    # zones of at least 1000 m at the trace's speed changes: 70, 50, 70, then the climb to 120 km/h
    assert [round(z["speed_m_s"] * 3.6, 1) for z in eudc] == [70.0, 50.0, 70.0, 100.0, 114.0]
    assert d["source"]["zone_length_m"] == 1000.0
    assert main(["route", "nedc", "--zone-length-m", "1000"]) == 0
    assert "speed zones (17, about 1000 m): 0 m 15.0," in capsys.readouterr().out
    assert main(["route", "nedc", "--zone-length-m", "-3"]) == 2
    assert "argument --zone-length-m: -3 is below the lower limit 0" in capsys.readouterr().err
