"""SDP and ECMS training (mhems_offline.causal.sdp, .ecms_train, .causal): known answers on toy problems."""

from __future__ import annotations

import numpy as np
import pytest

from mhems.cycles import Cycle, perturb_speed
from mhems.errors import CycleError
from mhems.settings import get_setting
from mhems.strategy_file import load_strategy_file
from mhems_offline.causal.train import evaluate, get_or_train, train_ecms, train_sdp
from mhems_offline.dp.problem import DPGrids, DPProblem
from mhems_offline.causal.sdp import estimate_chain, expectation, solve_sdp
from mhems_offline.dp.solver import solve

COARSE_SDP = {"energy_step_j": 10000.0, "temp_step_k": 20.0, "sigma_step": 0.5, "max_iter": 60}


def constant_cycle(speed_kmh: float, n: int) -> Cycle:
    return Cycle(f"const{speed_kmh:g}", "", np.arange(n + 1, dtype=np.float64), np.full(n + 1, speed_kmh))


def test_chain_of_a_constant_cycle_is_deterministic():
    ch = estimate_chain([constant_cycle(36.0, 50)])
    assert ch.n_bins == 1 and ch.transition.tolist() == [[1.0]]
    assert ch.bin_speed_m_s[0] == pytest.approx(10.0) and ch.bin_accel_m_s2[0] == 0.0
    assert np.all(ch.cell_bin == 0)  # every other demand borrows the only bin


def test_chain_counts_and_rows(nedc):
    ch = estimate_chain([nedc, nedc.window(0, 300)])
    np.testing.assert_allclose(ch.transition.sum(axis=1), 1.0)
    assert ch.counts.sum() == nedc.n_steps + 300
    b = ch.bin_of(nedc.step_speed_m_s, nedc.step_accel_m_s2)
    assert b[0] == ch.bin_of(np.array([0.0]), np.array([0.0]))[0]  # standstill has its own bin
    # the empirical transitions: every step k -> k+1 of NEDC has P > 0
    assert np.all(ch.transition[b[:-1], b[1:]] > 0)


