"""Reproduction of the paper's Section VI: 4 settings x 5 public cycles, plus without theta.

One DP solve serves both starts of a powertrain (the backward sweep does not depend on
x(0)): per cycle there are three solves, hybrid with theta (-> hybrid-cold, hybrid-warm),
conventional with theta (-> conventional-cold, conventional-warm) and the hybrid warm model
without theta, whose policy is run on the cold plant from the cold start. The solves run in
parallel processes (one numba thread each when several run at once).

With comfort constraints in the plant parameters (``modes``: switch penalties, minimum
engine-on / -off times, forbidden modes; docs/DP.md sec. 7) the hybrid runs with theta are
solved a second time without any (the "free" runs, at the table's grids only), so that the
table states what the constraints cost in fuel, the drivability they buy (engine starts,
mode switches, shortest engine-on / -off times) and the savings with and without them
beside the paper's. The conventional car never switches modes: its runs are the same.

Outputs (``run_paper``): ``results.csv``, ``results.md`` (ours beside the paper's figures),
``fig6.png`` and ``fig7.png``.
"""

from __future__ import annotations

import csv
import json
import math
import multiprocessing as mp
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mhems.atomic import atomic_open, atomic_path
from mhems.cycles import MISSING, PAPER_CYCLES, load_cycle
from mhems.params import load_plant_params
from mhems.settings import get_setting

#: The paper's Section VI figures (DESIGN.md sec. 4), shown beside ours.
PAPER = {
    "cold_increase_conventional_pct": "5.0 - 12.0 %",
    "cold_increase_hybrid_pct": "8.9 - 29.4 %",
    "saving_warm_pct": "20.2 - 40.6 % (urban EHV, JC08, CADC 32.6 - 40.6 %; NEDC, FTP-75, WLTP 20.2 - 24.8 %)",
    "saving_cold_pct": "14.7 - 31.4 %",
    "saving_lost_points": "3.5 - 9.2 points",
    "warmup_hybrid_vs_conventional": "about 30 % longer (NEDC)",
    "engine_only_s": "about 160 s (NEDC, hybrid cold)",
    "no_theta_extra_pct": "negligible",
}
PAPER_URBAN = ("jc08", "cadc_urban")  # with the missing EHV: the paper's urban cycles
LABELS = {"nedc": "NEDC", "ftp75": "FTP-75", "jc08": "JC08", "wltc_class3b_lmh": "WLTP l+m+h",
          "cadc_urban": "CADC urban", "ehv": "EHV"}
SETTINGS = ("conventional-cold", "conventional-warm", "hybrid-cold", "hybrid-warm")


@dataclass
class Task:
    cycle: str
    powertrain: str
    with_theta: bool
    settings: tuple[str, ...]
    cost: float = 0.0
    grids: Any = None  # the task's own grids (a coarser level of the error estimate), else the run's
    level: int = 0     # 0: the table's grids; l > 0: E and theta steps 2^l times coarser
    comfort: bool = True  # False: every comfort constraint off (the free runs)


@dataclass
class PaperResult:
    runs: list[dict[str, Any]]
    per_cycle: list[dict[str, Any]]
    overall: dict[str, Any]
    wall_s: float
    files: dict[str, str] = field(default_factory=dict)
    error_runs: list[dict[str, Any]] = field(default_factory=list)  # the coarser grids' runs
    grids_note: str = ""
    free_runs: list[dict[str, Any]] = field(default_factory=list)  # hybrid runs without comfort constraints
    comfort: dict[str, Any] = field(default_factory=dict)  # the constraints of the table's runs

    def to_json(self) -> dict[str, Any]:
        return {"runs": self.runs, "per_cycle": self.per_cycle, "overall": self.overall,
                "paper": PAPER, "wall_s": round(self.wall_s, 3), "files": self.files,
                "comfort": self.comfort, "free_runs": self.free_runs,
                "infeasible_runs": self.infeasible_runs(), "feasible": not self.infeasible_runs()}

    def infeasible_runs(self) -> list[str]:
        """The table's runs (and the free runs) with a step where no control was feasible
        ("cycle setting[, no theta][, no comfort constraints]")."""
        return [f"{r['cycle']} {r['setting']}{'' if r['with_theta'] else ', no theta'}"
                f"{'' if r.get('comfort', 'default') == 'default' else ', no comfort constraints'}"
                for r in [*self.runs, *self.free_runs] if r.get("infeasible_steps")]


def error_grids(grids, levels: int) -> list:
    """Grids with the E and theta steps 2, 4, ... times coarser (as many of ``levels`` as divide
    the ranges), for the discretisation error of the table's figures."""
    out = []
    for lv in range(1, levels + 1):
        f = float(2 ** lv)
        try:
            out.append(grids.with_steps(float(np.diff(grids.energy_j[:2])[0]) * f if grids.energy_j.size > 1 else None,
                                        float(np.diff(grids.temp_c[:2])[0]) * f if grids.temp_c.size > 1 else None))
        except Exception:  # a range that is not a whole number of the coarser steps: stop there
            break
    return out


