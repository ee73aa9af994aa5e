"""What a known horizon of the drive is worth: the SDP with a perfect preview of H steps.

A study, not a causal strategy: at step k the controller reads the cycle's demand of steps
k..k+H (a route preview, as navigation or V2X data would give), solves the deterministic DP
over that window on the SDP's own grids with the solver's stage kernel
(``sdp.StageKernel``), closes it with the SDP's stationary cost-to-go of the window's last
bin as the terminal value, and applies the first decision (receding horizon):

    J_{H+1} = gamma Jexp_{b(k+H)},   J_i = min_u g(x, u, v_{k+i}, a_{k+i}) + gamma J_{i+1}  (i = H..1),

then the SDP's one-step lookahead at the actual state on gamma J_1
(``SdpStrategy.choose``), whose check of the engine-off lock now follows the previewed
demand. H = 0 is the SDP itself, command for command; the causal stop reserve applies only
while the preview is shorter than the lock. As H grows the decision approaches the DP's (on
the SDP's coarser grids), so the curve of gap against H measures how much of the SDP's
distance to the DP is the information it lacks (docs/CAUSAL.md sec. 8).
"""

from __future__ import annotations

import time
from typing import Any, Sequence

import numpy as np

from mhems.cycles import load_cycle
from mhems.errors import ParameterError
from mhems.model.comfort import dwell_steps
from mhems.params import load_plant_params
from mhems.settings import get_setting
from mhems.simulate import simulate
from mhems.strategies import make_strategy
from mhems_offline.cache import get_or_solve
from mhems_offline.problem import DPGrids, DPProblem
from mhems_offline.sdp import StageKernel, quantise


class PreviewController:
    """``controller(k, state, v, a)`` of the SDP file ``strategy`` with ``horizon_steps`` of
    preview of ``cycle`` (module docstring)."""

    def __init__(self, strategy, cycle, setting, plant, horizon_steps: int):
        if horizon_steps < 0:
            raise ParameterError(f"preview horizon must be >= 0 steps, got {horizon_steps!r}")
        sf = strategy.file
        self.sdp, self.cycle, self.h = strategy, cycle, int(horizon_steps)
        self.gamma = float(sf.metadata["options"]["gamma"])
        self.lock = dwell_steps(plant.modes.engine_off_min_s, plant.simulation.time_step_s)
        a = sf.arrays
        sig = [float(s) for m, s in zip(a["control_mode"], a["control_sigma"]) if int(m) == 2]
        grids = DPGrids(a["energy_axis_j"], a["temp_axis_c"], np.array(sig or [0.0]), f"strategy file {sf.where}")
        # the problem gives the kernel its grids, classes and controls; the stage inputs are set per step
        problem = DPProblem(cycle.window(0, 1), setting, plant, grids, bool(sf.with_theta))
        want = [(int(m), float(s)) for m, s in zip(a["control_mode"], a["control_sigma"])]
        if [(int(m), float(s)) for m, s in problem.controls] != want:
            raise ParameterError(f"{sf.where}: its controls {want} are not those of its grids {problem.controls}")
        self.kernel = StageKernel(problem, self.h + 1)
        if self.kernel.shape != a["cost_q"].shape[1:]:
            raise ParameterError(f"{sf.where}: cost-to-go shape {a['cost_q'].shape[1:]} does not fit the plant's "
                                 f"states {self.kernel.shape}")
        self.kernel.load()
        self._v = cycle.step_speed_m_s
        self._a = cycle.step_accel_m_s2
        self._terminal: dict[int, np.ndarray] = {}  # gamma Jexp per bin, dequantised once

    def __call__(self, k: int, state, v: float, a: float):
        h = min(self.h, self.cycle.n_steps - 1 - k)
        if h <= 0:
            c = self.sdp.command(k, state, v, a)
            return c.mode, c.sigma
        kern = self.kernel
        kern.v[:h + 1] = self._v[k:k + h + 1]
        kern.a[:h + 1] = self._a[k:k + h + 1]
        b = self.sdp.bin_of(float(kern.v[h]), float(kern.a[h]))
        J = self._terminal.get(b)
        if J is None:
            J = self._terminal[b] = self.sdp.cost_to_go(b)  # backup() copies it: never modified
        for i in range(h, 0, -1):
            J = self.gamma * kern.backup(i, J)
        q, off, scale = quantise(J)
        c = self.sdp.choose(state, kern.v[:h + 1], kern.a[:h + 1], q, off, scale, h + 1 < self.lock)
        return c.mode, c.sigma


def evaluate_preview(strategy_file, cycle_name: str, setting_name: str, params_path=None, *,
                     horizons_s: Sequence[float] = (0, 3, 5, 10, 20), grids: DPGrids | None = None) -> dict[str, Any]:
    """The SDP of ``strategy_file`` on a cycle with each preview horizon, beside the DP optimum.

    Returns
    -------
    dict
        The run's identity, ``dp_fuel_g`` and ``rows``: per horizon ``horizon_s``, ``fuel_g``,
        ``gap_pct``, ``infeasible_steps``, ``engine_starts``, ``seconds``; ``infeasible_runs``.

    Raises
    ------
    ParameterError
        A horizon that is negative or not a whole number of steps; a file that does not fit.
    """
    setting = get_setting(setting_name)
    plant = setting.plant(load_plant_params(params_path))
    cyc = load_cycle(cycle_name)
    strat = make_strategy("sdp", plant, policy=strategy_file)
    dt = plant.simulation.time_step_s
    steps = []
    for hs in horizons_s:
        n = float(hs) / dt
        if not np.isfinite(n) or n < 0 or abs(n - round(n)) > 1e-9:
            raise ParameterError(f"--horizons: {hs!r} s is not a whole number >= 0 of {dt:g} s steps")
        steps.append(int(round(n)))
    _path, dp = get_or_solve(cycle_name, setting.name, params_path, True, grids=grids)
    rows = []
    for hs, n in zip(horizons_s, steps):
        ctl = PreviewController(strat, cyc, setting, plant, n)
        t0 = time.perf_counter()
        tr = simulate(cyc, plant, setting.initial_state(plant), ctl)
        summ = tr.summary()
        rows.append({"horizon_s": float(hs), "fuel_g": round(tr.fuel_g, 4),
                     "gap_pct": round(100.0 * (tr.fuel_g / dp["fuel_g"] - 1.0), 3),
                     "infeasible_steps": summ["infeasible_steps"], "engine_starts": summ.get("engine_starts"),
                     "seconds": round(time.perf_counter() - t0, 2)})
    return {"strategy_file": str(strategy_file), "cycle": cyc.name, "cycle_sha256": cyc.sha256, "setting": setting.name,
            "training_cycles": [c["name"] for c in strat.file.metadata["training_cycles"]],
            "with_theta": bool(strat.file.with_theta), "dp_fuel_g": dp["fuel_g"], "rows": rows,
            "infeasible_runs": sum(1 for r in rows if r["infeasible_steps"])}


__all__ = ["PreviewController", "evaluate_preview"]
