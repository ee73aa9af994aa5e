"""The equivalence factor of the adaptive ECMS from the DP (``mhems.strategies.ecms``).

The value of a joule in the rotor is the slope of the DP's cost-to-go: along the optimal
trajectory, J_{k+1}(E_r + dE) - J_{k+1}(E_r) = -s dE, s [g/J] the fuel the stored energy
saves later (Pontryagin's co-state, which is what an ECMS's equivalence factor
approximates). ``fit_ecms`` reads that slope from the stored cost-to-go of the DP policy of
each training cycle (``cache.get_or_solve``: the same DP, same grids) at the states of the
policy's own forward simulation, and takes the median per temperature band (robust
against the steps where the slope is dominated by a bound, e.g. a full or an empty rotor).

The feedback gain ``kp`` and a common scale of s are then chosen on the TRAINING cycles only
(a small grid, the mean gap to the DP over the training cycles, any infeasible step
disqualifies): the "tuned equivalence factor" of the literature, never tuned on the cycle
it is evaluated on.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import numpy as np

from mhems.cycles import Cycle
from mhems.model.interp import Q_INF
from mhems.params import load_plant_params
from mhems.policy import load_policy
from mhems.settings import Setting
from mhems.simulate import simulate
from mhems.strategies import make_strategy
from mhems.strategy_file import StrategyFile, make_metadata
from mhems_offline.dp.cache import get_or_solve
from mhems_offline.causal.cycle_files import cycle_source
from mhems_offline.dp.problem import DPGrids

#: Half-width of the finite-difference stencil of dJ/dE_r, in grid points (2: +-1 kJ at 500 J).
STENCIL = 2


def slopes_along(policy, tr) -> tuple[np.ndarray, np.ndarray]:
    """(-dJ_{k+1}/dE_r at x(k+1), theta_p(k+1)) for every step with a finite slope."""
    ctg = policy.cost_to_go
    E = policy.energy_axis_j
    T = policy.temp_axis_c
    cls = {int(p): int(c) for p, c in zip(policy.mode_prev_axis, policy.mode_prev_class)}
    out_s, out_t = [], []
    nE = E.size
    for k in range(policy.n_steps):
        e, code, th = float(tr.rotor_energy_j[k + 1]), int(tr.mode_prev[k + 1]), float(tr.temp_powertrain_c[k + 1])
        c = cls.get(code)
        if c is None:
            continue
        q = ctg.q[k][:, c, :].astype(np.float64)
        J = ctg.offset_g[k] + ctg.scale_g[k] * q
        J[q == Q_INF] = np.inf
        if policy.with_theta and T.size > 1:
            it = int(np.clip(np.searchsorted(T, th) - 1, 0, T.size - 2))
            f = float(np.clip((th - T[it]) / (T[it + 1] - T[it]), 0.0, 1.0))
            col = (1 - f) * J[:, it] + f * J[:, it + 1] if 0 < f < 1 else J[:, it if f == 0 else it + 1]
        else:
            col = J[:, 0]
        i = int(np.clip(np.searchsorted(E, e) - 1, 0, nE - 2))
        lo, hi = max(i - STENCIL + 1, 0), min(i + STENCIL, nE - 1)
        if np.isfinite(col[lo]) and np.isfinite(col[hi]) and hi > lo:
            out_s.append(-(col[hi] - col[lo]) / (E[hi] - E[lo]))
            out_t.append(th)
    return np.array(out_s), np.array(out_t)


def fit_ecms(cycles: Sequence[Cycle], setting: Setting, params_path=None, *, with_theta: bool = True,
             options: dict[str, Any], grids: DPGrids | None = None,
             progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """The equivalence factor per band, kp and E_target from the DP of ``cycles`` (module docstring).

    Returns
    -------
    dict
        ``band_lambda_g_per_j`` (after the tuned scale), ``kp``, ``lambda_scale``,
        ``e_target_j``, ``slope_samples``, ``dp_fuel_g`` per training cycle, ``tuning`` (the grid).
    """
    from mhems.strategies.ecms import EcmsStrategy

    params = load_plant_params(params_path)
    plant = setting.plant(params)
    x0 = setting.initial_state(plant)
    edges = np.asarray(options["band_edges_c"] if with_theta else [], dtype=np.float64)
    slopes, temps, energies, dp_fuel = [], [], [], {}
    for i, c in enumerate(cycles):
        path, summ = get_or_solve(cycle_source(c), setting.name, params_path, with_theta, grids=grids)
        pol = load_policy(path, c.sha256, plant.sha256, cycle_name=c.name, expect_powertrain=plant.powertrain)
        tr = simulate(c, plant, x0, make_strategy("dp-policy", plant, policy=pol).controller())
        s, t = slopes_along(pol, tr)
        slopes.append(s)
        temps.append(t)
        energies.append(tr.rotor_energy_j)
        dp_fuel[c.name] = tr.fuel_g
        if progress is not None:
            progress(i + 1, len(cycles))
    s_all = np.concatenate(slopes)
    t_all = np.concatenate(temps)
    if s_all.size == 0:
        raise ValueError("no finite cost-to-go slope along the DP trajectories of the training cycles")
    band = np.searchsorted(edges, t_all, "right") if with_theta else np.zeros(s_all.size, dtype=np.int64)
    med_all = float(np.median(s_all))
    lam = []
    n_per = []
    for b in range(edges.size + 1):
        sel = s_all[band == b]
        n_per.append(int(sel.size))
        lam.append(float(np.median(sel)) if sel.size >= 20 else med_all)
    lam = [max(x, 0.0) for x in lam]
    e_target = float(np.mean(np.concatenate(energies)))
    from mhems.strategies.causal import reserve_table
    from mhems_offline.causal.sdp import ACCEL_EDGES_M_S2, SPEED_EDGES_M_S

    def table(q: float):
        return reserve_table(cycles, plant, SPEED_EDGES_M_S, ACCEL_EDGES_M_S2, float(options["drive_efficiency"]), q)

    quantile = float(options["reserve_quantile"])
    r_edges, r_aedges, r_table = table(quantile)
    kp, scale, reserve, tuning = 1.0, 1.0, float(options.get("reserve_power_w", 0.0)), []
    if options.get("tune", True):
        sig = np.round(np.arange(0.0, 1.0 + 1e-9, float(options["sigma_step"])), 12)
        controls = [(1, 0.0), *((2, float(x)) for x in sig), (3, 0.0)]
        arrays = {"band_edges_c": edges, "band_lambda_g_per_j": np.array(lam), "reserve_speed_edges_m_s": r_edges,
                  "reserve_accel_edges_m_s2": r_aedges, "reserve_table_j": r_table,
                  "control_mode": np.array([m for m, _ in controls], dtype=np.uint8),
                  "control_sigma": np.array([x for _, x in controls], dtype=np.float64)}
        md = make_metadata("ecms", powertrain=plant.powertrain, params_sha256=plant.sha256, with_theta=with_theta,
                           training_cycles=[], setting=setting.name, options=options,
                           **{"lambda": {"kp": 0.0, "e_target_j": e_target}})
        sf = StrategyFile(md, arrays, where="ecms tuning")

        def trial(kp_: float, sc: float, q: float) -> tuple[bool, float]:
            sf.arrays["reserve_table_j"] = table(q)[2]
            strat = EcmsStrategy(sf, plant, kp=kp_, lambda_scale=sc)
            gaps, infeas = [], 0
            for c in cycles:
                tr = simulate(c, plant, x0, strat.controller())
                infeas += int(tr.infeasible.sum())
                gaps.append(100.0 * (tr.fuel_g / dp_fuel[c.name] - 1.0))
            row = {"kp": kp_, "lambda_scale": sc, "reserve_quantile": q, "mean_gap_pct": round(float(np.mean(gaps)), 3),
                   "infeasible_steps": infeas}
            tuning.append(row)
            return infeas > 0, row["mean_gap_pct"]

        # coordinate search: the quantile of the engine-stop reserve at the untuned factor (an
        # infeasible step on a training cycle disqualifies), then kp x scale at that reserve
        best = min((trial(1.0, 1.0, float(q)), float(q)) for q in options["reserve_quantile_grid"])
        quantile = best[1]
        best = min((trial(float(k), float(sc), quantile), float(k), float(sc))
                   for k in options["kp_grid"] for sc in options["scale_grid"])
        kp, scale = best[1], best[2]
        r_edges, r_aedges, r_table = table(quantile)
    return {"band_lambda_g_per_j": [x * scale for x in lam], "band_lambda_untuned_g_per_j": lam,
            "band_samples": n_per, "kp": kp, "lambda_scale": scale, "reserve_power_w": reserve, "reserve_quantile": quantile, "reserve_speed_edges_m_s": r_edges,
            "reserve_accel_edges_m_s2": r_aedges, "reserve_table_j": r_table, "e_target_j": round(e_target, 1),
            "slope_samples": int(s_all.size), "slope_median_g_per_j": med_all,
            "dp_fuel_g": {k: round(v, 4) for k, v in dp_fuel.items()}, "tuning": tuning}