def _tasks(cycles: tuple[str, ...], grids, levels: int = 0, free: bool = False) -> list[Task]:
    out = []
    for lv, g in enumerate([grids] + error_grids(grids, levels)):
        n_e, n_t, n_s = g.energy_j.size, g.temp_c.size, g.sigma.size
        for c in cycles:
            n = load_cycle(c).n_steps
            out.append(Task(c, "hybrid", True, ("hybrid-cold", "hybrid-warm"), n * n_e * n_t * (n_s + 2) * 2, g, lv))
            out.append(Task(c, "conventional", True, ("conventional-cold", "conventional-warm"), n * n_t, g, lv))
            out.append(Task(c, "hybrid", False, ("hybrid-cold",), n * n_e * (n_s + 2) * 2, g, lv))
            if free and lv == 0:
                out.append(Task(c, "hybrid", True, ("hybrid-cold", "hybrid-warm"), n * n_e * n_t * (n_s + 2) * 2,
                                g, lv, comfort=False))
    return sorted(out, key=lambda t: -t.cost)  # longest first: better load balance


def has_comfort(params) -> bool:
    """True when ``params`` have any comfort constraint (a penalty, a dwell time, a rule)."""
    md = params.modes
    return (any(x != 0.0 for row in md.switch_penalty_g for x in row) or md.engine_on_min_s > 0.0
            or md.engine_off_min_s > 0.0
            or any(x is not None and math.isfinite(x) for x in (md.mode1_speed_max_kmh, md.switch_accel_max_m_s2)))


def _trace(tr) -> dict[str, list]:
    return {"t": tr.cycle.time_s[:-1].tolist(), "v_kmh": (tr.cycle.step_speed_m_s * 3.6).tolist(),
            "mode": tr.mode.tolist(), "sigma": tr.sigma.tolist(),
            "e_kj": (tr.rotor_energy_j[:-1] / 1000.0).tolist(), "theta_c": tr.temp_powertrain_c[:-1].tolist()}


def _worker_init(threads: int) -> None:
    import numba

    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))


def _run_task(task: Task, params_path: str | None, grids, store_cache: bool, want_traces: bool) -> list[dict]:
    """Solve one task; one record per setting (summary + optional NEDC trace)."""
    from mhems_offline import cache
    from mhems_offline.problem import DPProblem
    from mhems_offline.solver import solve
    from mhems_offline.tradeoff import without_comfort

    params = load_plant_params(params_path)
    if not task.comfort:
        params = without_comfort(params)
    cycle = load_cycle(task.cycle)
    grids = task.grids if task.grids is not None else grids
    store_cache = store_cache and task.level == 0 and task.comfort
    want_traces = want_traces and task.level == 0 and task.comfort
    first = DPProblem(cycle, get_setting(task.settings[0]), params, grids, task.with_theta)
    res0 = solve(first)
    out = []
    out_res = []
    for name in task.settings:
        res = res0 if name == task.settings[0] else res0.for_setting(get_setting(name))
        out_res.append(res)
        rec = res.summary()
        rec["grid_level"] = task.level
        rec["comfort"] = "default" if task.comfort else "none"
        tr = res.trajectory
        rec["engine_only_s"] = _first_rotor_traction_s(tr)
        rec["first_engine_off_s"] = _first_engine_off_s(tr)
        if store_cache:
            p = cache.store(res)
            rec["policy_file"] = str(p)
            rec["policy_bytes"] = p.stat().st_size
        if want_traces and task.with_theta and task.cycle == "nedc":
            rec["trace"] = _trace(tr)
        out.append(rec)
    if task.powertrain == "hybrid" and task.with_theta and len(out) == 2:
        # does the cold start's E_r join the warm start's trajectory? (Fig. 7, Sec. VI-B)
        e_cold = res0.trajectory.rotor_energy_j
        e_warm = out_res[-1].trajectory.rotor_energy_j if out_res else None
        if e_warm is not None:
            n0 = min(300, e_cold.size - 1)
            out[0]["e_mean_abs_diff_vs_warm_kj"] = float(np.mean(np.abs(e_cold[n0:] - e_warm[n0:])) / 1000.0)
    return out


def _first_rotor_traction_s(tr) -> float | None:
    """First time the rotor helps propel the car (mode 1 with traction, or mode 2) [s].

    Mode 1 at standstill is only "engine off" (start-stop), not flywheel driving, so it
    does not count: this is the end of the paper's "engine driving only" phase (Fig. 7).
    """
    m = np.asarray(tr.mode)
    hit = np.flatnonzero(((m == 1) & (tr.signals["p_wheel_w"] > 0.0)) | (m == 2))
    return float(tr.cycle.time_s[hit[0]]) if hit.size else None


