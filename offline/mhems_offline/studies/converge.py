"""Grid convergence of the DP: one problem on a sequence of refined grids, Richardson.

Level 0 is the given grids (``params/dp.yaml`` by default); each next level halves the
rotor-energy and temperature steps (a midpoint between every two grid points, so the
coarser grid's points stay on the finer one; sigma is not refined). Per level: the DP
optimum J0, the forward-simulated fuel, infeasible steps, states and solve seconds.

From the last three levels (fuel f_{N-2}, f_{N-1}, f_N, refinement ratio r = 2):

* the observed order ``p = log_r(|f_{N-2} - f_{N-1}| / |f_{N-1} - f_N|)``;
* when p lies in [0.5, 4] (:data:`ORDER_RANGE`, the sequence is *in the asymptotic range*):
  the Richardson extrapolation ``f_ext = f_N + (f_N - f_{N-1}) / (r^p - 1)`` and each
  level's error estimate, the grid convergence index of Roache,
  ``GCI_l = 1.25 |f_l - f_{l-1}| / (r^p - 1)`` (level 0: ``1.25 |f_0 - f_ext|``), which
  brackets the extrapolated value with a safety factor of 1.25 (3 or more grids);
* otherwise (a stalled, diverging or erratic sequence: JC08 hybrid-cold with the comfort
  constraints has p = -0.5) the sequence is reported as **not in the asymptotic range**:
  no extrapolated value and no GCI, since both assume the error falls like h^p; the error
  offered instead is the finest level's difference ``|f_N - f_{N-1}|`` (``finest_difference``),
  a measured change, not an error bound.

With two levels the order is unknown: p = 1 is assumed and said so (``order_assumed``), and
whether the sequence is asymptotic is unknown (``asymptotic`` None). :func:`error_estimate`
applies the same rule to the ± of ``mhems paper``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from mhems_offline.dp.problem import DPGrids, DPProblem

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


#: Observed orders [p_min, p_max] taken as the asymptotic range; outside it nothing is extrapolated.
ORDER_RANGE = (0.5, 4.0)
#: What ``Extrapolation.note`` starts with when the observed order is outside ``ORDER_RANGE``.
NOT_ASYMPTOTIC = "not in the asymptotic range"


@dataclass
class Extrapolation:
    """Richardson extrapolation of one figure over the levels.

    ``order`` is the observed order (or 1 when assumed from two levels); ``asymptotic`` is
    True when it lies in :data:`ORDER_RANGE`, False when not (then ``extrapolated`` is None
    and every ``errors`` entry is None), None when unknown (two levels).
    ``finest_difference`` = |f_N - f_{N-1}| always (None with fewer than two finite levels).
    """

    values: list[float]
    order: float | None
    order_assumed: bool
    extrapolated: float | None
    errors: list[float | None]
    monotone: bool
    note: str = ""
    asymptotic: bool | None = None
    finest_difference: float | None = None

    def to_dict(self) -> dict[str, Any]:
        r = lambda x, n=5: None if x is None or not math.isfinite(x) else round(float(x), n)  # noqa: E731
        return {"values": [r(v) for v in self.values], "observed_order": r(self.order, 3),
                "order_assumed": self.order_assumed, "asymptotic": self.asymptotic,
                "extrapolated": r(self.extrapolated), "error_estimate": [r(e) for e in self.errors],
                "finest_difference": r(self.finest_difference), "monotone": self.monotone, "note": self.note}


def observed_order(values: list[float], ratio: float = RATIO) -> float:
    """``log_r(|f_{N-2} - f_{N-1}| / |f_{N-1} - f_N|)`` of the last three values: +inf when
    the finest difference is zero (and the one before is not), -inf when the one before is
    zero (and the finest is not), NaN when both are."""
    a, b = abs(values[-3] - values[-2]), abs(values[-2] - values[-1])
    if a == 0.0 and b == 0.0:
        return math.nan
    if b == 0.0:
        return math.inf
    if a == 0.0:
        return -math.inf
    return math.log(a / b) / math.log(ratio)


def richardson(values: list[float], ratio: float = RATIO) -> Extrapolation:
    """Observed order and, in the asymptotic range only, the extrapolated value and per-level
    GCI of a refinement sequence (module docstring)."""
    v = [float(x) for x in values]
    n = len(v)
    d = np.diff(v)
    monotone = bool(n < 2 or np.all(d <= 0) or np.all(d >= 0))
    if n < 2 or not all(math.isfinite(x) for x in v):
        return Extrapolation(v, None, False, None, [None] * n, monotone, "too few finite levels to extrapolate")
    finest = abs(v[-1] - v[-2])
    notes = []
    assumed = n < 3
    asymptotic: bool | None = None
    if assumed:
        p = 1.0
        notes.append("two levels: first order assumed")
    else:
        p = observed_order(v, ratio)
        asymptotic = bool(ORDER_RANGE[0] <= p <= ORDER_RANGE[1])  # NaN: False
        if not monotone:
            notes.append("not monotone")
        if not asymptotic:
            notes.append(f"{NOT_ASYMPTOTIC}: observed order {p:.2f} outside [{ORDER_RANGE[0]:g}, "
                         f"{ORDER_RANGE[1]:g}]; no extrapolation, no GCI; the finest level's difference "
                         f"is {finest:.4g}")
            return Extrapolation(v, p if math.isfinite(p) else None, False, None, [None] * n, monotone,
                                 "; ".join(notes), False, finest)
        if not monotone:
            notes[-1] = "not monotone: the extrapolation is uncertain"
    f = ratio ** p - 1.0
    ext = v[-1] + (v[-1] - v[-2]) / f
    errs: list[float | None] = [GCI_SAFETY * abs(v[0] - ext)]
    errs += [GCI_SAFETY * abs(v[i] - v[i - 1]) / f for i in range(1, n)]
    return Extrapolation(v, p, assumed, ext, errs, monotone, "; ".join(notes), asymptotic, finest)


def error_estimate(values: list[float | None], ratio: float = RATIO) -> tuple[float | None, str]:
    """The discretisation error of the finest of ``values`` (finest first: f_h, f_2h, f_4h, ...)
    and its basis, by the rule of :func:`richardson` (``mhems paper``'s ±).

    Two values: |f_h - f_2h| / (r - 1), first order assumed (``"first order assumed"``).
    Three or more, observed order p (from f_h, f_2h, f_4h) in :data:`ORDER_RANGE`:
    |f_h - f_2h| / (r^p - 1) (``"order p"``); outside: the finest difference |f_h - f_2h|
    (``"not in the asymptotic range"``). (None, "") when fewer than two values are known.
    """
    v: list[float] = []
    for x in values:  # the leading run of known values: a gap ends the sequence
        if x is None or not math.isfinite(x):
            break
        v.append(float(x))
    if len(v) < 2:
        return None, ""
    finest = abs(v[0] - v[1])
    if len(v) == 2:
        return finest / (ratio - 1.0), "first order assumed"
    p = observed_order(v[2::-1], ratio)  # coarsest first, as richardson takes them
    if ORDER_RANGE[0] <= p <= ORDER_RANGE[1]:
        return finest / (ratio ** p - 1.0), f"order {p:.2f}"
    return finest, NOT_ASYMPTOTIC


@dataclass
class ConvergenceResult:
    cycle: str
    setting: str
    with_theta: bool
    levels: list[dict[str, Any]] = field(default_factory=list)
    fuel: Extrapolation | None = None
    dp: Extrapolation | None = None

    def to_json(self) -> dict[str, Any]:
        """JSON-ready: per level the forward run's ``fuel_g``, ``penalty_g``, ``objective_g``
        and the DP's ``dp_objective_g`` (J_0; ``dp_fuel_g`` is its deprecated alias); per
        figure (``fuel_g``, ``dp_objective_g``) its :class:`Extrapolation`."""
        fuel, dp = self.fuel.to_dict(), self.dp.to_dict()
        for i, lv in enumerate(self.levels):
            lv["fuel_error_g"] = fuel["error_estimate"][i]
            lv["dp_objective_error_g"] = dp["error_estimate"][i]
            ext = fuel["extrapolated"]
            lv["fuel_minus_extrapolated_pct"] = (None if ext is None or lv["fuel_g"] is None
                                                 else round(100.0 * (lv["fuel_g"] - ext) / ext, 4))
        return {"cycle": self.cycle, "setting": self.setting, "with_theta": self.with_theta,
                "levels": self.levels, "fuel_g": fuel, "dp_objective_g": dp,
                "dp_fuel_g": dp,  # deprecated alias of dp_objective_g (one version; docs/DP.md)
                "asymptotic": {"fuel_g": fuel["asymptotic"], "dp_objective_g": dp["asymptotic"]},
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
    from mhems_offline.dp.memory import check_memory
    from mhems_offline.dp.solver import solve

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
            "states_per_stage": int(p.states_per_stage), "fuel_g": s["fuel_g"], "penalty_g": s["penalty_g"],
            "objective_g": s["objective_g"], "dp_objective_g": s["dp_objective_g"],
            "interpolation_gap_g": s["interpolation_gap_g"],
            "dp_fuel_g": s["dp_objective_g"],  # deprecated alias of dp_objective_g (one version)
            "infeasible_steps": s["infeasible_steps"], "success": s["success"], "solve_s": s["solve_s"],
            "warmup_s": s["warmup_s"], "energy_balance_rel": s["energy_balance_rel"],
        })
        if progress is not None:
            progress(lv + 1, levels)
    nan = float("nan")
    out.fuel = richardson([nan if lv["fuel_g"] is None else lv["fuel_g"] for lv in out.levels])
    out.dp = richardson([nan if lv["dp_objective_g"] is None else lv["dp_objective_g"] for lv in out.levels])
    return out


def report_table(out: dict[str, Any]) -> str:
    """The Markdown table of ``ConvergenceResult.to_json()`` (for ``--report-into``)."""
    f = lambda x, nd, u="": "-" if x is None else f"{x:.{nd}f}{u}"  # noqa: E731
    L = ["| level | E_r step | theta step | states/stage | fuel | penalties | objective | J_0 | GCI (fuel) "
         "| fuel vs extrapolated | infeasible | solve |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for lv in out["levels"]:
        L.append(f"| {lv['level']}{' (default)' if lv['level'] == 0 else ''} | {f(lv['energy_step_j'], 0, ' J')} "
                 f"| {f(lv['temp_step_k'], 2, ' K')} | {lv['states_per_stage']:,} | {f(lv['fuel_g'], 2, ' g')} "
                 f"| {f(lv['penalty_g'], 2, ' g')} | {f(lv['objective_g'], 2, ' g')} | {f(lv['dp_objective_g'], 2, ' g')} "
                 f"| {f(lv['fuel_error_g'], 3, ' g')} | {f(lv['fuel_minus_extrapolated_pct'], 3, ' %')} "
                 f"| {lv['infeasible_steps']} | {f(lv['solve_s'], 1, ' s')} |")
    L.append("")
    for what, key in (("Forward fuel", "fuel_g"), ("J_0 (the DP's objective)", "dp_objective_g")):
        e = out[key]
        if e["asymptotic"] is False:
            L.append(f"{what}: observed order {f(e['observed_order'], 2)}, **not in the asymptotic range** "
                     f"(outside [{ORDER_RANGE[0]:g}, {ORDER_RANGE[1]:g}]): no extrapolated value, no GCI; the "
                     f"finest level's difference is {f(e['finest_difference'], 3, ' g')}.")
        else:
            L.append(f"{what}: observed order {f(e['observed_order'], 2)}"
                     f"{' (assumed)' if e['order_assumed'] else ''}, extrapolated {f(e['extrapolated'], 2, ' g')}.")
        L.append("")
    return "\n".join(L).rstrip() + "\n"
