"""The DP on the real problem: never beaten, reproduced by its forward simulation, directions.

Tolerances (docs/DP.md): the forward simulation snaps every state to the nearest grid
point, the DP interpolates the cost-to-go; their difference is a grid error, measured on
NEDC at -0.4 % (default grids) and about -1 % (5 kJ x 5 K x 0.25 grids). The tests allow
1 % at the default grids and 2.5 % at coarse ones.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mhems.cycles import Cycle
from mhems.model import step
from mhems.settings import get_setting
from mhems.strategies.dp_policy import lookahead_decider
from mhems_offline.dp.problem import DPProblem
from mhems_offline.dp.solver import solve


def random_feasible_sequences(cycle, plant, x0, controls, n_seq: int, seed: int = 1) -> np.ndarray:
    """Total cost of ``n_seq`` random control sequences, each step drawn among the feasible controls."""
    rng = np.random.default_rng(seed)
    nc = len(controls)
    phi_c = np.array([float(m) for m, _ in controls])
    sig_c = np.array([s for _, s in controls])
    e = np.full(n_seq, float(x0[0]))
    pre = np.full(n_seq, float(x0[1]))
    th = np.full(n_seq, float(x0[2]))
    cost = np.zeros(n_seq)
    for k in range(cycle.n_steps):
        w = (cycle.step_speed_m_s[k], cycle.step_accel_m_s2[k])
        E, P, T = (np.repeat(q, nc) for q in (e, pre, th))
        (e1, p1, t1), g, bad, _ = step((E, P, T), (np.tile(phi_c, n_seq), np.tile(sig_c, n_seq)), w, plant)
        ok = ~bad.reshape(n_seq, nc)
        assert ok.any(axis=1).all(), "some sequence has no feasible control"
        pick = np.array([rng.choice(np.flatnonzero(r)) for r in ok])
        idx = np.arange(n_seq) * nc + pick
        e, pre, th = e1[idx], p1[idx], t1[idx]
        cost += g[idx]
    return cost


def test_no_random_feasible_sequence_beats_the_dp(params, nedc, default_grids):
    cycle = nedc.window(40, 160)  # launch, 15 and 32 km/h cruises, braking, stop
    setting = get_setting("hybrid-cold")
    res = solve(DPProblem(cycle, setting, params, default_grids, True))
    assert res.success and res.infeasible_steps == []
    costs = random_feasible_sequences(cycle, res.problem.plant, res.problem.initial_state, res.problem.controls, 200)
    print(f"DP forward {res.forward_cost_g:.3f} g (J0 {res.dp_fuel_g:.3f} g); random sequences: "
          f"best {costs.min():.3f} g, median {np.median(costs):.3f} g")
    assert costs.min() >= res.forward_cost_g
    # not against J_0 (res.dp_fuel_g): it interpolates the cost-to-go between grid points and
    # may lie above an actual sequence's cost (with the default Fig. 7 rule it does here: J_0
    # 45.378 g, the DP's forward run and the best random sequence both 45.307 g)


@pytest.fixture(scope="module")
def coarse_nedc(params, nedc, coarse_grids):
    """All NEDC runs at coarse grids: {(setting, with_theta): DPResult}."""
    out = {}
    for pt in ("hybrid", "conventional"):
        cold = solve(DPProblem(nedc, get_setting(f"{pt}-cold"), params, coarse_grids, True))
        out[(f"{pt}-cold", True)] = cold
        out[(f"{pt}-warm", True)] = cold.for_setting(get_setting(f"{pt}-warm"))
    out[("hybrid-cold", False)] = solve(DPProblem(nedc, get_setting("hybrid-cold"), params, coarse_grids, False))
    return out


def test_coarse_forward_reproduces_dp(coarse_nedc):
    for key, r in coarse_nedc.items():
        if not key[1]:
            continue
        gap = (r.forward_cost_g - r.dp_fuel_g) / r.dp_fuel_g
        print(f"{key}: DP {r.dp_fuel_g:.2f} g, forward {r.forward_cost_g:.2f} g, gap {100 * gap:+.3f} %, "
              f"infeasible steps {r.infeasible_steps}")
        assert abs(gap) < 0.025, key
        assert r.infeasible_steps == [] and r.feasible, key  # the lookahead never picks an infeasible control
        assert abs(r.trajectory.energy_balance()["residual_rel"]) < 1e-9


def test_lookahead_picks_a_feasible_control_where_the_nearest_grid_control_is_not(coarse_nedc):
    """At the coarse grids the nearest-grid lookup hits controls that are infeasible at the
    actual (off-grid) state; at each such state the lookahead finds a feasible one."""
    from mhems.model import step

    found = 0
    for key, r in coarse_nedc.items():
        p = r.problem
        near = r.for_setting(p.setting, simulate_forward=False)
        tr = near.run_forward("nearest")
        decide = lookahead_decider(r.policy, p.plant)
        for k in tr.infeasible_steps:
            x = (tr.rotor_energy_j[k], int(tr.mode_prev[k]), tr.temp_powertrain_c[k])
            w = (p.cycle.step_speed_m_s[k], p.cycle.step_accel_m_s2[k])
            # the map's (commanded) control is infeasible here; the trajectory holds the guard's override
            assert step(x, r.policy.lookup(k, *x), w, p.plant)[2]
            m, sg, ok = decide(k, *x)
            assert ok and not step(x, (m, sg), w, p.plant)[2], (key, k)
            found += 1
    print(f"{found} states where the nearest-grid control is infeasible; the lookahead was feasible at each")
    assert found >= 1


def test_directions_coarse(coarse_nedc):
    f = {k[0]: r.fuel_g for k, r in coarse_nedc.items() if k[1]}
    assert f["conventional-cold"] >= f["conventional-warm"]
    assert f["hybrid-cold"] >= f["hybrid-warm"]
    assert f["hybrid-cold"] <= f["conventional-cold"]
    assert f["hybrid-warm"] <= f["conventional-warm"]


def test_without_theta_runs_warm_policy_on_cold_plant(coarse_nedc):
    nt = coarse_nedc[("hybrid-cold", False)]
    wt = coarse_nedc[("hybrid-cold", True)]
    assert not nt.policy.with_theta and nt.policy.control_map.ndim == 3
    assert nt.states_per_stage == nt.problem.energy_axis_j.size * len(nt.problem.mode_prev_axis)
    tr = nt.trajectory
    assert tr.temp_powertrain_c[0] == 20.0 and tr.signals["mu_e"][0] > 1.0  # the real, cold plant
    extra = (nt.fuel_g - wt.fuel_g) / wt.fuel_g
    print(f"without theta on the cold plant: {nt.fuel_g:.2f} g vs {wt.fuel_g:.2f} g ({100 * extra:+.3f} %)")
    assert abs(extra) < 0.03


def test_conventional_is_a_one_point_energy_problem(coarse_nedc):
    r = coarse_nedc[("conventional-cold", True)]
    assert r.controls == 1 and r.states_per_stage == r.problem.temp_axis_c.size
    assert np.all(r.trajectory.mode == 3) and np.all(r.trajectory.rotor_energy_j == 0.0)
    # nothing to choose: the forward simulation is the conventional car's fuel
    assert r.warmup_s is not None


def test_dead_states_are_counted_and_reported(params, default_grids):
    """A step no powertrain can drive (0 -> 150 km/h in one second): +inf, counted, not hidden."""
    speed = np.array([0.0, 0.0, 150.0, 150.0])
    cyc = Cycle("impossible", "", np.arange(4.0), speed)
    res = solve(DPProblem(cyc, get_setting("hybrid-cold"), params, default_grids.with_steps(25_000.0, 20.0, 0.5),
                          True))
    assert not res.success
    assert math.isinf(res.dp_fuel_g)
    # every grid state is dead at stage 1, but those no run can be in (phi_pre 1 with a rotor
    # below the restart energy) are counted apart
    p = res.problem
    per_stage = int(np.sum(p.energy_axis_j < p.plant.engine.restart_energy_j)) * p.temp_axis_c.size
    assert per_stage > 0 and res.unreachable_states >= per_stage
    # (with dwell times, the codes of every lock too; the locked mode-1 codes below the restart
    # energy are unreachable as well)
    per_stage *= sum(1 for c in p.mode_prev_axis if c % 3 == 1)
    assert (res.dead_states_per_stage[1] + res.locked_dead_states_per_stage[1] + per_stage
            == res.states_per_stage)
    assert "no feasible control" in res.message and "first at stage 0" in res.message
    assert res.infeasible_steps  # the forward simulation ran anyway and lists the step
    assert 1 in res.infeasible_steps


def test_a_problem_that_would_not_fit_is_refused_before_solving(params, default_grids, monkeypatch):
    """A 100 000-step cycle at the default grids needs about 15 GiB: with a 4 GiB limit it is
    refused at once, with the estimate in the message."""
    import time

    from mhems_offline.errors import ProblemError

    v = np.tile(np.concatenate([np.linspace(0, 50, 20), np.linspace(50, 0, 20)]), 2500)
    cyc = Cycle("long", "", np.arange(v.size + 1.0), np.concatenate([v, [0.0]]))
    monkeypatch.setenv("MHEMS_DP_MEMORY_LIMIT_BYTES", str(4 * 2**30))
    t = time.perf_counter()
    with pytest.raises(ProblemError, match=r"needs about \d+\.\d+ GiB .* but 4\.00 GiB is available"):
        solve(DPProblem(cyc, get_setting("hybrid-cold"), params, default_grids, True))
    assert time.perf_counter() - t < 2.0