def _first_engine_off_s(tr) -> float | None:
    """First time the engine is off (mode 1, standstill included) [s]."""
    hit = np.flatnonzero(np.asarray(tr.mode) == 1)
    return float(tr.cycle.time_s[hit[0]]) if hit.size else None


def _pct(a: float | None, b: float | None) -> float | None:
    """100 (a - b) / b."""
    if a is None or b is None or not b:
        return None
    return 100.0 * (a - b) / b


def _saving(conv: float | None, hyb: float | None) -> float | None:
    """100 (conventional - hybrid) / conventional."""
    if conv is None or hyb is None or not conv:
        return None
    return 100.0 * (conv - hyb) / conv


DRIVABILITY = ("engine_starts", "engine_starts_per_km", "mode_switches", "min_engine_on_s", "min_engine_off_s")


def cycle_stops(cycle) -> int:
    """Stops of a cycle: standstill periods entered from motion (the initial one not counted)."""
    v = np.asarray(cycle.speed_kmh) < 0.1
    return int(np.count_nonzero(v[1:] & ~v[:-1]))


def _derive(runs: list[dict], cycles: tuple[str, ...], n_steps: dict[str, int],
            free_runs: list[dict] | None = None, n_stops: dict[str, int] | None = None) -> tuple[list[dict], dict]:
    """Per-cycle figures (``cycles``: the cycles' names, as in the runs) and their ranges;
    with ``free_runs`` (the hybrid runs without comfort constraints) also the constraints'
    fuel cost, the drivability with and without them, and the savings without them."""
    by = {(r["cycle"], r["setting"], r["with_theta"]): r for r in runs}
    free = {(r["cycle"], r["setting"]): r for r in (free_runs or [])}
    rows = []
    for c in cycles:
        f = {s: by.get((c, s, True), {}).get("fuel_g") for s in SETTINGS}
        nt = by.get((c, "hybrid-cold", False), {})
        w = {s: by.get((c, s, True), {}).get("warmup_s") for s in SETTINGS}
        row = {
            "cycle": c, **{f"fuel_g[{s}]": f[s] for s in SETTINGS},
            **{f"l_per_100km[{s}]": by.get((c, s, True), {}).get("fuel_l_per_100km") for s in SETTINGS},
            "cold_increase_conventional_pct": _pct(f["conventional-cold"], f["conventional-warm"]),
            "cold_increase_hybrid_pct": _pct(f["hybrid-cold"], f["hybrid-warm"]),
            # fuel saving of the hybrid = (conventional - hybrid) / conventional
            "saving_warm_pct": _saving(f["conventional-warm"], f["hybrid-warm"]),
            "saving_cold_pct": _saving(f["conventional-cold"], f["hybrid-cold"]),
            **{f"warmup_s[{s}]": w[s] for s in ("conventional-cold", "hybrid-cold")},
            "warmup_hybrid_vs_conventional_pct": _pct(w["hybrid-cold"], w["conventional-cold"]),
            "engine_only_s": by.get((c, "hybrid-cold", True), {}).get("engine_only_s"),
            "first_engine_off_s": by.get((c, "hybrid-cold", True), {}).get("first_engine_off_s"),
            "infeasible_steps": sum(int(r.get("infeasible_steps") or 0) for r in runs if r["cycle"] == c),
            "e_mean_abs_diff_vs_warm_kj": by.get((c, "hybrid-cold", True), {}).get("e_mean_abs_diff_vs_warm_kj"),
            "n_steps": n_steps[c], "n_stops": (n_stops or {}).get(c),
            "fuel_g[hybrid-cold, no theta]": nt.get("fuel_g"),
            "no_theta_extra_pct": _pct(nt.get("fuel_g"), f["hybrid-cold"]),
            "no_theta_extra_vs_dp_pct": _pct(nt.get("fuel_g"), by.get((c, "hybrid-cold", True), {}).get("dp_fuel_g")),
        }
        if row["saving_warm_pct"] is not None and row["saving_cold_pct"] is not None:
            row["saving_lost_points"] = row["saving_warm_pct"] - row["saving_cold_pct"]
        else:
            row["saving_lost_points"] = None
        for s in ("hybrid-cold", "hybrid-warm"):
            run = by.get((c, s, True), {})
            fr = free.get((c, s)) or run  # no free runs: the constraints are none, the runs are free
            for k in DRIVABILITY:
                row[f"{k}[{s}]"] = run.get(k)
                row[f"{k}[{s}, free]"] = fr.get(k)
            row[f"fuel_g[{s}, free]"] = fr.get("fuel_g")
            row[f"comfort_cost_g[{s}]"] = (None if run.get("fuel_g") is None or fr.get("fuel_g") is None
                                           else run["fuel_g"] - fr["fuel_g"])
            row[f"comfort_cost_pct[{s}]"] = _pct(run.get("fuel_g"), fr.get("fuel_g"))
        row["saving_warm_pct_free"] = _saving(f["conventional-warm"], row["fuel_g[hybrid-warm, free]"])
        row["saving_cold_pct_free"] = _saving(f["conventional-cold"], row["fuel_g[hybrid-cold, free]"])
        rows.append(row)

    def rng(key: str, sub: tuple[str, ...] | None = None) -> list[float] | None:
        v = [r[key] for r in rows if r.get(key) is not None and (sub is None or r["cycle"] in sub)]
        return [min(v), max(v)] if v else None

    overall = {k: rng(k) for k in FIGURES}
    overall["saving_warm_pct_urban"] = rng("saving_warm_pct", PAPER_URBAN)
    overall["saving_warm_pct_other"] = rng("saving_warm_pct", tuple(c for c in cycles if c not in PAPER_URBAN))
    for k in ("saving_warm_pct_free", "saving_cold_pct_free", "comfort_cost_pct[hybrid-cold]",
              "comfort_cost_pct[hybrid-warm]", "engine_starts_per_km[hybrid-cold]",
              "engine_starts_per_km[hybrid-cold, free]"):
        overall[k] = rng(k)
    overall["saving_warm_pct_free_urban"] = rng("saving_warm_pct_free", PAPER_URBAN)
    overall["saving_warm_pct_free_other"] = rng("saving_warm_pct_free",
                                                tuple(c for c in cycles if c not in PAPER_URBAN))
    return rows, overall