def test_expectation_keeps_inf_where_reachable():
    P = np.array([[0.5, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    J = np.array([[1.0, 2.0], [3.0, np.inf], [5.0, 6.0]])
    out = expectation(P, J)
    np.testing.assert_allclose(out[:, 0], [2.0, 3.0, 5.0])
    assert out[0, 1] == np.inf and out[1, 1] == np.inf and out[2, 1] == 6.0
    # a chance constraint: a dead end reached with probability <= risk is averaged out
    soft = expectation(P, J, risk=0.6)
    assert soft[0, 1] == pytest.approx(2.0) and soft[1, 1] == np.inf and soft[2, 1] == 6.0
    np.testing.assert_allclose(soft[:, 0], out[:, 0])


def test_one_bin_undiscounted_equals_the_stationary_dp(params):
    """N value iterations of a one-bin chain with gamma = 1 are the DP of an N-step constant cycle."""
    n = 12
    cyc = constant_cycle(30.0, n)
    grids = DPGrids.from_steps(10000.0, 20.0, 0.5, energy_max_j=150_000.0, temp_min_c=20.0, temp_max_c=80.0)
    st = get_setting("hybrid-cold")
    res = solve_sdp(estimate_chain([cyc]), st, params, grids, with_theta=True, gamma=1.0, tol_g=0.0, max_iter=n)
    dp = solve(DPProblem(cyc, st, params, grids, True), simulate_forward=False)
    assert res.iterations == n
    # equal to round-off (with the Fig. 7 rule the two sum some classes in another order: 3 of
    # 576 entries differ in the last bit), and infinite at the same states
    np.testing.assert_array_equal(np.isfinite(res.J[0]), np.isfinite(dp.cost_to_go_0))
    np.testing.assert_allclose(res.J[0], dp.cost_to_go_0, rtol=1e-13, atol=0.0)


def test_stage_backup_of_the_fast_kernel_equals_the_reference_bit_for_bit(params, nedc):
    """The SDP's stage backup runs the solver's kernel (``_sweep``): over a chain of NEDC's bins,
    the default comfort constraints and three value iterations, J and the control map equal
    those of the 3.0.0 kernel (``kernel_ref``) bit for bit, so a trained file does not change."""
    from mhems_offline.causal.sdp import StageKernel, chain_problem
    from mhems_offline.dp.problem import NO_CONTROL

    chain = estimate_chain([nedc])
    grids = DPGrids.from_steps(5000.0, 10.0, 0.25, energy_max_j=150_000.0, temp_min_c=20.0, temp_max_c=80.0)
    problem = chain_problem(chain, get_setting("hybrid-cold"), params, grids, True)
    n = chain.n_bins
    out = {}
    for kernel in ("fast", "ref"):
        k = StageKernel(problem, n, kernel=kernel)
        k.v[:] = chain.bin_speed_m_s
        k.a[:] = chain.bin_accel_m_s2
        J = np.zeros((n, *k.shape))
        for _ in range(3):
            Jx = expectation(chain.transition, J)
            J = np.stack([k.backup(i, 0.99 * Jx[i]).copy() for i in range(n)])
        out[kernel] = (J, k.U.copy())
    assert np.isfinite(out["ref"][0]).any() and (out["ref"][1] != NO_CONTROL).any()
    np.testing.assert_array_equal(out["fast"][0], out["ref"][0])
    np.testing.assert_array_equal(out["fast"][1], out["ref"][1])


def test_value_iteration_converges_and_the_file_runs(params, nedc, tmp_path):
    train = [nedc.window(0, 200), nedc.window(200, 400)]
    sf, s = train_sdp(train, "hybrid-cold", options=dict(COARSE_SDP, gamma=0.95, tol_g=1e-3, max_iter=400))
    # converged: by the span (below tol_g) or by a policy that no longer changes
    assert s["converged"] and s["iterations"] < 400
    assert s["span_g"] < 1e-3 if s["converged_by"] == "span" else s["converged_by"] == "policy"
    assert s["states"] == s["bins"] * s["states_per_bin"]
    p = sf.save(tmp_path / "sdp.npz")
    back = load_strategy_file(p, kind="sdp", powertrain="hybrid")
    assert [c["name"] for c in back.metadata["training_cycles"]] == [c.name for c in train]
    assert back.metadata["bins"]["n"] == s["bins"] and back.metadata["options"]["gamma"] == 0.95
    r = evaluate("sdp", "nedc", "hybrid-cold", strategy_file=p, with_dp=False)
    assert r["fuel_g"] > 0 and r["decision_us_p99"] > 0


def test_no_theta_is_the_warm_model(params, nedc):
    sf, s = train_sdp([nedc.window(0, 200)], "hybrid-cold", with_theta=False, options=COARSE_SDP)
    assert not sf.with_theta and sf.arrays["temp_axis_c"].tolist() == [80.0]
    assert sf.arrays["cost_q"].shape[-1] == 1


def test_ecms_factor_from_the_dp_slope(nedc, tmp_path, monkeypatch):
    monkeypatch.setenv("MHEMS_CACHE_DIR", str(tmp_path / "cache"))
    train = [nedc.window(40, 120), nedc.window(150, 230)]
    sf, s = train_ecms(train, "hybrid-warm", options={"kp_grid": [0.0, 1.0], "scale_grid": [1.0],
                                                        "reserve_quantile_grid": [1.0]},
                       grids=DPGrids.from_steps(5000.0, 5.0, 0.25, energy_max_j=150_000.0, temp_min_c=20.0, temp_max_c=80.0))
    lam = sf.arrays["band_lambda_g_per_j"]
    # the value of a joule in the rotor: between 0 and the fuel of a joule at the Willans line's
    # efficiency 0.4, with a cold engine's multiplier of at most ~2
    assert np.all(lam > 0) and np.all(lam < 2 * 1000.0 / (0.4 * 42.6e6))
    assert s["slope_samples"] > 50 and len(s["tuning"]) == 1 + 2
    assert np.all(sf.arrays["reserve_table_j"] >= 0)


@pytest.mark.slow
def test_training_cache(nedc, tmp_path, monkeypatch):
    monkeypatch.setenv("MHEMS_CACHE_DIR", str(tmp_path / "cache"))
    train = [nedc.window(0, 120)]
    p1, s1 = get_or_train("sdp", train, "hybrid-cold", options=COARSE_SDP)
    p2, s2 = get_or_train("sdp", train, "hybrid-cold", options=COARSE_SDP)
    assert p1 == p2 and not s1["cached"] and s2["cached"]
    p3, _ = get_or_train("sdp", train, "hybrid-cold", options=dict(COARSE_SDP, gamma=0.99))
    assert p3 != p1
    p1.write_bytes(p1.read_bytes()[:100])  # a damaged entry is trained again
    p4, s4 = get_or_train("sdp", train, "hybrid-cold", options=COARSE_SDP)
    assert p4 == p1 and not s4["cached"]


def test_perturb_speed(nedc):
    a = perturb_speed(nedc, 0.5, 3)
    assert a.sha256 == perturb_speed(nedc, 0.5, 3).sha256 != perturb_speed(nedc, 0.5, 4).sha256
    assert np.all(a.speed_kmh >= 0) and np.all(a.speed_kmh[nedc.speed_kmh == 0] == 0)
    d = (a.speed_kmh - nedc.speed_kmh)[nedc.speed_kmh > 20] / 3.6
    assert 0.3 < d.std() < 0.7
    assert perturb_speed(nedc, 0.0, 1).sha256 == nedc.sha256
    with pytest.raises(CycleError, match="speed noise"):
        perturb_speed(nedc, -1.0, 0)


def test_value_iteration_too_big_for_memory_is_refused_before_any_allocation(params, monkeypatch):
    """A grid fine enough to need more than the memory limit is a ProblemError naming the
    need, the bins and the states, raised before the kernel's arrays exist."""
    from mhems_offline.errors import ProblemError

    monkeypatch.setenv("MHEMS_DP_MEMORY_LIMIT_BYTES", str(200 * 2**20))
    grids = DPGrids.from_steps(100.0, 0.5, 0.5, energy_max_j=150_000.0, temp_min_c=20.0, temp_max_c=80.0)
    chain = estimate_chain([constant_cycle(30.0, 20), constant_cycle(50.0, 20)])
    with pytest.raises(ProblemError, match=r"value iteration needs about .* GiB \(\d+ bins x \d+ states\)"):
        solve_sdp(chain, get_setting("hybrid-cold"), params, grids, max_iter=1)
