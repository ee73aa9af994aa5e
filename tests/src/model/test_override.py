"""The plant's guard (mhems.model.override): one known case per override kind, the carried
trace miss, and the tolerance file."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mhems.cycles import Cycle
from mhems.errors import ParameterError
from mhems.model import SIGNALS, State, step
from mhems.model.comfort import dwell_steps
from mhems.model.layout import ESTART, LHV, STARTEFF, packed
from mhems.model.override import (
    KINDS, SIGMA_GRID, GuardedPlant, Override, OverrideLimits, check_trace_miss, load_override_limits,
    relaxed_penalty, relaxed_scalars,
)
from mhems.params import load_plant_params
from mhems.settings import get_setting


@pytest.fixture(scope="module")
def hybrid():
    return get_setting("hybrid-cold").plant(load_plant_params())


def _bare(params, x, u, v, a):
    """The bare model's step (no guard): (x_next, cost, infeasible, signals) as scalars."""
    (e1, c1, t1), cost, bad, sig = step(x, u, (v, a), params)
    return (float(e1), int(c1), float(t1)), float(cost), bool(bad), {k: float(s) for k, s in sig.items()}


def test_the_kinds_and_their_order():
    assert KINDS == ("sigma", "engine", "starter", "trace_miss")
    assert [int(Override[k]) for k in KINDS] == [1, 2, 3, 4] and Override.none == 0
    assert SIGMA_GRID[0] == 0.0 and SIGMA_GRID[-1] == 1.0 and len(SIGMA_GRID) == 21
    assert SIGMA_GRID[1] == pytest.approx(0.05)


def test_a_feasible_command_is_applied_exactly_as_the_bare_model(hybrid):
    g = GuardedPlant(hybrid)
    x = State(60000.0, 2, 50.0)
    r = g.step(x, (2, 0.4), 12.0, 0.3)
    (e1, c1, t1), cost, bad, sig = _bare(hybrid, x, (2, 0.4), 12.0, 0.3)
    assert not bad and not r.infeasible and r.override == Override.none
    assert tuple(r.x_next) == (e1, c1, t1) and r.cost_g == cost  # bit for bit
    assert (r.mode, r.sigma, r.speed_m_s, r.accel_m_s2) == (2, 0.4, 12.0, 0.3)
    assert g.signals[0] == sig["fuel_g"]
    assert g.overrides() == dict.fromkeys(KINDS, 0) and not g.behind


def test_sigma_another_split_in_mode_2_the_cheapest_feasible(hybrid):
    """Mode 2 with sigma 1 (all spare torque) on a nearly full rotor overfills it; a smaller sigma fits."""
    e_max = hybrid.flywheel.energy_max_j
    x = State(e_max - 15000.0, 2, 80.0)
    v, a = 15.0, 0.2
    assert _bare(hybrid, x, (2, 1.0), v, a)[2], "the test needs sigma 1 to be infeasible here"
    g = GuardedPlant(hybrid)
    r = g.step(x, (2, 1.0), v, a)
    assert r.infeasible and r.override == Override.sigma and r.mode == 2
    # brute force over the documented sigma grid
    feas = [(s, _bare(hybrid, x, (2, s), v, a)) for s in SIGMA_GRID]
    best = min((res[1], s) for s, res in feas if not res[2])
    assert r.sigma == best[1] and r.cost_g == best[0]
    assert r.x_next.rotor_energy_j <= e_max
    assert g.overrides()["sigma"] == 1


def test_engine_mode_1_on_an_empty_rotor_while_accelerating(hybrid):
    """Engine on (phi_pre 3, no lock), rotor empty, the EMS asks for flywheel driving: engine
    driving is feasible and is what the plant does, at the bare model's cost of (3, 0)."""
    x = State(0.0, 3, 40.0)
    v, a = 8.0, 0.8
    assert _bare(hybrid, x, (1, 0.0), v, a)[2]
    g = GuardedPlant(hybrid)
    r = g.step(x, (1, 0.0), v, a)
    (e1, c1, t1), cost, bad, sig = _bare(hybrid, x, (3, 0.0), v, a)
    assert not bad
    assert r.infeasible and r.override == Override.engine and (r.mode, r.sigma) == (3, 0.0)
    assert tuple(r.x_next) == (e1, c1, t1) and r.cost_g == cost
    assert g.signals[0] == sig["fuel_g"] and g.overrides()["engine"] == 1