#: Per-cycle figures of the table (the ranges of ``overall``), each with a discretisation error.
FIGURES = ("cold_increase_conventional_pct", "cold_increase_hybrid_pct", "saving_warm_pct", "saving_cold_pct",
           "saving_lost_points", "no_theta_extra_pct", "warmup_hybrid_vs_conventional_pct")
ERROR_KEYS = tuple(f"fuel_g[{s}]" for s in SETTINGS) + ("fuel_g[hybrid-cold, no theta]",) + FIGURES


def add_errors(rows: list[dict], coarse_rows: list[dict]) -> None:
    """``<key>_err``: the discretisation error of each figure at the table's grids, estimated
    from the grids with E and theta steps twice as coarse. The convergence study (``mhems
    converge``, docs/DP.md) finds first order in the grid step, so the error of the finer
    figure is |f_h - f_2h| / (2^1 - 1) = |f_h - f_2h|."""
    by = {r["cycle"]: r for r in coarse_rows}
    for r in rows:
        c = by.get(r["cycle"])
        for k in ERROR_KEYS:
            a, b = r.get(k), (c or {}).get(k)
            r[f"{k}_err"] = None if a is None or b is None else abs(a - b)


def _pm(x: Any, err: Any, nd: int = 1, unit: str = "") -> str:
    if err is None or x is None:
        return _fmt(x, nd, unit)
    return f"{_fmt(x, nd)} ± {err:.{nd}f}{unit}"


def _fmt(x: Any, nd: int = 1, unit: str = "") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{nd}f}{unit}"


def _warm(x: float | None, row: dict) -> str:
    return f"not reached in {row['n_steps']} s" if x is None else f"{x:.0f} s"


def _fmt_rng(r: list[float] | None, nd: int = 1, unit: str = " %") -> str:
    return "-" if r is None else f"{r[0]:.{nd}f} - {r[1]:.{nd}f}{unit}"


def write_csv(path: Path, runs: list[dict]) -> None:
    cols = ["cycle", "setting", "powertrain", "with_theta", "comfort", "fuel_g", "fuel_l_per_100km", "dp_model",
            "dp_fuel_g", "forward_minus_dp_pct", "warmup_s", "engine_only_s", *DRIVABILITY, "solve_s",
            "states_per_stage", "controls", "feasible", "infeasible_steps", "infeasible_at", "dead_states",
            "energy_balance_rel", "lookup", "distance_km", "grid_level"]
    with atomic_open(path, "w", newline="") as f:  # an old results.csv survives a failure
        w = csv.writer(f)
        w.writerow(cols)
        for r in runs:
            w.writerow(["" if r.get(c) is None else r.get(c) for c in cols])
        for m in MISSING:
            w.writerow([m] + ["not public"] + [""] * (len(cols) - 2))


