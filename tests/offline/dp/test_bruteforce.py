"""DP optimum == exhaustive search, on problems where the DP sees no interpolation error.

The grids are built from the problem itself: every rotor energy and temperature reached by
any feasible control sequence from x(0) is a grid point (a non-uniform grid). Every
transition from a reachable state then lands exactly on a grid point, so the DP's
cost-to-go is exact there and its optimum must equal the best of all control sequences,
to round-off. The forward simulation of the DP's policy stays on grid points too and must
reproduce the optimum to round-off.

A second check compares the compiled solver with a slow pure-Python DP (``step`` on
scalars, bilinear interpolation written out) on tiny uniform grids: same cost-to-go, same
control map.

Both are repeated under every comfort constraint (``modes`` of the plant parameters:
switch penalties, minimum engine-on / engine-off times, no mode 1 above a speed, no switch
while accelerating). The exhaustive search applies them only through ``step`` (its
feasibility, its cost and the phi_pre code it returns), so the DP's classes, dwell locks
and successor table are checked against the model itself. Each case is chosen so that the
constraint changes the optimum (asserted).
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from mhems.model import step
from mhems.settings import Setting, get_setting
from mhems_offline.dp.problem import NO_CONTROL, DPGrids, DPProblem
from mhems_offline.dp.solver import solve
from mhems_offline.dp.comfort import with_engage_min, without_comfort

SIGMA = np.array([0.0, 0.5, 1.0])  # 5 hybrid controls: (1,0) (2,0) (2,.5) (2,1) (3,0)


def _controls(powertrain: str) -> list[tuple[int, float]]:
    if powertrain == "conventional":
        return [(3, 0.0)]
    return [(1, 0.0)] + [(2, float(s)) for s in SIGMA] + [(3, 0.0)]


def exhaustive(cycle, plant, x0, controls, warm_model: bool = False):
    """Best total cost over all feasible control sequences, and every state reached.

    Vectorised over the sequences with ``step``; infeasible sequences are dropped as soon
    as one step is infeasible. ``warm_model``: theta held at theta_op (the no-theta DP).
    """
    th_op = plant.thermal.temp_operating_c
    e = np.array([x0[0]])
    pre = np.array([float(x0[1])])
    th = np.array([th_op if warm_model else x0[2]])
    cost = np.zeros(1)
    seqs = np.zeros((1, 0), dtype=np.int64)
    reached_e, reached_t = [e.copy()], [th.copy()]
    nc = len(controls)
    phi_c = np.array([float(m) for m, _ in controls])
    sig_c = np.array([s for _, s in controls])
    for k in range(cycle.n_steps):
        m = e.size
        E, P, T = np.repeat(e, nc), np.repeat(pre, nc), np.repeat(th, nc)
        phi, sig = np.tile(phi_c, m), np.tile(sig_c, m)
        (e1, p1, t1), g, bad, _ = step((E, P, T), (phi, sig),
                                       (cycle.step_speed_m_s[k], cycle.step_accel_m_s2[k]), plant)
        ok = ~bad
        cost = np.repeat(cost, nc)[ok] + g[ok]
        seqs = np.concatenate([np.repeat(seqs, nc, axis=0), np.tile(np.arange(nc), m)[:, None]], axis=1)[ok]
        e, pre, th = e1[ok], p1[ok], (np.full(ok.sum(), th_op) if warm_model else t1[ok])
        reached_e.append(e.copy())
        reached_t.append(th.copy())
    i = int(np.argmin(cost))
    return float(cost[i]), seqs[i], np.unique(np.concatenate(reached_e)), np.unique(np.concatenate(reached_t)), cost.size


def with_modes(params, **modes):
    """``params`` with comfort constraints (fields of ``ModeParams``) replaced."""
    return dataclasses.replace(params, modes=dataclasses.replace(params.modes, **modes))


CASES = [
    # (name, setting, window, with_theta): windows where fuel and flywheel trade off
    ("low energy, cold, launch", Setting("bf-a", "hybrid", 1, 0.05, "ambient"), (11, 14), True),
    ("low energy, cold, launch and cruise", Setting("bf-b", "hybrid", 3, 0.1, "ambient"), (56, 60), True),
    ("hybrid-cold, cruise and braking", get_setting("hybrid-cold"), (21, 26), True),
    # E_r(0) = 2.0 kJ, just above the restart energy (1.82 kJ): mode 1 is allowed only where
    # the step ends above it, so the rule's boundary is inside the search
    ("near the restart energy, braking and standstill", Setting("bf-e", "hybrid", 1, 0.0133, "ambient"),
     (21, 27), True),
    ("low energy, warm", Setting("bf-c", "hybrid", 3, 0.1, "operating"), (56, 61), True),
    ("low energy, cold start, warm model", Setting("bf-d", "hybrid", 3, 0.1, "ambient"), (56, 61), False),
    ("conventional cold", get_setting("conventional-cold"), (11, 16), True),
]


PEN_START = ((0.0, 0.4, 0.4), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
PEN_MIXED = ((0.0, 0.2, 0.3), (0.1, 0.0, 0.05), (0.02, 0.05, 0.0))
COMFORT_CASES = [
    # (name, setting, window, with_theta, modes): each constraint binds (the optimum changes).
    # Mostly warm starts: the temperature then stays at one grid point, and the reachable
    # grids of a cold start with these many feasible sequences would be slow to solve.
    ("per-start penalty, launch, warm", Setting("bf-p", "hybrid", 1, 0.05, "operating"), (11, 16), True,
     dict(switch_penalty_g=PEN_START)),
    ("penalty on every switch, cold", Setting("bf-q", "hybrid", 3, 0.1, "ambient"), (57, 61), True,
     dict(switch_penalty_g=PEN_MIXED)),
    ("engine on >= 3 s, off >= 2 s, cold", Setting("bf-r", "hybrid", 3, 0.1, "ambient"), (58, 62), True,
     dict(engine_on_min_s=3.0, engine_off_min_s=2.0)),
    ("engine on >= 3 s, off >= 2 s, warm", Setting("bf-r2", "hybrid", 3, 0.1, "operating"), (56, 62), True,
     dict(engine_on_min_s=3.0, engine_off_min_s=2.0)),
    ("engine on >= 3 s, off >= 3 s, warm, from engine off", Setting("bf-s", "hybrid", 1, 0.05, "operating"),
     (11, 17), True, dict(engine_on_min_s=3.0, engine_off_min_s=3.0)),
    ("engine on >= 4 s, off >= 2 s, warm", Setting("bf-t", "hybrid", 1, 0.1, "operating"), (56, 62), True,
     dict(engine_on_min_s=4.0, engine_off_min_s=2.0)),
    ("no mode 1 above 12 km/h, braking, warm", Setting("bf-u", "hybrid", 1, 0.05, "operating"), (21, 27), True,
     dict(mode1_speed_max_kmh=12.0)),
    ("no switch above 0.5 m/s2, launch, cold", Setting("bf-v", "hybrid", 2, 0.1, "ambient"), (48, 54), True,
     dict(switch_accel_max_m_s2=0.5)),
    ("everything, warm model", Setting("bf-w", "hybrid", 3, 0.1, "ambient"), (56, 62), False,
     dict(switch_penalty_g=PEN_START, engine_on_min_s=3.0, engine_off_min_s=2.0, mode1_speed_max_kmh=30.0,
          switch_accel_max_m_s2=1.0)),
]


@pytest.fixture(scope="module")
def free(params):
    """The plant parameters without any comfort constraint and without the Fig. 7 rule: the
    cases start with little rotor energy, which the rule (30 kJ by default) would keep in
    engine driving for the whole window (one feasible sequence); the rule's own exactness:
    tests/offline/dp/test_kernel.py and test_solver.py."""
    return with_engage_min(without_comfort(params), 0.0)


@pytest.mark.parametrize("name,setting,window,with_theta", CASES, ids=[c[0] for c in CASES])
def test_dp_equals_exhaustive_search(free, nedc, name, setting, window, with_theta):
    _check_dp_against_exhaustive(free, nedc, setting, window, with_theta)


@pytest.mark.parametrize("name,setting,window,with_theta,modes", COMFORT_CASES + [
    ("the default constraints (params/plant.yaml)", Setting("bf-x", "hybrid", 1, 0.05, "operating"), (11, 17),
     True, None)], ids=[c[0] for c in COMFORT_CASES] + ["the default constraints"])
def test_dp_equals_exhaustive_search_under_comfort_constraints(params, free, nedc, name, setting, window,
                                                                with_theta, modes):
    constrained = params if modes is None else with_modes(free, **modes)
    best = _check_dp_against_exhaustive(constrained, nedc, setting, window, with_theta)
    plant = setting.plant(free)
    best_free = exhaustive(nedc.window(*window), plant, setting.initial_state(plant), _controls("hybrid"),
                           warm_model=not with_theta)[0]
    assert best > best_free + 1e-6  # the constraint binds: the case tests it


def _check_dp_against_exhaustive(params, nedc, setting, window, with_theta) -> float:
    cycle = nedc.window(*window)
    plant = setting.plant(params)
    x0 = setting.initial_state(plant)
    controls = _controls(setting.powertrain)
    best, seq, e_reached, t_reached, n_feasible = exhaustive(cycle, plant, x0, controls,
                                                            warm_model=not with_theta)
    assert n_feasible > 1 or setting.powertrain == "conventional"
    assert best > 0.0  # not the trivial all-flywheel case
    e_axis = e_reached if setting.powertrain == "hybrid" else np.array([0.0, 1.0])
    grids = DPGrids(e_axis, t_reached if with_theta else np.array([20.0, 80.0]), SIGMA)
    prob = DPProblem(cycle, setting, params, grids, with_theta)
    assert prob.controls == tuple(controls)
    res = solve(prob)
    assert res.success, res.message
    np.testing.assert_allclose(res.dp_fuel_g, best, rtol=1e-12, atol=1e-12)
    if with_theta:
        # the policy's forward simulation stays on grid points: it reproduces the optimum
        np.testing.assert_allclose(res.forward_cost_g, best, rtol=1e-12, atol=1e-12)
        assert res.infeasible_steps == []
    return best


def _lin(axis, x):
    """Python reference of the solver's interpolation: (i0, i1, w1), clamped, exact on nodes."""
    if axis.size == 1 or x <= axis[0]:
        return 0, 0, 0.0
    if x >= axis[-1]:
        return axis.size - 1, axis.size - 1, 0.0
    i = int(np.searchsorted(axis, x, side="right") - 1)
    w = (x - axis[i]) / (axis[i + 1] - axis[i])
    if w < 1e-12:
        return i, i, 0.0
    if w > 1 - 1e-12:
        return i + 1, i + 1, 0.0
    return i, i + 1, w