def test_starter_engine_off_lock_and_an_empty_rotor(hybrid):
    """Engine just stopped (mode 1 with its engine-off lock), the rotor cannot drive the car:
    neither mode 1 nor an engine start from the rotor is feasible. The starter starts the
    engine, paid in fuel, and the comfort lock is broken for this step only."""
    n_off = dwell_steps(hybrid.modes.engine_off_min_s, hybrid.simulation.time_step_s)
    n_on = dwell_steps(hybrid.modes.engine_on_min_s, hybrid.simulation.time_step_s)
    assert n_off > 1 and n_on > 1, "the test needs the default minimum dwell times"
    locked_off = 1 + 3 * (n_off - 1)
    x = State(500.0, locked_off, 40.0)
    v, a = 8.0, 0.8
    for u in ((1, 0.0), (2, 0.5), (3, 0.0)):
        assert _bare(hybrid, x, u, v, a)[2]
    g = GuardedPlant(hybrid)
    r = g.step(x, (1, 0.0), v, a)
    assert r.infeasible and r.override == Override.starter and (r.mode, r.sigma) == (3, 0.0)
    assert r.x_next.mode_prev == 3 + 3 * (n_on - 1)  # the start begins the minimum engine-on time
    # its fuel = engine driving from a running engine + the start work by the starter, x mu_e
    P = packed(hybrid).scalars
    fuel_start = g.signals[0]
    running = _bare(hybrid, State(500.0, 3, 40.0), (3, 0.0), v, a)[3]
    extra_g = running["mu_e"] * P[ESTART] / P[STARTEFF] / P[LHV] * 1000.0
    assert fuel_start - running["fuel_g"] == pytest.approx(extra_g, rel=1e-9)
    assert g.signals[SIGNALS.index("p_start_w")] == pytest.approx(P[ESTART] / hybrid.simulation.time_step_s)
    assert r.x_next.rotor_energy_j <= 500.0  # the rotor did not pay the start
    assert g.overrides()["starter"] == 1


def test_relaxed_copies_leave_the_originals_alone(hybrid):
    pk = packed(hybrid)
    R = relaxed_scalars(pk.scalars)
    assert R is not pk.scalars and not R.flags.writeable
    assert np.sum(R != pk.scalars) >= 3
    pen = np.array([[0.0, np.inf], [1.0, 0.5]])
    assert relaxed_penalty(pen).tolist() == [[0.0, 0.0], [1.0, 0.5]] and np.isinf(pen[0, 1])


def _sprint() -> Cycle:
    """0 -> 200 km/h in 1 s, then down to a stop: no car follows that."""
    kmh = np.array([0.0, 200.0, 200.0, 180.0, 160.0, 140.0, 120.0, 100.0, 80.0, 60.0, 40.0, 20.0, 0.0, 0.0])
    return Cycle("sprint", "", np.arange(kmh.size, dtype=float), kmh)


