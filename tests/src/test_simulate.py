"""Baseline simulation: the known answers of DESIGN.md 3.2 for the conventional car."""

import json

import pytest

from mhems.cli import baseline, main


def test_conventional_nedc_cold_above_warm_with_warmup():
    cold = baseline("nedc", "conventional", "cold")
    warm = baseline("nedc", "conventional", "warm")
    assert cold["fuel_g"] > warm["fuel_g"]
    # DESIGN.md 3.2: about 400 g warm (4.9 l/100 km), +9 % cold, warm-up about 900 s
    assert warm["fuel_g"] == pytest.approx(400, rel=0.05)
    assert cold["fuel_g"] / warm["fuel_g"] - 1 == pytest.approx(0.09, abs=0.02)
    assert cold["warmup_s"] == pytest.approx(900, rel=0.1)
    assert warm["warmup_s"] == 0.0
    assert cold["infeasible_steps"] == warm["infeasible_steps"] == 0


def test_hybrid_rule_based_saves_fuel():
    h = baseline("nedc", "hybrid", "warm")
    c = baseline("nedc", "conventional", "warm")
    assert h["fuel_g"] < c["fuel_g"]


def test_cli_json_keys(capsys):
    assert main(["simulate", "--cycle", "nedc", "--powertrain", "hybrid", "--start", "warm", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("fuel_g", "fuel_l_per_100km", "distance_km", "warmup_s", "infeasible_steps", "engine_starts",
                "engine_starts_per_km", "mode_switches", "min_engine_on_s", "min_engine_off_s"):
        assert key in out
    assert out["infeasible_steps"] == 0 and out["engine_starts"] > 0  # the baseline keeps the default constraints
    assert out["min_engine_on_s"] >= 3.0 and out["min_engine_off_s"] >= 3.0
    assert main(["cycles", "--json"]) == 0
    cyc = json.loads(capsys.readouterr().out)
    assert {r["name"] for r in cyc["cycles"]} >= {"nedc", "ftp75", "jc08", "wltc_class3b_lmh", "cadc_urban"}
    assert cyc["missing"][0]["name"] == "ehv"


def test_cli_bad_input_is_one_clear_line(capsys, tmp_path):
    assert main(["simulate", "--cycle", "nope", "--powertrain", "hybrid", "--start", "cold"]) == 2
    assert "unknown cycle 'nope'" in capsys.readouterr().err
    bad = tmp_path / "p.yaml"
    bad.write_text("vehicle: {}\n")
    assert main(["simulate", "--cycle", "nedc", "--powertrain", "hybrid", "--start", "cold", "--params", str(bad)]) == 2
    assert "p.yaml: cvt: missing section" in capsys.readouterr().err
