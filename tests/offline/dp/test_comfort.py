"""Comfort constraints hold along whole forward simulations: the DP policy's (lookahead at
off-grid states) and the causal rule-based strategy's, with the default constraints and
with every rule switched on."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mhems.model.comfort import dwell_steps, lock_of, mode_of
from mhems.policy import load_policy
from mhems.simulate import simulate
from mhems.settings import get_setting
from mhems.strategies import make_strategy
from mhems.strategies.dp_policy import lookahead_decider
from mhems.strategies.rule_based import RuleBased
from mhems_offline.dp.problem import DPProblem
from mhems_offline.dp.solver import solve


def with_modes(params, **modes):
    return dataclasses.replace(params, modes=dataclasses.replace(params.modes, **modes))

STRICT = dict(switch_penalty_g=((0.0, 0.5, 0.5), (0.0, 0.0, 0.05), (0.0, 0.05, 0.0)), engine_on_min_s=4.0,
              engine_off_min_s=3.0, mode1_speed_max_kmh=90.0, switch_accel_max_m_s2=0.8)


def violations(tr, plant) -> list[tuple[int, str]]:
    """(step, what) for every step of ``tr`` that breaks a comfort constraint of ``plant``
    (written out here, independent of the model)."""
    md, dt = plant.modes, plant.simulation.time_step_s
    n_on, n_off = dwell_steps(md.engine_on_min_s, dt), dwell_steps(md.engine_off_min_s, dt)
    v, a = tr.cycle.step_speed_m_s, tr.cycle.step_accel_m_s2
    mode = np.asarray(tr.mode)
    pre = np.array([mode_of(c) for c in tr.mode_prev[:-1]])
    out = []
    v1 = np.inf if md.mode1_speed_max_kmh is None else md.mode1_speed_max_kmh / 3.6
    amax = np.inf if md.switch_accel_max_m_s2 is None else md.switch_accel_max_m_s2
    out += [(k, f"mode 1 at {v[k] * 3.6:.1f} km/h") for k in np.flatnonzero((mode == 1) & (v > v1))]
    out += [(k, f"switch at {a[k]:.2f} m/s2") for k in np.flatnonzero((mode != pre) & (a > amax))]
    out += [(k, f"forbidden switch {pre[k]} -> {mode[k]}") for k in range(mode.size)
            if md.switch_penalty_g[pre[k] - 1][mode[k] - 1] == np.inf]
    # dwell: every complete engine-on / engine-off interval lasts at least n_on / n_off steps
    on = mode != 1
    edges = np.flatnonzero(on[1:] != on[:-1]) + 1  # first step of each new interval
    if on[0] != (pre[0] != 1):
        edges = np.r_[0, edges]
    for b, e in zip(edges[:-1], edges[1:]):
        need = n_on if on[b] else n_off
        if e - b < need:
            out.append((int(e), f"steps {b}..{e - 1}: engine {'on' if on[b] else 'off'} for {e - b} steps < {need}"))
    # the state's lock is what the model's rule gives
    for k in range(mode.size):
        if lock_of(tr.mode_prev[k]) > 0 and (mode[k] != 1) != (pre[k] != 1):
            out.append((k, f"engine {'start' if pre[k] == 1 else 'stop'} with a dwell lock"))
    return [(int(k), w) for k, w in out]


@pytest.mark.slow
def test_reference_problem_default_grids(params, nedc, default_grids, tmp_path):
    """Hybrid NEDC at the default grids (the benchmark problem), solved once for all of it: the
    default constraints hold along the DP policy's run (no violation, no infeasible step, at
    most 25 engine starts: 13 stops); the gap, the directions between the settings, and the
    saved file. (It was two tests, here and in test_solver.py, each solving the same problem.)"""
    cold = solve(DPProblem(nedc, get_setting("hybrid-cold"), params, default_grids, True))
    tr = cold.trajectory
    assert cold.feasible and tr.infeasible_steps == []
    assert violations(tr, cold.problem.plant) == []
    d = tr.drivability()
    assert d["engine_starts"] <= 25, d
    print(f"\nNEDC hybrid-cold, default constraints: {cold.fuel_g:.2f} g, {d}")
    warm = cold.for_setting(get_setting("hybrid-warm"))
    conv_cold = solve(DPProblem(nedc, get_setting("conventional-cold"), params, default_grids, True))
    conv_warm = conv_cold.for_setting(get_setting("conventional-warm"))
    for r in (cold, warm, conv_cold, conv_warm):
        gap = (r.forward_cost_g - r.dp_fuel_g) / r.dp_fuel_g
        print(f"{r.problem.setting.name}: DP {r.dp_fuel_g:.3f} g, forward {r.fuel_g:.3f} g ({100 * gap:+.3f} %), "
              f"solve {r.solve_s:.2f} s, infeasible steps {r.infeasible_steps}")
        assert abs(gap) < 0.01
    assert cold.fuel_g >= warm.fuel_g and conv_cold.fuel_g >= conv_warm.fuel_g
    assert cold.fuel_g <= conv_cold.fuel_g and warm.fuel_g <= conv_warm.fuel_g
    assert cold.dead_states_per_stage.sum() == 0
    # the saved file: compact, and its lookup controller reproduces the in-memory run
    path = cold.policy.save(tmp_path / "nedc-hybrid-cold.npz")
    size = path.stat().st_size
    print(f"policy file {size} bytes for a map of {cold.policy.control_map.nbytes} bytes")
    assert size < 5e6 * len(cold.problem.mode_prev_classes)  # 4.2 MB per phi_pre class at the default grids
    pol = load_policy(path, nedc.sha256, cold.problem.plant.sha256, cycle_name="nedc")
    assert pol.metadata["dp_fuel_g"] == pytest.approx(cold.dp_fuel_g)
    assert pol.metadata["summary"]["fuel_g"] == pytest.approx(cold.fuel_g, abs=1e-4)
    run = make_strategy("dp-policy", cold.problem.plant, policy=pol)
    tr = simulate(nedc, cold.problem.plant, cold.problem.initial_state, run.controller())
    assert tr.fuel_g == cold.fuel_g
    assert tr.infeasible_steps == []


@pytest.mark.slow
@pytest.mark.parametrize("setting", ["hybrid-cold", "hybrid-warm"])
def test_every_rule_holds_along_nedc(params, nedc, coarse_grids, setting):
    """All rules on at once (penalties, dwell on 4 s / off 3 s, no mode 1 above 90 km/h, no
    switch above 0.8 m/s2): the DP's forward simulation never breaks one; the causal
    rule-based strategy only where no control at all is feasible (it cannot see a launch
    coming: at standstill in mode 1 with too little rotor energy, the acceleration rule then
    forbids the engine start), and those steps are reported infeasible."""
    p = with_modes(params, **STRICT)
    res = solve(DPProblem(nedc, get_setting(setting), p, coarse_grids, True))
    plant = res.problem.plant
    tr = res.trajectory
    assert res.feasible
    assert violations(tr, plant) == []
    d = tr.drivability()
    assert d["min_engine_on_s"] >= 4.0 and d["min_engine_off_s"] >= 3.0
    assert (np.asarray(tr.mode_prev) > 3).any()  # the dwell locks were in the state
    rb = simulate(nedc, plant, get_setting(setting).initial_state(plant), RuleBased(plant))
    bad = violations(rb, plant)
    assert {k for k, _ in bad} <= set(rb.infeasible_steps), [b for b in bad if b[0] not in rb.infeasible_steps]
    assert len(rb.infeasible_steps) < 0.02 * nedc.n_steps
    # without the acceleration rule the rule-based strategy keeps every rule and stays feasible
    gentle = with_modes(plant, switch_accel_max_m_s2=float("inf"))
    rb = simulate(nedc, gentle, get_setting(setting).initial_state(gentle), RuleBased(gentle))
    assert violations(rb, gentle) == [] and rb.infeasible_steps == []


def test_checker_sees_violations(params, nedc):
    """The checker itself: a run without constraints breaks the strict ones."""
    plant = get_setting("hybrid-cold").plant(params)
    tr = simulate(nedc, plant, get_setting("hybrid-cold").initial_state(plant), RuleBased(plant))
    strict = with_modes(plant, **STRICT)
    bad = [w for _, w in violations(tr, strict)]
    assert any("mode 1 at" in b for b in bad) and any("engine" in b for b in bad)


def test_scalar_loop_of_the_plant_node_reproduces_simulate(params, nedc, coarse_grids):
    """What the ROS plant and EMS nodes do per step, without ROS: ``step_one`` on scalars, the
    next state's code from ``comfort.next_code``, the EMS's lookahead on the code it is sent,
    and the plant's ``DrivabilityCounter``: the same run as ``simulate``, to the bit."""
    from mhems.drivability import DrivabilityCounter
    from mhems.model.comfort import next_code
    from mhems.model.layout import NSIG
    from mhems.model.plant import kernel_args, step_one

    res = solve(DPProblem(nedc, get_setting("hybrid-cold"), params, coarse_grids, True))
    plant = res.problem.plant
    decide = lookahead_decider(res.policy, plant)
    args = kernel_args(plant)
    sig = np.empty(NSIG)
    x = res.problem.initial_state
    counter = DrivabilityCounter(x.mode_prev, plant.simulation.time_step_s)
    fuel = 0.0
    tr = res.trajectory
    for k in range(nedc.n_steps):
        m, s, ok = decide(k, x[0], x[1], x[2])
        assert ok and x[1] == tr.mode_prev[k]
        v, a = nedc.step_speed_m_s[k], nedc.step_accel_m_s2[k]
        e1, t1, _c, bad = step_one(float(x[0]), float(x[1]), float(x[2]), float(m), float(s), v, a, *args, sig)
        assert not bad
        x = (e1, int(next_code(float(x[1]), float(m), args[0])), t1)
        counter.update(m, v)
        fuel += sig[0]
    assert fuel == pytest.approx(res.fuel_g, rel=1e-12)
    d = counter.summary(nedc.distance_km)
    assert d == tr.drivability()
    assert counter.summary()["engine_starts_per_km"] == pytest.approx(d["engine_starts_per_km"], rel=1e-3)


def test_warm_model_policy_keeps_out_of_engine_off_dead_ends(params, default_grids):
    """The warm model's policy on the cold plant (JC08): at step 63 its cost-to-go (warm CVT)
    sees a stop the cold rotor cannot hold for the 3 s engine-off time; the lookahead follows
    the lock with the real plant and does not stop there, so no step is infeasible."""
    from mhems.cycles import load_cycle

    res = solve(DPProblem(load_cycle("jc08"), get_setting("hybrid-cold"), params, default_grids, False))
    assert res.feasible, res.infeasible_steps
    assert violations(res.trajectory, res.problem.plant) == []
