"""Grid convergence of the DP: one problem on a sequence of refined grids, Richardson.

Level 0 is the given grids (``params/dp.yaml`` by default); each next level halves the
rotor-energy and temperature steps (a midpoint between every two grid points, so the
coarser grid's points stay on the finer one; sigma is not refined). Per level: the DP
optimum J0, the forward-simulated fuel, infeasible steps, states and solve seconds.

From the last three levels (fuel f_{N-2}, f_{N-1}, f_N, refinement ratio r = 2):

* the observed order ``p = log_r(|f_{N-2} - f_{N-1}| / |f_{N-1} - f_N|)``, clamped to
  [0.5, 4] (an oscillating or stalled sequence is reported, not extrapolated blindly);
* the Richardson extrapolation ``f_ext = f_N + (f_N - f_{N-1}) / (r^p - 1)``;
* each level's error estimate: the grid convergence index of Roache,
  ``GCI_l = 1.25 |f_l - f_{l-1}| / (r^p - 1)`` (level 0: ``1.25 |f_0 - f_ext|``), which
  brackets the extrapolated value with a safety factor of 1.25 (3 or more grids).

With two levels the order is unknown: p = 1 is assumed and said so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from mhems_offline.problem import DPGrids, DPProblem

#: Safety factor of the grid convergence index with three or more grids (Roache 1998).
GCI_SAFETY = 1.25
RATIO = 2.0


def refine(grids: DPGrids) -> DPGrids:
    """The grids with a midpoint inserted between every two E and theta points."""
    def mid(a: np.ndarray) -> np.ndarray:
        if a.size < 2:
            return a
        out = np.empty(2 * a.size - 1)
        out[0::2] = a
        out[1::2] = 0.5 * (a[:-1] + a[1:])
        return out
    return DPGrids(mid(grids.energy_j), mid(grids.temp_c), grids.sigma, grids.source)


@dataclass
class Extrapolation:
    """Richardson extrapolation of one figure over the levels."""

    values: list[float]
    order: float | None
    order_assumed: bool
    extrapolated: float | None
    errors: list[float | None]
    monotone: bool
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        r = lambda x, n=5: None if x is None or not math.isfinite(x) else round(float(x), n)  # noqa: E731
        return {"values": [r(v) for v in self.values], "observed_order": r(self.order, 3),
                "order_assumed": self.order_assumed, "extrapolated": r(self.extrapolated),
                "error_estimate": [r(e) for e in self.errors], "monotone": self.monotone, "note": self.note}


def richardson(values: list[float], ratio: float = RATIO) -> Extrapolation:
    """Observed order, extrapolated value and per-level GCI of a refinement sequence."""
    v = [float(x) for x in values]
    n = len(v)
    d = np.diff(v)
    monotone = bool(n < 2 or np.all(d <= 0) or np.all(d >= 0))
    if n < 2 or not all(math.isfinite(x) for x in v):
        return Extrapolation(v, None, False, None, [None] * n, monotone, "too few finite levels to extrapolate")
    note = ""
    assumed = n < 3
    if assumed:
        p = 1.0
        note = "two levels: first order assumed"
    else:
        a, b = abs(v[-3] - v[-2]), abs(v[-2] - v[-1])
        if b == 0.0 or a == 0.0:
            p = 4.0 if b == 0.0 else 0.5
            note = "a level difference is zero: order clamped"
        else:
            p = math.log(a / b) / math.log(ratio)
        if not monotone:
            note = (note + "; " if note else "") + "not monotone: the extrapolation is uncertain"
        if p < 0.5 or p > 4.0:
            note = (note + "; " if note else "") + f"observed order {p:.2f} clamped to [0.5, 4]"
            p = min(max(p, 0.5), 4.0)
    f = ratio ** p - 1.0
    ext = v[-1] + (v[-1] - v[-2]) / f
    errs: list[float | None] = [GCI_SAFETY * abs(v[0] - ext)]
    errs += [GCI_SAFETY * abs(v[i] - v[i - 1]) / f for i in range(1, n)]
    return Extrapolation(v, p, assumed, ext, errs, monotone, note)


@dataclass
class ConvergenceResult:
    cycle: str
    setting: str
    with_theta: bool
    levels: list[dict[str, Any]] = field(default_factory=list)
    fuel: Extrapolation | None = None
    dp: Extrapolation | None = None

    def to_json(self) -> dict[str, Any]:
        fuel, dp = self.fuel.to_dict(), self.dp.to_dict()
        for i, lv in enumerate(self.levels):
            lv["fuel_error_g"] = fuel["error_estimate"][i]
            lv["dp_error_g"] = dp["error_estimate"][i]
            ext = fuel["extrapolated"]
            lv["fuel_minus_extrapolated_pct"] = (None if ext is None or lv["fuel_g"] is None
                                                 else round(100.0 * (lv["fuel_g"] - ext) / ext, 4))
        return {"cycle": self.cycle, "setting": self.setting, "with_theta": self.with_theta,
                "levels": self.levels, "fuel_g": fuel, "dp_fuel_g": dp,
                "infeasible": any(lv["infeasible_steps"] for lv in self.levels),
                "success": all(lv["success"] for lv in self.levels)}


def run_converge(problem: DPProblem, levels: int = 3, *,
                 progress: Callable[[int, int], None] | None = None) -> ConvergenceResult:
    """Solve ``problem`` on ``levels`` grids, each refined from the previous (``refine``).

    Raises
    ------
    ProblemError
        If a level would not fit in memory (checked before that level is solved).
    """
    from mhems_offline.solver import check_memory, solve

    if levels < 1:
        raise ValueError("levels must be >= 1")
    out = ConvergenceResult(problem.cycle.name, problem.setting.name, problem.with_theta)
    grids = problem.grids
    probs = []
    for lv in range(levels):
        p = DPProblem(problem.cycle, problem.setting, problem.params, grids, problem.with_theta)
        check_memory(p)  # refuse before the first solve, not after hours
        probs.append(p)
        grids = refine(grids)
    for lv, p in enumerate(probs):
        res = solve(p)
        s = res.summary()
        g = p.grids.to_dict()
        out.levels.append({
            "level": lv, "energy_step_j": g["energy_j"].get("step"), "temp_step_k": g["temp_c"].get("step"),
            "energy_points": int(p.energy_axis_j.size), "temp_points": int(p.temp_axis_c.size),
            "states_per_stage": int(p.states_per_stage), "dp_fuel_g": s["dp_fuel_g"], "fuel_g": s["fuel_g"],
            "infeasible_steps": s["infeasible_steps"], "success": s["success"], "solve_s": s["solve_s"],
            "warmup_s": s["warmup_s"], "energy_balance_rel": s["energy_balance_rel"],
        })
        if progress is not None:
            progress(lv + 1, levels)
    nan = float("nan")
    out.fuel = richardson([nan if lv["fuel_g"] is None else lv["fuel_g"] for lv in out.levels])
    out.dp = richardson([nan if lv["dp_fuel_g"] is None else lv["dp_fuel_g"] for lv in out.levels])
    return out
