"""The result of a DP solve: optimum, cost-to-go, optimal-control map, policy, trajectory."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from scipy.optimize import OptimizeResult

from mhems.drivability import KEYS as DRIVABILITY_KEYS
from mhems.model.comfort import lock_of, mode_of
from mhems.model.interp import interp
from mhems.policy import CostToGo, Policy, make_metadata
from mhems.settings import Setting
from mhems.simulate import Trajectory, simulate
from mhems.strategies import make_strategy
from mhems_offline.dp.problem import NO_CONTROL, DPProblem, comfort_dict
from mhems_offline.errors import ProblemError


def _uniform(axis: np.ndarray) -> tuple[bool, float]:
    if axis.size < 2:
        return True, 1.0
    d = np.diff(axis)
    return bool(np.allclose(d, d[0], rtol=1e-12, atol=0.0)), float(d[0])


def _class_table(class_of_code: dict[int, int]) -> np.ndarray:
    """phi_pre code -> class row as an array indexed by the code (-1: not a state)."""
    out = np.full(max(class_of_code) + 1, -1, dtype=np.int64)
    for code, c in class_of_code.items():
        out[code] = c
    out.flags.writeable = False
    return out


def cost_at(problem: DPProblem, J0: np.ndarray, x) -> float:
    """J_0 at the state x = (E_r, phi_pre, theta_p): bilinear in E_r and theta (the DP's own
    interpolation, ``mhems.model.interp``), exact in phi_pre (the row of its class)."""
    E = np.ascontiguousarray(problem.energy_axis_j, dtype=np.float64)
    T = np.ascontiguousarray(problem.temp_axis_c, dtype=np.float64)
    e_uni, de = _uniform(E)
    t_uni, dtk = _uniform(T)
    theta = float(x[2]) if problem.with_theta else float(T[0])
    return float(interp(J0, problem.class_of_code[int(x[1])], float(x[0]), theta, E, e_uni, de, T, t_uni, dtk))


class DPResult(OptimizeResult):
    """Result of ``mhems_offline.solve`` (a scipy ``OptimizeResult``: keys are attributes).

    Attributes
    ----------
    success : bool
        True when the optimum from x(0) is finite.
    message : str
        What happened, including notes on the grids and the count of dead states.
    fun, dp_objective_g : float
        J_0(x0): the DP's optimal objective [g] (fuel plus switch penalties), interpolated at
        x(0). Without theta this is the *warm model's* optimum, not a figure of the real plant.
    dp_fuel_g : float
        Deprecated alias of ``dp_objective_g`` (kept for one version): it is not a fuel.
    fuel_g, fuel_l_per_100km : float
        Fuel of the forward simulation of the policy on the setting's plant (NaN if not run);
        penalties excluded (``penalty_g``, ``objective_g``: ``summary``).
    cost_to_go : ndarray or None
        J in float64, shape (n_steps + 1, n_E, n_class, n_theta), one row per phi_pre class
        (``class_of_code``); only when solved with ``keep_cost_to_go`` (the policy carries
        every stage quantised: ``policy.cost_to_go``).
    cost_to_go_0 : ndarray
        J_0 in float64, shape (n_E, n_class, n_theta).
    control_map : ndarray of uint8
        u* as indices into ``controls``, shape (n_steps, n_E, n_class, n_theta); 255 = none.
    class_of_code : ndarray of int
        Indexed by phi_pre code: its row in the class axis (-1 where the code is no state).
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
        Per stage, the grid states (without a dwell lock) where no control has a finite cost
        (not counting the ``unreachable_states``).
    locked_dead_states_per_stage : ndarray of int
        Per stage, the grid states with a dwell lock where no control the lock allows has a
        finite cost: dead ends the DP steers clear of (not a failure of the problem).
    unreachable_states : int
        Grid states (over all stages) that no run can be in: phi_pre = 1 with a rotor below
        the restart energy when the flywheel restarts the engine.
    infeasible_steps : list of int
        Steps of the forward simulation where no control was feasible at the actual state
        (the run is then infeasible: ``feasible`` False, in the message and the summary).
    feasible : bool
        The forward simulation met the demand in every step.
    lookup : str
        How the forward simulation chose its controls: "lookahead" or "nearest".
    stats : dict
        ``compile_s`` (kernel compile or cache load, not in ``solve_s``), ``evaluations``
        ((state, control) pairs evaluated).
    warmup_s : float or None
        First time theta_p reaches theta_op in the forward simulation.
    problem : DPProblem
    """

    @classmethod
    def from_solution(cls, problem: DPProblem, backward: dict[str, Any], *, solver_version: str,
                      simulate_forward: bool = True, lookup: str = "lookahead") -> "DPResult":
        """Build the result of ``problem`` from the backward sweep's output (``run_backward``)."""
        x0 = problem.initial_state
        J0, U, dead = backward["J0"], backward["U"], backward["dead"]
        dp_cost = cost_at(problem, J0, x0)
        cmap = U
        if not problem.with_theta:
            cmap = cmap[..., 0]
        ctrl = problem.controls
        md = make_metadata(
            **{k: v for k, v in problem.describe().items()},
            solver="mhems_offline.dp.solver", solver_version=solver_version,
            dp_fuel_g=dp_cost if math.isfinite(dp_cost) else None,
            time_step_s=problem.plant.simulation.time_step_s,
        )
        md["lookup"] = "lookahead"
        md["grids"] = {"energy_j": problem.grids.axis_dict(problem.energy_axis_j),
                       "temp_c": problem.grids.axis_dict(problem.temp_axis_c),
                       "sigma": problem.grids.axis_dict(problem.grids.sigma)}
        code_cls = problem.class_of_code
        ctg = CostToGo(backward["Q"], backward["q_off"], backward["q_scale"],
                       problem.cycle.step_speed_m_s, problem.cycle.step_accel_m_s2)
        policy = Policy(np.ascontiguousarray(cmap), np.array([m for m, _ in ctrl], dtype=np.uint8),
                        np.array([s for _, s in ctrl]), problem.energy_axis_j,
                        np.array(problem.mode_prev_axis, dtype=np.uint8), problem.temp_axis_c, md,
                        cost_to_go=ctg,
                        mode_prev_class=np.array([code_cls[c] for c in problem.mode_prev_axis], dtype=np.uint8))
        # phi_pre = 1 with a rotor below the restart energy (restart_source flywheel) cannot occur:
        # mode 1 needs that energy at the end of its step. Such grid states have no feasible
        # control (the engine can neither stay off nor be restarted); they are not dead ends
        # of the problem, and are counted apart.
        # A locked code (a dwell lock running) with no feasible control is a dead end the DP
        # steers clear of (its cost-to-go is +inf, so no optimal run enters it): e.g. the
        # engine just stopped with a rotor that cannot keep the car going for the minimum
        # engine-off time. Counted apart too (``locked_dead_states_per_stage``).
        eng = problem.plant.engine
        rows = (problem.energy_axis_j < eng.restart_energy_j if problem.hybrid and eng.restart_source == "flywheel"
                else np.zeros(problem.energy_axis_j.size, dtype=bool))
        unreachable = np.zeros_like(dead)
        dead = np.zeros_like(dead)
        locked_dead = np.zeros_like(dead)
        for c, group in enumerate(problem.mode_prev_classes):
            none = np.count_nonzero(U[:, :, c, :] == NO_CONTROL, axis=(1, 2)).astype(dead.dtype) * len(group)
            if rows.any() and mode_of(group[0]) == 1:  # engine off, with or without a dwell lock
                u = len(group) * np.count_nonzero(U[:, rows, c, :] == NO_CONTROL, axis=(1, 2)).astype(dead.dtype)
                unreachable += u
                none -= u
            if lock_of(group[0]) > 0:
                locked_dead += none
            else:
                dead += none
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
            success=ok, status=0 if ok else 1, message="; ".join(msgs), fun=dp_cost, dp_objective_g=dp_cost, dp_fuel_g=dp_cost,
            cost_to_go=backward.get("J"), cost_to_go_0=J0, control_map=U, policy=policy, problem=problem,
            grids={"energy_j": problem.energy_axis_j, "temp_c": problem.temp_axis_c,
                   "sigma": problem.grids.sigma, "mode_prev": problem.mode_prev_axis},
            class_of_code=_class_table(code_cls),
            solve_s=backward["solve_s"], states_per_stage=problem.states_per_stage,
            evaluations_per_stage=problem.evaluations_per_stage, controls=problem.n_controls,
            dead_states_per_stage=dead, unreachable_states=int(unreachable.sum()),
            locked_dead_states_per_stage=locked_dead, trajectory=None, forward_s=0.0, fuel_g=math.nan,
            fuel_l_per_100km=math.nan, infeasible_steps=[], feasible=None, warmup_s=None, lookup=lookup,
            stats={"compile_s": backward.get("compile_s", 0.0), "evaluations": backward.get("evaluations"),
                   "model_evaluations": backward.get("model_evaluations"),
                   "memory_estimate_bytes": backward.get("memory_bytes")},
            backward=backward, solver_version=solver_version,
        )
        if simulate_forward:
            res.run_forward(lookup)
        return res

    def run_forward(self, lookup: str | None = None) -> Trajectory:
        """Simulate the policy on the setting's plant from x(0); fills the trajectory fields.

        ``lookup`` "lookahead" (default: the feasible control of least stage cost + J_{k+1}
        at the actual state) or "nearest" (the control map at the nearest grid point).
        """
        p = self.problem
        self.lookup = lookup or self.lookup
        t0 = time.perf_counter()
        run = make_strategy("dp-policy", p.plant, policy=self.policy, lookup=self.lookup)  # the one way to run it
        tr = simulate(p.cycle, p.plant, p.initial_state, run.controller())
        self.forward_s = time.perf_counter() - t0
        self.trajectory = tr
        self.fuel_g = tr.fuel_g
        lpk = tr.fuel_l_per_100km
        self.fuel_l_per_100km = math.nan if lpk is None else lpk
        self.infeasible_steps = tr.infeasible_steps
        self.feasible = not self.infeasible_steps
        if not self.feasible:
            k = self.infeasible_steps
            first = ", ".join(str(i) for i in k[:5]) + (", ..." if len(k) > 5 else "")
            note = (f"INFEASIBLE: no feasible control at {len(k)} step(s) of the forward simulation "
                    f"(steps {first}); its fuel does not meet the cycle's demand")
            if note not in self.message:
                self.message = f"{self.message}; {note}"
        self.warmup_s = tr.warmup_s
        self.policy.metadata["summary"] = self.summary()
        return tr

    @property
    def penalty_g(self) -> float:
        """The comfort penalties the forward simulation incurred [g] (the sum of its
        ``penalty_g`` signal: ``modes.switch_penalty_g`` per switch); NaN if not run."""
        if self.trajectory is None:
            return math.nan
        return float(np.sum(self.trajectory.signals["penalty_g"]))

    @property
    def forward_cost_g(self) -> float:
        """The forward simulation's objective: fuel plus switch penalties [g] (comparable
        with ``dp_objective_g``; ``summary()["objective_g"]``)."""
        if self.trajectory is None:
            return math.nan
        return float(np.sum(self.trajectory.signals["fuel_g"]) + np.sum(self.trajectory.signals["penalty_g"]))

    objective_g = forward_cost_g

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
        b = dict(self.backward)
        return DPResult.from_solution(q, b, solver_version=self.solver_version,
                                      simulate_forward=simulate_forward, lookup=self.lookup)

    def summary(self) -> dict[str, Any]:
        """Figures of the run (JSON-ready), as printed by ``mhems solve --json``."""
        p = self.problem
        fwd = self.forward_cost_g
        gap = fwd - self.dp_objective_g if math.isfinite(fwd) and math.isfinite(self.dp_objective_g) else None
        gap_pct = None if gap is None or not self.dp_objective_g else 100.0 * gap / self.dp_objective_g

        def r(x: float | None, n: int = 4) -> float | None:
            return None if x is None or not math.isfinite(x) else round(float(x), n)

        return {
            "cycle": p.cycle.name, "setting": p.setting.name, "powertrain": p.setting.powertrain,
            "with_theta": p.with_theta, "success": bool(self.success), "message": self.message,
            # without theta, dp_objective_g is the warm model's optimum, not a figure of the real plant
            "dp_model": "3-state" if p.with_theta else "warm model (theta = theta_op)",
            # fuel_g: the forward run's fuel only; penalty_g: its comfort penalties; objective_g:
            # their sum, what J_0 (dp_objective_g) estimates; interpolation_gap_g: objective - J_0
            "fuel_g": r(self.fuel_g), "fuel_l_per_100km": r(self.fuel_l_per_100km),
            "penalty_g": r(self.penalty_g), "objective_g": r(fwd),
            "dp_objective_g": r(self.dp_objective_g), "interpolation_gap_g": r(gap),
            "interpolation_gap_pct": r(gap_pct, 5),
            # deprecated aliases, kept for one version (docs/DP.md): dp_fuel_g is J_0, not a fuel
            "dp_fuel_g": r(self.dp_objective_g), "forward_minus_dp_g": r(gap), "forward_minus_dp_pct": r(gap_pct, 5),
            "distance_km": round(p.cycle.distance_km, 4), "solve_s": round(self.solve_s, 4),
            "forward_s": round(self.forward_s, 4), "compile_s": round(self.stats.get("compile_s", 0.0), 4),
            "model_evaluations": self.stats.get("evaluations"),
            "states_per_stage": int(self.states_per_stage),
            "evaluations_per_stage": int(self.evaluations_per_stage), "controls": int(self.controls),
            "stages": p.n_steps, "lookup": self.lookup,
            "feasible": self.feasible, "infeasible_steps": len(self.infeasible_steps),
            "infeasible_at": [int(k) for k in self.infeasible_steps[:20]],
            "energy_balance_rel": (None if self.trajectory is None
                                   else r(self.trajectory.energy_balance()["residual_rel"], 12)),
            "memory_estimate_bytes": self.stats.get("memory_estimate_bytes"),
            "model_evaluations_per_stage": int(p.model_evaluations_per_stage),
            "phi_pre_codes": len(p.mode_prev_axis), "phi_pre_classes": len(p.mode_prev_classes),
            **(self.trajectory.drivability() if self.trajectory is not None else dict.fromkeys(DRIVABILITY_KEYS)),
            "comfort": comfort_dict(p.plant),
            "dead_states": int(np.sum(self.dead_states_per_stage)),
            "unreachable_states": getattr(self, "unreachable_states", 0),
            "locked_dead_states": int(np.sum(self.locked_dead_states_per_stage)), "warmup_s": self.warmup_s,
            "cycle_sha256": p.cycle.sha256, "params_sha256": p.plant.sha256,
        }