def write_markdown(path: Path, res: PaperResult, cycles: tuple[str, ...]) -> None:
    rows, ov = res.per_cycle, res.overall
    bad = res.infeasible_runs()
    L = ["# Paper reproduction (Section VI)", "",
         "Fuel from the forward simulation of each DP policy on its plant (the DP's own optimum is in "
         "results.csv as `dp_fuel_g`). Our plant stands in for the paper's unpublished model [24], so the "
         "numbers differ; the directions are what must hold (docs/DP.md).", "",
         (f"**{len(bad)} run(s) have infeasible steps and do not meet the cycle's demand: {', '.join(bad)}.**"
          if bad else "Every run met the cycle's demand in every step (no infeasible step)."), "",
         (f"Grids: {res.grids_note}. ± is the discretisation error of each figure at these grids, "
          f"estimated from grids twice as coarse (first order, `mhems converge`)." if res.grids_note else ""), "",
         f"Comfort constraints (hybrid): {_comfort_text(res.comfort)} (the runs without them: section "
         f"\"Comfort constraints and drivability\").", "",
         "## Fuel per run", "",
         "| cycle | conv. cold | conv. warm | hybrid cold | hybrid warm | hybrid cold, no theta |",
         "|---|---|---|---|---|---|"]
    inf = {(r["cycle"], r["setting"], r["with_theta"]): r.get("infeasible_steps") or 0 for r in res.runs}
    for r in rows:
        cells = []
        for s in SETTINGS:
            n_inf = inf.get((r["cycle"], s, True), 0)
            cells.append(f"{_pm(r[f'fuel_g[{s}]'], r.get(f'fuel_g[{s}]_err'))} g / {_fmt(r[f'l_per_100km[{s}]'], 2)} l"
                         + (f" **INFEASIBLE ({n_inf} steps)**" if n_inf else ""))
        nt = r["fuel_g[hybrid-cold, no theta]"]
        n_inf = inf.get((r["cycle"], "hybrid-cold", False), 0)
        cells.append(f"{_pm(nt, r.get('fuel_g[hybrid-cold, no theta]_err'))} g"
                     + (f" **INFEASIBLE ({n_inf} steps)**" if n_inf else ""))
        L.append(f"| {LABELS.get(r['cycle'], r['cycle'])} | " + " | ".join(cells) + " |")
    for m in MISSING:
        L.append(f"| {LABELS.get(m, m)} | not public | not public | not public | not public | not public |")
    L += ["", "## Figures beside the paper's", "",
          "| cycle | cold increase conv. | cold increase hybrid | saving warm | saving cold | saving lost "
          "| warm-up conv. cold | warm-up hybrid cold | hybrid vs conv. warm-up | first flywheel traction (hybrid cold) "
          "| no-theta extra fuel |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        e = lambda k, nd=1, u=" %": _pm(r[k], r.get(f"{k}_err"), nd, u)  # noqa: E731
        L.append(f"| {LABELS.get(r['cycle'], r['cycle'])} | {e('cold_increase_conventional_pct')} "
                 f"| {e('cold_increase_hybrid_pct')} | {e('saving_warm_pct')} "
                 f"| {e('saving_cold_pct')} | {e('saving_lost_points', 1, ' pt')} "
                 f"| {_warm(r['warmup_s[conventional-cold]'], r)} | {_warm(r['warmup_s[hybrid-cold]'], r)} "
                 f"| {_fmt(r['warmup_hybrid_vs_conventional_pct'], 0, ' %')} | {_fmt(r['engine_only_s'], 0, ' s')} "
                 f"| {e('no_theta_extra_pct', 2)} |")
    for m in MISSING:
        L.append(f"| {LABELS.get(m, m)} | " + " | ".join(["not public"] * 10) + " |")
    L += _comfort_markdown(res, rows, ov)
    L += ["", "| figure | ours | paper |", "|---|---|---|",
          f"| cold-start fuel increase, conventional | {_fmt_rng(ov['cold_increase_conventional_pct'])} "
          f"| {PAPER['cold_increase_conventional_pct']} |",
          f"| cold-start fuel increase, hybrid | {_fmt_rng(ov['cold_increase_hybrid_pct'])} "
          f"| {PAPER['cold_increase_hybrid_pct']} |",
          f"| fuel saving, warm start | {_fmt_rng(ov['saving_warm_pct'])} (JC08, CADC "
          f"{_fmt_rng(ov['saving_warm_pct_urban'])}; others {_fmt_rng(ov['saving_warm_pct_other'])}) "
          f"| {PAPER['saving_warm_pct']} |",
          f"| fuel saving, cold start | {_fmt_rng(ov['saving_cold_pct'])} | {PAPER['saving_cold_pct']} |",
          f"| saving lost by the cold start | {_fmt_rng(ov['saving_lost_points'], 1, ' points')} "
          f"| {PAPER['saving_lost_points']} |",
          f"| warm-up time, hybrid vs conventional | {_fmt_rng(ov['warmup_hybrid_vs_conventional_pct'], 0)} "
          f"longer | {PAPER['warmup_hybrid_vs_conventional']} |"]
    nedc = next((r for r in rows if r["cycle"] == "nedc"), None)
    if nedc:
        L.append(f"| hybrid cold NEDC: engine driving only until (first flywheel traction) "
                 f"| {_fmt(nedc['engine_only_s'], 0, ' s')} | {PAPER['engine_only_s']} |")
        L.append(f"| hybrid cold NEDC: E_r joins the warm-start trajectory (mean abs. difference after 300 s) "
                 f"| {_fmt(nedc['e_mean_abs_diff_vs_warm_kj'], 1, ' kJ')} of 150 kJ | converges (Fig. 7) |")
    if nedc:
        L.append(f"| hybrid cold NEDC: first engine-off (mode 1, standstill included) "
                 f"| {_fmt(nedc['first_engine_off_s'], 0, ' s')} | - |")
    nt_rows = [r for r in rows if r.get("no_theta_extra_pct") is not None]
    nt_detail = "; ".join(f"{LABELS.get(r['cycle'], r['cycle'])} {_pm(r['no_theta_extra_pct'], r.get('no_theta_extra_pct_err'), 2, ' %')}"
                          for r in nt_rows)
    L += [f"| EMS without theta: extra fuel on the cold plant | {_fmt_rng(ov['no_theta_extra_pct'], 3)} "
          f"({nt_detail}) | {PAPER['no_theta_extra_pct']} |", "",
          f"EHV ({MISSING.get('ehv', 'missing')}): not public, not reproduced.", "",
          f"Wall time of all solves: {res.wall_s:.1f} s.", ""]
    with atomic_open(path, "w") as f:
        f.write("\n".join(L))


def _comfort_text(c: dict[str, Any]) -> str:
    """The comfort constraints of ``comfort_dict`` in words."""
    if not c:
        return "none"
    pen = c["switch_penalty_g"]
    start = {pen[0][1], pen[0][2]}
    others = [(i, j, pen[i][j]) for i in range(3) for j in range(3) if i != j and not (i == 0 and j > 0)
              and pen[i][j] not in (0.0, None)]
    parts = []
    if start != {0.0}:
        parts.append("engine start (phi_pre 1 -> 2, 3) " + " / ".join(f"{x:g}" if x != "inf" else "forbidden"
                                                                      for x in sorted(start, key=str)) + " g")
    parts += [f"switch {i + 1} -> {j + 1} {x if x == 'inf' else f'{x:g} g'}" for i, j, x in others]
    if c["engine_on_min_s"]:
        parts.append(f"engine on >= {c['engine_on_min_s']:g} s")
    if c["engine_off_min_s"]:
        parts.append(f"engine off >= {c['engine_off_min_s']:g} s")
    if c["mode1_speed_max_kmh"] is not None:
        parts.append(f"no mode 1 above {c['mode1_speed_max_kmh']:g} km/h")
    if c["switch_accel_max_m_s2"] is not None:
        parts.append(f"no switch above {c['switch_accel_max_m_s2']:g} m/s2")
    return "; ".join(parts) or "none"


def _comfort_markdown(res: "PaperResult", rows: list[dict], ov: dict) -> list[str]:
    """The drivability table and the savings with and without the comfort constraints."""
    L = ["", "## Comfort constraints and drivability", "",
         f"Comfort constraints of the runs above (params/plant.yaml `modes`, assumed; docs/DP.md sec. 7): "
         f"**{_comfort_text(res.comfort)}**. \"free\": the same hybrid runs without any comfort constraint. "
         f"Engine start = a step that leaves mode 1; on / off = the shortest complete engine-on / engine-off "
         f"interval. Fuel cost = fuel with the constraints - fuel without (forward simulations).", "",
         "| cycle | stops | engine starts, hybrid cold (free) | per km (free) | mode switches (free) "
         "| shortest on / off [s] (free) | fuel cost, hybrid cold | fuel cost, hybrid warm |",
         "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        k = "hybrid-cold"
        d = lambda key, nd=0: (f"{_fmt(r.get(f'{key}[{k}]'), nd)} ({_fmt(r.get(f'{key}[{k}, free]'), nd)})")  # noqa: E731
        onoff = (f"{_fmt(r.get(f'min_engine_on_s[{k}]'), 0)} / {_fmt(r.get(f'min_engine_off_s[{k}]'), 0)} "
                 f"({_fmt(r.get(f'min_engine_on_s[{k}, free]'), 0)} / {_fmt(r.get(f'min_engine_off_s[{k}, free]'), 0)})")
        cost = lambda s: (f"{_fmt(r.get(f'comfort_cost_g[{s}]'), 1)} g ({_fmt(r.get(f'comfort_cost_pct[{s}]'), 1, ' %')})")  # noqa: E731
        L.append(f"| {LABELS.get(r['cycle'], r['cycle'])} | {_fmt(r.get('n_stops'), 0)} | {d('engine_starts')} "
                 f"| {d('engine_starts_per_km', 2)} | {d('mode_switches')} | {onoff} | {cost('hybrid-cold')} "
                 f"| {cost('hybrid-warm')} |")
    L += ["", "| figure | ours, with the comfort constraints | ours, free (none) | paper |", "|---|---|---|---|",
          f"| fuel saving, warm start | {_fmt_rng(ov['saving_warm_pct'])} (JC08, CADC "
          f"{_fmt_rng(ov['saving_warm_pct_urban'])}; others {_fmt_rng(ov['saving_warm_pct_other'])}) "
          f"| {_fmt_rng(ov.get('saving_warm_pct_free'))} (JC08, CADC {_fmt_rng(ov.get('saving_warm_pct_free_urban'))}; "
          f"others {_fmt_rng(ov.get('saving_warm_pct_free_other'))}) | {PAPER['saving_warm_pct']} |",
          f"| fuel saving, cold start | {_fmt_rng(ov['saving_cold_pct'])} | {_fmt_rng(ov.get('saving_cold_pct_free'))} "
          f"| {PAPER['saving_cold_pct']} |",
          f"| fuel cost of the comfort constraints, hybrid cold / warm "
          f"| {_fmt_rng(ov.get('comfort_cost_pct[hybrid-cold]'))} / {_fmt_rng(ov.get('comfort_cost_pct[hybrid-warm]'))} "
          f"| - | - (the paper's DP has constraints of [24], unpublished) |",
          f"| engine starts per km, hybrid cold | {_fmt_rng(ov.get('engine_starts_per_km[hybrid-cold]'), 2, '')} "
          f"| {_fmt_rng(ov.get('engine_starts_per_km[hybrid-cold, free]'), 2, '')} | - |"]
    return L


def plot_fig6(path: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["cycle"] for r in rows] + list(MISSING)
    x = np.arange(len(names))
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    wd = 0.2
    for i, s in enumerate(SETTINGS):
        vals = [r[f"l_per_100km[{s}]"] or 0.0 for r in rows] + [0.0] * len(MISSING)
        ax1.bar(x + (i - 1.5) * wd, vals, wd, label=s)
    ax1.set_ylabel("fuel [l/100 km]")
    ax1.legend(fontsize=8, ncol=2)
    for i, key, lab in ((0, "saving_warm_pct", "warm start"), (1, "saving_cold_pct", "cold start")):
        vals = [r[key] or 0.0 for r in rows] + [0.0] * len(MISSING)
        ax2.bar(x + (i - 0.5) * 0.35, vals, 0.35, label=lab)
    ax2.set_ylabel("fuel saving of the hybrid [%]")
    ax2.legend(fontsize=8)
    for j, m in enumerate(MISSING):
        for ax in (ax1, ax2):
            ax.text(len(rows) + j, 0.5 * (ax.get_ylim()[1]), "not public", ha="center", rotation=90, fontsize=8)
    ax2.set_xticks(x, [LABELS.get(n, n) for n in names])
    fig.suptitle("Fig. 6: cold-start impact on fuel (top) and on the fuel saving potential (bottom)")
    fig.tight_layout()
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110, format="png")  # the temporary name does not end in .png
    finally:
        plt.close(fig)


def plot_fig7(path: Path, traces: dict[str, dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(5, 1, figsize=(10, 10), sharex=True)
    keys = (("v_kmh", "v [km/h]"), ("mode", "phi [-]"), ("sigma", "sigma [-]"), ("e_kj", "E_r [kJ]"),
            ("theta_c", "theta_p [C]"))
    styles = {"hybrid-cold": "-", "hybrid-warm": "--", "conventional-cold": ":"}
    for name, tr in traces.items():
        for ax, (k, lab) in zip(axes, keys):
            if k == "v_kmh" and name != next(iter(traces)):
                continue
            if k in ("e_kj", "sigma", "mode") and name.startswith("conventional") and k != "mode":
                continue
            y = np.asarray(tr[k], dtype=float)
            if k == "sigma":
                y = np.where(np.asarray(tr["mode"]) == 2, y, np.nan)
            ax.plot(tr["t"], y, styles.get(name, "-"), lw=1, label=name, drawstyle="steps-post" if k == "mode" else None)
            ax.set_ylabel(lab)
    axes[1].legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("t [s]")
    fig.suptitle("Fig. 7: NEDC, DP-optimal EMS (sigma shown in mode 2 only)")
    fig.tight_layout()
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
    finally:
        plt.close(fig)


def run_paper(out_dir: str | os.PathLike, *, jobs: int | None = None, params_path: str | None = None,
              grids=None, cycles: tuple[str, ...] = PAPER_CYCLES, store_cache: bool = True,
              progress: Callable[[int, int], None] | None = None, error_levels: int = 0,
              client=None) -> PaperResult:
    """Run the reproduction and write results.csv, results.md, fig6.png, fig7.png into ``out_dir``.

    Parameters
    ----------
    out_dir
        Output directory (created).
    jobs
        Parallel solver processes (default: the number of cores). With several, each uses
        ``cores // jobs`` numba threads; with 1 the solves run here with every thread.
    params_path, grids
        Plant parameter YAML and DP grids (defaults: params/plant.yaml, params/dp.yaml).
    cycles
        Cycles to run (default the paper's five public ones).
    store_cache
        Also store every policy in the policy cache (``mhems_offline.cache``).
    progress
        ``progress(tasks_done, tasks_total)``.
    error_levels
        Solve every run again on grids with E and theta steps 2x (and 4x, ...) coarser, for the
        discretisation error of each figure (``<key>_err`` in ``per_cycle``; 0: none).
    client
        A ``distributed.Client`` (``mhems_offline.executor.dask_client``): the solves run as
        its tasks instead of in a local process pool (``jobs`` is then ignored).

    Raises
    ------
    CycleError, ParameterError, ProblemError
        Before any solve starts, for a bad cycle, parameter or grid.
    """
    from mhems_offline.problem import DPProblem, comfort_dict, load_dp_grids

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    grids = grids if grids is not None else load_dp_grids()
    params = load_plant_params(params_path)
    for c in cycles:  # fail before the pool starts
        cy = load_cycle(c)
        for s in SETTINGS:
            DPProblem(cy, get_setting(s), params, grids, True)
    free = has_comfort(params)  # the free runs differ from the table's only when there are constraints
    tasks = _tasks(tuple(cycles), grids, error_levels, free=free)
    cores = os.cpu_count() or 1
    jobs = max(1, min(jobs or cores, len(tasks)))
    t0 = time.perf_counter()
    runs: list[dict] = []
    if progress:
        progress(0, len(tasks))
    if client is not None:
        from distributed import as_completed

        from mhems_offline.executor import call_with_threads

        pending = [client.submit(call_with_threads, _run_task, t, params_path, grids, store_cache, True,
                                 priority=len(tasks) - i, pure=False) for i, t in enumerate(tasks)]
        for i, f in enumerate(as_completed(pending, loop=client.loop)):
            runs += f.result()
            if progress:
                progress(i + 1, len(tasks))
    elif jobs == 1:
        for i, t in enumerate(tasks):
            runs += _run_task(t, params_path, grids, store_cache, True)
            if progress:
                progress(i + 1, len(tasks))
    else:
        ctx = mp.get_context("spawn")  # numba's thread pool is not fork-safe
        with ctx.Pool(jobs, initializer=_worker_init, initargs=(max(1, cores // jobs),)) as pool:
            pending = [pool.apply_async(_run_task, (t, params_path, grids, store_cache, True)) for t in tasks]
            for i, p in enumerate(pending):
                runs += p.get()
                if progress:
                    progress(i + 1, len(tasks))
    wall = time.perf_counter() - t0
    traces = {r["setting"]: r.pop("trace") for r in runs if "trace" in r}
    loaded = [load_cycle(c) for c in cycles]  # names or CSV paths -> the names the runs carry
    names = tuple(c.name for c in loaded)
    n_steps = {c.name: c.n_steps for c in loaded}
    order = {c: i for i, c in enumerate(names)}
    runs.sort(key=lambda r: (r["grid_level"], order[r["cycle"]], not r["with_theta"], SETTINGS.index(r["setting"])))
    coarse = [r for r in runs if r["grid_level"] == 1]
    free_runs = [r for r in runs if r["grid_level"] == 0 and r["comfort"] == "none"]
    runs = [r for r in runs if r["grid_level"] == 0 and r["comfort"] == "default"]
    n_stops = {c.name: cycle_stops(c) for c in loaded}
    rows, overall = _derive(runs, names, n_steps, free_runs, n_stops)
    if coarse:
        add_errors(rows, _derive(coarse, names, n_steps)[0])
    g = grids.to_dict()
    note = (f"E_r step {g['energy_j']['step']:g} J, theta step {g['temp_c']['step']:g} K, sigma step "
            f"{g['sigma']['step']:g}")
    res = PaperResult(runs, rows, overall, wall, error_runs=coarse, grids_note=note, free_runs=free_runs,
                      comfort=comfort_dict(params))
    files = {"csv": out / "results.csv", "md": out / "results.md", "fig6": out / "fig6.png", "fig7": out / "fig7.png"}
    write_csv(files["csv"], runs + free_runs)
    write_markdown(files["md"], res, names)
    plot_fig6(files["fig6"], rows)
    sel = {k: traces[k] for k in ("hybrid-cold", "hybrid-warm", "conventional-cold") if k in traces}
    if sel:
        plot_fig7(files["fig7"], sel)
    else:
        files.pop("fig7")
    res.files = {k: str(v) for k, v in files.items()}
    with atomic_open(out / "results.json", "w") as f:
        f.write(json.dumps(res.to_json(), indent=2))
    return res
