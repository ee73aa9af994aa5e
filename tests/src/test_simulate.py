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


# --- the plant's guard (mhems.model.override) ---------------------------------------------------
def _bare_loop(cycle, plant, x0, controller):
    """The forward simulation without a guard (as before it existed): the bare model's step,
    clipped and flagged when infeasible. Returns (fuel, states, infeasible steps)."""
    from mhems.model import State, step

    x, fuel, states, bad_at = x0, 0.0, [tuple(x0)], []
    for k in range(cycle.n_steps):
        v, a = float(cycle.step_speed_m_s[k]), float(cycle.step_accel_m_s2[k])
        u = controller(k, x, v, a)
        (e1, p1, t1), _c, bad, sig = step(x, u, (v, a), plant)
        fuel += float(sig["fuel_g"])
        if bad:
            bad_at.append(k)
        x = State(float(e1), int(p1), float(t1))
        states.append(tuple(x))
    return fuel, states, bad_at


def _run(cycle_name, setting, strategy="rule-based"):
    from mhems.cycles import load_cycle
    from mhems.params import load_plant_params
    from mhems.settings import get_setting
    from mhems.simulate import simulate
    from mhems.strategies import make_strategy

    st = get_setting(setting)
    plant = st.plant(load_plant_params())
    cyc = load_cycle(cycle_name)
    tr = simulate(cyc, plant, st.initial_state(plant), make_strategy(strategy, plant).controller())
    return cyc, plant, st, tr


def test_no_override_on_a_feasible_run_and_every_figure_as_the_bare_model():
    import numpy as np

    from mhems.strategies import make_strategy

    cyc, plant, st, tr = _run("nedc", "hybrid-cold")
    fuel, states, bad_at = _bare_loop(cyc, plant, st.initial_state(plant), make_strategy("rule-based", plant).controller())
    assert bad_at == [] and not tr.infeasible.any() and not tr.override.any()
    assert np.sum(tr.signals["fuel_g"]) == pytest.approx(fuel, rel=1e-13)  # two summation orders
    assert [tuple(s) for s in zip(tr.rotor_energy_j, tr.mode_prev, tr.temp_powertrain_c)] == states  # bit for bit
    assert tr.speed_actual_m_s == pytest.approx(cyc.speed_m_s, abs=1e-12)
    d = tr.summary()
    assert d["overrides"] == {"sigma": 0, "engine": 0, "starter": 0, "trace_miss": 0}
    assert d["trace_miss"] == {"seconds": 0.0, "max_speed_deficit_kmh": 0.0, "distance_short_m": 0.0}
    assert d["fuel_valid"] and d["fuel_note"] == "valid"


def test_overridden_steps_keep_a_valid_fuel_and_close_the_energy_balance():
    """Rule-based, hybrid-warm US06: the bare model finds commanded controls infeasible (a dead
    end: it clipped the state); the guard overrides them, and the balance closes."""
    from mhems.strategies import make_strategy

    cyc, plant, st, tr = _run("us06", "hybrid-warm")
    _fuel, _states, bad_at = _bare_loop(cyc, plant, st.initial_state(plant),
                                        make_strategy("rule-based", plant).controller())
    assert bad_at, "the test needs a run whose commands are infeasible somewhere"
    d = tr.summary()
    assert tr.infeasible_steps[0] == bad_at[0] and d["infeasible_steps"] == sum(d["overrides"].values()) > 0
    assert d["fuel_valid"] and d["fuel_note"].startswith("valid, with")
    assert abs(tr.energy_balance()["residual_rel"]) < 1e-12
    assert d["trace_miss"]["seconds"] == 0.0


def test_cli_a_trace_miss_beyond_the_tolerance_exits_1_with_the_figures(tmp_path, capsys):
    # 0 -> 108 km/h in 3 s (10 m/s2 per step, the most a cycle file may ask for), then hold
    kmh = [0, 36, 72, 108] + [108] * 20 + [108 - 9 * i for i in range(1, 13)] + [0, 0]
    path = tmp_path / "sprint.csv"
    path.write_text("time_s,speed_kmh\n" + "".join(f"{i},{v}\n" for i, v in enumerate(kmh)))
    args = ["simulate", "--cycle", str(path), "--powertrain", "conventional", "--start", "warm"]
    assert main([*args, "--json", "--trace", str(tmp_path / "t.csv")]) == 1
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    assert out["overrides"]["trace_miss"] == out["trace_miss"]["seconds"] > 5
    assert out["trace_miss"]["max_speed_deficit_kmh"] > 30 and out["trace_miss"]["distance_short_m"] > 5
    assert not out["fuel_valid"] and cap.err.strip().count("\n") == 0 and "behind the trace" in cap.err
    rows = (tmp_path / "t.csv").read_text().splitlines()
    assert rows[0].endswith(",override") and rows[1].endswith(",4") and rows[-1].endswith(",")
    assert main(args) == 1
    assert "fuel INVALID" in capsys.readouterr().out


def test_simulate_reports_its_progress(tmp_path) -> None:
    """Every PROGRESS_EVERY steps and at the end (a long cycle takes a minute)."""
    from mhems.cycles import parse_cycle_csv
    from mhems.params import load_plant_params
    from mhems.settings import get_setting
    from mhems.simulate import PROGRESS_EVERY, simulate
    from mhems.strategies import make_strategy

    n = 2 * PROGRESS_EVERY + 5
    p = tmp_path / "long.csv"
    p.write_text("time_s,speed_kmh\n" + "".join(f"{i},{(i % 60) * 0.5:g}\n" for i in range(n + 1)))
    setting = get_setting("hybrid-cold")
    plant = setting.plant(load_plant_params())
    seen: list[tuple[int, int]] = []
    simulate(parse_cycle_csv(p), plant, setting.initial_state(plant), make_strategy("rule-based", plant).controller(),
             progress=lambda d, t: seen.append((d, t)))
    assert seen == [(PROGRESS_EVERY, n), (2 * PROGRESS_EVERY, n), (n, n)]