@pytest.mark.parametrize("setting", ["conventional-warm", "hybrid-cold"])
def test_trace_miss_full_power_falls_behind_and_the_shortfall_is_carried(setting):
    from mhems.simulate import simulate
    from mhems.strategies import make_strategy

    st = get_setting(setting)
    plant = st.plant(load_plant_params())
    cyc = _sprint()
    tr = simulate(cyc, plant, st.initial_state(plant), make_strategy("rule-based", plant).controller())
    v_trace = cyc.speed_m_s
    over, va = tr.override, tr.speed_actual_m_s
    assert over[0] == Override.trace_miss and tr.infeasible[0]
    assert 0.0 < va[1] < 15.0  # a car, not a rocket: well below the 55.6 m/s asked for
    miss = np.flatnonzero(over == Override.trace_miss)
    assert miss.size >= 2 and np.all(np.diff(miss) == 1)  # behind from step 0 until it catches up
    caught = miss[-1] + 1
    assert va[caught + 1:] == pytest.approx(v_trace[caught + 1:], abs=1e-12)  # back on the trace
    # the carried demand: each step's applied acceleration aims from the actual speed at the
    # trace's next sample, and a miss applies less than that (full power)
    for k in range(1, caught + 1):  # the misses, then the step that catches up
        aim = (v_trace[k + 1] - va[k]) / 1.0
        got = va[k + 1] - va[k]
        assert got < aim if over[k] == Override.trace_miss else got == pytest.approx(aim)
    d = tr.summary()
    deficit = np.max(v_trace - va) * 3.6
    assert d["trace_miss"]["seconds"] == float(miss.size)
    assert d["trace_miss"]["max_speed_deficit_kmh"] == pytest.approx(deficit, abs=1e-3) and deficit > 150.0
    short = np.sum(cyc.step_speed_m_s - 0.5 * (va[:-1] + va[1:]))
    assert d["trace_miss"]["distance_short_m"] == pytest.approx(short, rel=1e-6) and short > 50.0
    assert d["overrides"]["trace_miss"] == miss.size == d["infeasible_steps"]
    assert not d["fuel_valid"] and "behind the trace" in d["fuel_note"]
    bal = tr.energy_balance()
    assert abs(bal["residual_rel"]) < 1e-12  # the applied (reduced) demand closes the balance


def test_behind_the_trace_the_demand_aims_at_its_next_sample(hybrid):
    g = GuardedPlant(hybrid)
    assert g.demand(10.0, 2.0) == (10.0, 2.0, 9.0)  # on the trace: the reference itself
    g._v_behind = 5.0  # as after a trace miss
    v, a, vs = g.demand(10.0, 2.0)  # trace 9 -> 11 m/s
    assert (v, a, vs) == (8.0, 6.0, 5.0)
    g._v_behind = 9.0
    assert g.demand(10.0, 2.0) == (10.0, 2.0, 9.0)  # caught up


def test_default_tolerance_and_bad_files(tmp_path):
    lim = load_override_limits()
    assert lim.behind_max_s > 0 and lim.distance_short_max_m > 0
    ok = {"seconds": lim.behind_max_s, "max_speed_deficit_kmh": 3.0, "distance_short_m": lim.distance_short_max_m}
    assert check_trace_miss(ok) is None
    assert "behind the trace" in check_trace_miss({**ok, "seconds": lim.behind_max_s + 1})
    assert "m short" in check_trace_miss({**ok, "distance_short_m": lim.distance_short_max_m + 1})
    assert check_trace_miss({**ok, "seconds": 1e6}, OverrideLimits(math.inf, math.inf)) is None
    bad = tmp_path / "o.yaml"
    bad.write_text("trace_miss: {behind_max_s: 5.0, distance_short_max_m: -1.0}\n")
    with pytest.raises(ParameterError, match=r"o\.yaml: trace_miss\.distance_short_max_m: must be >= 0"):
        load_override_limits(bad)
    bad.write_text("trace_miss: {behind_max_s: 5.0, distance_short_m: 1.0}\n")
    with pytest.raises(ParameterError, match=r"trace_miss\.distance_short_m: unknown key"):
        load_override_limits(bad)


def test_the_tolerance_is_not_a_plant_parameter():
    """params/overrides.yaml does not enter PlantParams.sha256 (policy files carry it)."""
    from mhems.params import DEFAULT_PLANT_FILE

    assert "overrides" not in DEFAULT_PLANT_FILE.read_text()
    assert not hasattr(load_plant_params(), "overrides")