def reference_dp(prob: DPProblem):
    """Slow, obviously-correct DP: python loops over grid states (every phi_pre code, no
    classes) and controls, ``step`` on scalars (its next phi_pre code picks the row of J)."""
    E, T = prob.energy_axis_j, prob.temp_axis_c
    n = prob.n_steps
    codes = list(prob.mode_prev_axis)
    J = np.full((n + 1, E.size, len(codes), T.size), np.inf)
    J[n] = 0.0
    U = np.full((n, E.size, len(codes), T.size), NO_CONTROL, dtype=np.uint8)
    for k in range(n - 1, -1, -1):
        w = (prob.cycle.step_speed_m_s[k], prob.cycle.step_accel_m_s2[k])
        for ie, e in enumerate(E):
            for ip, p in enumerate(codes):
                for it, th in enumerate(T):
                    best, bu = math.inf, NO_CONTROL
                    for j, (m, s) in enumerate(prob.controls):
                        (e1, p1, t1), g, bad, _ = step((e, p, th), (m, s), w, prob.plant)
                        if bad:
                            continue
                        i0, i1, fe = _lin(E, float(e1))
                        j0, j1, ft = _lin(T, float(t1))
                        jn = J[k + 1, :, codes.index(int(p1)), :]
                        val = 0.0
                        for (a, b, wt) in ((i0, j0, (1 - fe) * (1 - ft)), (i0, j1, (1 - fe) * ft),
                                           (i1, j0, fe * (1 - ft)), (i1, j1, fe * ft)):
                            if wt > 0:
                                val += wt * jn[a, b]
                        c = float(g) + val
                        if c < best:
                            best, bu = c, j
                    J[k, ie, ip, it] = best
                    U[k, ie, ip, it] = bu
    return J, U


