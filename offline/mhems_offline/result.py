"""The result of a DP solve: optimum, cost-to-go, optimal-control map, policy, trajectory."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from scipy.optimize import OptimizeResult

from mhems.policy import Policy, make_metadata
from mhems.settings import Setting
from mhems.simulate import Trajectory, simulate
from mhems_offline.problem import DPProblem
from mhems_offline.errors import ProblemError


class DPResult(OptimizeResult):
    """Result of ``mhems_offline.solve`` (a scipy ``OptimizeResult``: keys are attributes).

    Attributes
    ----------
    success : bool
        True when the optimum from x(0) is finite.
    message : str
        What happened, including notes on the grids and the count of dead states.
    fun, dp_fuel_g : float
        J_0(x0): the DP's optimal cost [g] (fuel plus switch penalties), interpolated at x(0).
        Without theta this is the *warm model's* optimum, not a figure of the real plant.
    fuel_g, fuel_l_per_100km : float
        Fuel of the forward simulation of the policy on the setting's plant (NaN if not run).
    cost_to_go : ndarray
        J, shape (n_steps + 1, n_E, 3, n_theta), phi_pre axis indexed by phi_pre - 1
        (rows of phi_pre values that are not states are +inf).
    control_map : ndarray of uint8
        u* as indices into ``controls``, shape (n_steps, n_E, 3, n_theta); 255 = none.
    policy : mhems.policy.Policy
        The lookup policy built from ``control_map`` (``policy.save(path)`` writes it).
    trajectory : mhems.simulate.Trajectory or None
        Forward simulation of ``policy`` with every plant signal.
    grids : dict
        The axes actually solved on: ``energy_j``, ``temp_c``, ``sigma``, ``mode_prev``.
    solve_s, forward_s : float
        Wall time of the backward sweep and of the forward simulation [s].
    states_per_stage, evaluations_per_stage, controls : int
        Grid states per stage, model evaluations per stage, number of controls.
    dead_states_per_stage : ndarray of int
        Per stage, the grid states where no control has a finite cost.
    infeasible_steps : list of int
        Steps of the forward simulation where the looked-up control was infeasible.
    stats : dict
        ``compile_s`` (kernel compile or cache load, not in ``solve_s``), ``evaluations``
        ((state, control) pairs evaluated).
    warmup_s : float or None
        First time theta_p reaches theta_op in the forward simulation.
    problem : DPProblem
    """

    @classmethod
    def from_solution(cls, problem: DPProblem, J: np.ndarray, U: np.ndarray, dead: np.ndarray,
                      solve_s: float, *, simulate_forward: bool = True,
                      stats: dict[str, Any] | None = None) -> "DPResult":
        from mhems_offline.solver import SOLVER_VERSION, interpolate_cost_to_go

        x0 = problem.initial_state
        dp_cost = interpolate_cost_to_go(problem, J[0], x0)
        pre_idx = [p - 1 for p in problem.mode_prev_axis]
        cmap = U if pre_idx == [0, 1, 2] else U[:, :, pre_idx, :]
        if not problem.with_theta:
            cmap = cmap[..., 0]
        ctrl = problem.controls
        md = make_metadata(
            **{k: v for k, v in problem.describe().items()},
            solver="mhems_offline.solver", solver_version=SOLVER_VERSION,
            dp_fuel_g=dp_cost if math.isfinite(dp_cost) else None,
            time_step_s=problem.plant.simulation.time_step_s,
        )
        md["grids"] = {"energy_j": problem.grids.axis_dict(problem.energy_axis_j),
                       "temp_c": problem.grids.axis_dict(problem.temp_axis_c),
                       "sigma": problem.grids.axis_dict(problem.grids.sigma)}
        policy = Policy(np.ascontiguousarray(cmap), np.array([m for m, _ in ctrl], dtype=np.uint8),
                        np.array([s for _, s in ctrl]), problem.energy_axis_j,
                        np.array(problem.mode_prev_axis, dtype=np.uint8), problem.temp_axis_c, md)
        n_dead = int(dead.sum())
        ok = math.isfinite(dp_cost)
        msgs = ["optimal cost found" if ok else
                f"no control sequence from x(0) = {tuple(x0)} has a finite cost"]
        if n_dead:
            first = int(np.flatnonzero(dead)[0])
            msgs.append(f"{n_dead} grid states over {int(np.count_nonzero(dead))} stages have no feasible "
                        f"control (first at stage {first})")
        msgs += problem.notes()
        res = cls(
            success=ok, status=0 if ok else 1, message="; ".join(msgs), fun=dp_cost, dp_fuel_g=dp_cost,
            cost_to_go=J, control_map=U, policy=policy, problem=problem,
            grids={"energy_j": problem.energy_axis_j, "temp_c": problem.temp_axis_c,
                   "sigma": problem.grids.sigma, "mode_prev": problem.mode_prev_axis},
            solve_s=solve_s, states_per_stage=problem.states_per_stage,
            evaluations_per_stage=problem.evaluations_per_stage, controls=problem.n_controls,
            dead_states_per_stage=dead, trajectory=None, forward_s=0.0, fuel_g=math.nan,
            fuel_l_per_100km=math.nan, infeasible_steps=[], warmup_s=None,
            stats=dict(stats or {}),
        )
        if simulate_forward:
            res.run_forward()
        return res

    def run_forward(self) -> Trajectory:
        """Simulate the policy on the setting's plant from x(0); fills the trajectory fields."""
        p = self.problem
        t0 = time.perf_counter()
        tr = simulate(p.cycle, p.plant, p.initial_state, self.policy.controller())
        self.forward_s = time.perf_counter() - t0
        self.trajectory = tr
        self.fuel_g = tr.fuel_g
        dist = p.cycle.distance_km
        self.fuel_l_per_100km = (tr.fuel_g / 1000.0 / p.plant.engine.fuel_density_kg_l / dist * 100.0
                                 if dist > 0 else math.nan)
        self.infeasible_steps = tr.infeasible_steps
        self.warmup_s = tr.warmup_s
        self.policy.metadata["summary"] = self.summary()
        return tr

    @property
    def forward_cost_g(self) -> float:
        """Fuel plus switch penalties of the forward simulation (comparable with ``dp_fuel_g``)."""
        if self.trajectory is None:
            return math.nan
        return float(np.sum(self.trajectory.signals["fuel_g"]) + np.sum(self.trajectory.signals["penalty_g"]))

    def for_setting(self, setting: Setting, *, simulate_forward: bool = True) -> "DPResult":
        """The same DP solution evaluated from another setting's initial state.

        The backward sweep does not depend on x(0): cold and warm starts of one powertrain
        share it (the cost-to-go and control map arrays are shared, not copied).

        Raises
        ------
        ProblemError
            If ``setting`` has another powertrain.
        """
        p = self.problem
        if setting.powertrain != p.setting.powertrain:
            raise ProblemError(f"setting {setting.name!r} ({setting.powertrain}) cannot reuse a "
                               f"{p.setting.powertrain} solution")
        q = DPProblem(p.cycle, setting, p.params, p.grids, p.with_theta)
        return DPResult.from_solution(q, self.cost_to_go, self.control_map, self.dead_states_per_stage,
                                      self.solve_s, simulate_forward=simulate_forward, stats=self.stats)

    def summary(self) -> dict[str, Any]:
        """Figures of the run (JSON-ready), as printed by ``mhems solve --json``."""
        p = self.problem
        fwd = self.forward_cost_g
        gap = fwd - self.dp_fuel_g if math.isfinite(fwd) and math.isfinite(self.dp_fuel_g) else None

        def r(x: float | None, n: int = 4) -> float | None:
            return None if x is None or not math.isfinite(x) else round(float(x), n)

        return {
            "cycle": p.cycle.name, "setting": p.setting.name, "powertrain": p.setting.powertrain,
            "with_theta": p.with_theta, "success": bool(self.success), "message": self.message,
            # without theta, dp_fuel_g is the warm model's optimum, not a figure of the real plant
            "dp_model": "3-state" if p.with_theta else "warm model (theta = theta_op)",
            "fuel_g": r(self.fuel_g), "fuel_l_per_100km": r(self.fuel_l_per_100km),
            "dp_fuel_g": r(self.dp_fuel_g), "forward_minus_dp_g": r(gap),
            "forward_minus_dp_pct": r(None if gap is None or not self.dp_fuel_g else 100.0 * gap / self.dp_fuel_g, 5),
            "distance_km": round(p.cycle.distance_km, 4), "solve_s": round(self.solve_s, 4),
            "forward_s": round(self.forward_s, 4), "compile_s": round(self.stats.get("compile_s", 0.0), 4),
            "model_evaluations": self.stats.get("evaluations"),
            "states_per_stage": int(self.states_per_stage),
            "evaluations_per_stage": int(self.evaluations_per_stage), "controls": int(self.controls),
            "stages": p.n_steps, "infeasible_steps": len(self.infeasible_steps),
            "dead_states": int(np.sum(self.dead_states_per_stage)), "warmup_s": self.warmup_s,
            "cycle_sha256": p.cycle.sha256, "params_sha256": p.plant.sha256,
        }
