"""The fuel-drivability trade-off: DP solves over a range of comfort constraints.

``run_tradeoff`` solves one cycle and setting for every combination of a per-start penalty
(g of fuel-equivalent charged in the DP's objective for each step that leaves mode 1: the
entries phi_pre = 1 -> phi = 2, 3 of ``modes.switch_penalty_g``) and, optionally, minimum
engine-off / engine-on times, every other comfort constraint as in the plant parameters.
The parameters' own per-start penalty joins the sweep (marked ``default``), so the
defaults show on the front. Each point reports the forward-simulated fuel (penalties
excluded) and the drivability figures (``mhems.drivability``); the Pareto front is the set of points that no other point
beats in both fuel and engine starts. A reference point without any comfort constraint
(the DP's free optimum) is solved too, so that each point's fuel cost is stated.

``mhems tradeoff --cycle NAME --setting SETTING [--penalties 0,1,2,5,10]
[--off-dwells S,...] [--on-dwells S,...] [--json] [--plot FILE.png]``.
"""

from __future__ import annotations

import itertools
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from mhems_offline.dp.comfort import with_start_penalty, without_comfort
from mhems_offline.dp.problem import DPProblem, comfort_dict

DEFAULT_PENALTIES_G = (0.0, 1.0, 2.0, 5.0, 10.0)


def pareto_front(points: Sequence[tuple[float, float]]) -> list[int]:
    """Indices of the points (fuel, engine starts) that no other point dominates (as low or
    lower in both and lower in one), in order of increasing fuel; NaN points are left out."""
    ok = [i for i, (f, s) in enumerate(points) if math.isfinite(f) and math.isfinite(s)]
    front = []
    for i in ok:
        fi, si = points[i]
        if not any((points[j][0] <= fi and points[j][1] <= si) and (points[j][0] < fi or points[j][1] < si)
                   for j in ok if j != i):
            front.append(i)
    return sorted(front, key=lambda i: (points[i][0], points[i][1]))


@dataclass
class TradeoffResult:
    cycle: str
    setting: str
    with_theta: bool
    points: list[dict[str, Any]]
    reference: dict[str, Any]
    defaults: dict[str, Any]
    wall_s: float
    pareto: list[int] = field(default_factory=list)

    @property
    def infeasible(self) -> bool:
        return any(p["infeasible_steps"] or not p["success"] for p in [*self.points, self.reference])

    def to_json(self) -> dict[str, Any]:
        return {"cycle": self.cycle, "setting": self.setting, "with_theta": self.with_theta,
                "swept": "per-start penalty (phi_pre 1 -> 2, 3) [g] x engine-off x engine-on minimum [s]",
                "defaults": self.defaults, "reference": self.reference, "points": self.points,
                "pareto": self.pareto, "infeasible": self.infeasible, "wall_s": round(self.wall_s, 3)}


def _point(res, **extra: Any) -> dict[str, Any]:
    s = res.summary()
    keys = ("fuel_g", "fuel_l_per_100km", "dp_fuel_g", "engine_starts", "engine_starts_per_km", "mode_switches",
            "min_engine_on_s", "min_engine_off_s", "infeasible_steps", "success", "solve_s", "phi_pre_classes")
    return {**extra, **{k: s[k] for k in keys}}