REFERENCE_MODES = {
    "none": {},
    "dwell and penalties": dict(switch_penalty_g=PEN_MIXED, engine_on_min_s=3.0, engine_off_min_s=2.0),
    "speed and acceleration rules": dict(mode1_speed_max_kmh=20.0, switch_accel_max_m_s2=0.2),
}


# the conventional car has no mode switch: only its case without comfort constraints
@pytest.mark.parametrize("setting,modes", [("hybrid-cold", m) for m in REFERENCE_MODES] + [("conventional-cold", "none")])
def test_solver_matches_python_reference(free, nedc, setting, modes):
    grids = DPGrids.from_steps(50_000.0, 30.0, 0.5, energy_max_j=150_000.0, temp_min_c=20.0, temp_max_c=80.0)  # 4 x 3 states, 5 controls
    prob = DPProblem(nedc.window(20, 24) if modes != "speed and acceleration rules" else nedc.window(54, 58),
                     get_setting(setting), with_modes(free, **REFERENCE_MODES[modes]), grids, True)
    res = solve(prob, simulate_forward=False, keep_cost_to_go=True)
    J, U = reference_dp(prob)
    rows = [res.class_of_code[c] for c in prob.mode_prev_axis]  # each code's row of the solver's classes
    assert np.isfinite(J[0]).any()
    np.testing.assert_allclose(res.cost_to_go[:, :, rows], J, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(res.control_map[:, :, rows], U)


def test_exhaustive_helper_sanity(free, nedc):
    params = free
    """The brute force itself: 5 controls, 3 steps -> at most 125 sequences, best is among them."""
    setting = Setting("bf-c", "hybrid", 1, 0.5, "operating")
    plant = setting.plant(params)
    cyc = nedc.window(11, 14)
    best, seq, *_ , n = exhaustive(cyc, plant, setting.initial_state(plant), _controls("hybrid"))
    assert 1 < n <= 125
    # replay the best sequence with step: same cost
    x = setting.initial_state(plant)
    total = 0.0
    for k, j in enumerate(seq):
        m, s = _controls("hybrid")[j]
        x, g, bad, _ = step(x, (m, s), (cyc.step_speed_m_s[k], cyc.step_accel_m_s2[k]), plant)
        assert not bad
        total += float(g)
    assert total == pytest.approx(best, rel=1e-12)
    assert len(list(itertools.product(range(5), repeat=3))) == 125
