"""Baseline simulation: the known answers of DESIGN.md 3.2 for the conventional car."""

import json

import pytest

from mhems.baseline import baseline
from mhems_app.cli import main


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


def test_time_step_must_equal_the_cycle_step(tmp_path, capsys):
    """Regression: time_step_s 0.5 with a 1 Hz cycle gave 215.8 g instead of 391.4 g."""
    from pathlib import Path

    from mhems.cycles import check_time_step, load_cycle
    from mhems.errors import ParameterError
    from mhems.params import DEFAULT_PLANT_FILE, load_plant_params
    from mhems.settings import get_setting
    from mhems.simulate import simulate
    from mhems.strategies.rule_based import RuleBased

    bad = tmp_path / "half.yaml"
    bad.write_text(Path(DEFAULT_PLANT_FILE).read_text().replace("time_step_s: 1.0", "time_step_s: 0.5"))
    params = load_plant_params(bad)
    cycle = load_cycle("nedc")
    match = r"half\.yaml: simulation\.time_step_s is 0\.5 s, but cycle 'nedc' \(.*nedc\.csv\) is sampled every 1 s"
    with pytest.raises(ParameterError, match=match):
        check_time_step(cycle, params)
    setting = get_setting("conventional-cold")
    plant = setting.plant(params)
    with pytest.raises(ParameterError, match=match):
        simulate(cycle, plant, setting.initial_state(plant), RuleBased(plant))
    assert main(["simulate", "--cycle", "nedc", "--powertrain", "conventional", "--start", "cold",
                 "--params", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "simulation.time_step_s" in err and "half.yaml" in err and len(err.strip().splitlines()) == 1
    check_time_step(cycle, load_plant_params())  # the shipped files agree


def test_cycle_that_does_not_move_is_reported_not_a_traceback(tmp_path, capsys):
    """Found by the fuzz suite: l/100 km is None without distance; the text output crashed."""
    still = tmp_path / "still.csv"
    still.write_text("time_s,speed_kmh\n0,0\n1,0\n2,0\n")
    assert main(["simulate", "--cycle", str(still), "--powertrain", "hybrid", "--start", "cold"]) == 0
    assert "- l/100 km over 0.000 km" in capsys.readouterr().out