def run_tradeoff(problem: DPProblem, penalties_g: Sequence[float] = DEFAULT_PENALTIES_G, *,
                 off_dwells_s: Sequence[float] | None = None, on_dwells_s: Sequence[float] | None = None,
                 progress: Callable[[int, int], None] | None = None) -> TradeoffResult:
    """Solve ``problem`` for every (penalty, engine-off minimum, engine-on minimum), and once
    without any comfort constraint (the reference).

    ``off_dwells_s`` / ``on_dwells_s`` None: the plant parameters' own value only.

    Raises
    ------
    ProblemError, ParameterError
        Before the first solve, for a combination the DP cannot take (memory, dwell too long).
    """
    from mhems.errors import ParameterError
    from mhems.params import DWELL_MAX_S
    from mhems_offline.dp.memory import check_memory
    from mhems_offline.dp.solver import solve

    base = problem.params
    md = base.modes
    offs = list(off_dwells_s) if off_dwells_s is not None else [md.engine_off_min_s]
    ons = list(on_dwells_s) if on_dwells_s is not None else [md.engine_on_min_s]
    for name, vals, lo in (("penalties", penalties_g, 0.0), ("off-dwells", offs, 0.0), ("on-dwells", ons, 0.0)):
        for v in vals:
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= lo):
                raise ParameterError(f"--{name}: values must be finite and >= 0, got {v!r}")
            if name != "penalties" and v > DWELL_MAX_S:
                raise ParameterError(f"--{name}: at most {DWELL_MAX_S:g} s, got {v!r}")
    pen0 = md.switch_penalty_g[0]
    default_g = float(pen0[1]) if pen0[1] == pen0[2] and math.isfinite(pen0[1]) else None
    pens = [float(g) for g in penalties_g]
    if default_g is not None and default_g not in pens:
        pens.append(default_g)
    pens.sort()
    combos = list(itertools.product(pens, offs, ons))
    probs = []
    for g, off, on in combos:
        p = with_start_penalty(base, g, engine_off_min_s=off, engine_on_min_s=on)
        q = DPProblem(problem.cycle, problem.setting, p, problem.grids, problem.with_theta)
        check_memory(q)  # refuse before the first solve, not after many
        probs.append(((g, off, on), q))
    ref_prob = DPProblem(problem.cycle, problem.setting, without_comfort(base), problem.grids, problem.with_theta)
    t0 = time.perf_counter()
    total = len(probs) + 1
    ref = _point(solve(ref_prob), penalty_g=None, engine_off_min_s=None, engine_on_min_s=None,
                 label="no comfort constraint")
    if progress:
        progress(1, total)
    points = []
    for i, ((g, off, on), q) in enumerate(probs):
        pt = _point(solve(q), penalty_g=float(g), engine_off_min_s=float(off), engine_on_min_s=float(on))
        pt["default"] = (g == default_g and off == md.engine_off_min_s and on == md.engine_on_min_s)
        pt["label"] = (f"{g:g} g/start" + (f", off >= {off:g} s" if off else "") + (f", on >= {on:g} s" if on else "")
                       + (" (default)" if pt["default"] else ""))
        f0 = ref["fuel_g"]
        pt["fuel_cost_g"] = None if f0 is None or pt["fuel_g"] is None else round(pt["fuel_g"] - f0, 4)
        pt["fuel_cost_pct"] = None if not f0 or pt["fuel_g"] is None else round(100.0 * (pt["fuel_g"] - f0) / f0, 4)
        points.append(pt)
        if progress:
            progress(i + 2, total)
    nan = float("nan")
    front = pareto_front([(nan if p["fuel_g"] is None or p["infeasible_steps"] else p["fuel_g"],
                           nan if p["engine_starts"] is None else float(p["engine_starts"])) for p in points])
    for i, p in enumerate(points):
        p["pareto"] = i in front
    return TradeoffResult(problem.cycle.name, problem.setting.name, problem.with_theta, points, ref,
                          comfort_dict(base), time.perf_counter() - t0, front)


def plot_tradeoff(path: str | os.PathLike, res: TradeoffResult) -> Path:
    """PNG of fuel against engine starts, the Pareto front joined, the reference marked
    (written to a temporary name, then renamed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, ax = plt.subplots(figsize=(7.5, 5))
    pts = [p for p in res.points if p["fuel_g"] is not None]
    ax.scatter([p["fuel_g"] for p in pts], [p["engine_starts"] for p in pts], c="tab:blue", zorder=3,
               label="comfort constraints")
    # the dwell times every point shares go to the title; points closer than 2 % of the axes
    # share one label
    dwell = {(p["engine_off_min_s"], p["engine_on_min_s"]) for p in pts}
    common = ""
    if len(dwell) == 1:
        off, on = dwell.pop()
        common = (f", off >= {off:g} s" if off else "") + (f", on >= {on:g} s" if on else "")
    xs = [p["fuel_g"] for p in pts] + ([res.reference["fuel_g"]] if res.reference["fuel_g"] is not None else [])
    ys = [p["engine_starts"] for p in pts] + [res.reference["engine_starts"] or 0]
    dx = max(max(xs) - min(xs), 1e-9) * 0.02 if xs else 1.0
    dy = max(max(ys) - min(ys), 1e-9) * 0.02 if ys else 1.0
    groups: list[tuple[float, float, list[str]]] = []
    for p in pts:
        name = p["label"].replace(common, "") if common else p["label"]
        for g in groups:
            if abs(g[0] - p["fuel_g"]) <= dx and abs(g[1] - p["engine_starts"]) <= dy:
                g[2].append(name)
                break
        else:
            groups.append((p["fuel_g"], p["engine_starts"], [name]))
    for fuel, starts, names in groups:
        ax.annotate(", ".join(names), (fuel, starts), textcoords="offset points", xytext=(5, 4), fontsize=7)
    front = [res.points[i] for i in res.pareto]
    if front:
        ax.plot([p["fuel_g"] for p in front], [p["engine_starts"] for p in front], "-", c="tab:blue", lw=1,
                label="Pareto front")
    r = res.reference
    if r["fuel_g"] is not None:
        ax.scatter([r["fuel_g"]], [r["engine_starts"]], marker="x", c="tab:red", zorder=3, s=50,
                   label=f"no comfort constraint ({r['engine_starts']} starts)")
    dflt = [p for p in pts if p.get("default")]
    if dflt:
        ax.scatter([p["fuel_g"] for p in dflt], [p["engine_starts"] for p in dflt], marker="*", s=160,
                   c="tab:orange", zorder=4, label="the parameters' defaults")
    ax.margins(x=0.18, y=0.08)  # room for the labels
    ax.set_xlabel("fuel (forward simulation) [g]")
    ax.set_ylabel("engine starts [-]")
    ax.set_title(f"{res.cycle}, {res.setting}: fuel against engine starts\n(per-start penalty{common}; other "
                 f"constraints as in the parameters)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    from mhems.atomic import atomic_path

    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with atomic_path(path, fsync=False) as tmp:  # an old PNG survives a failed write
            fig.savefig(tmp, dpi=110, format="png")
    finally:
        plt.close(fig)
    return path
