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

Names (every JSON, table and CSV): ``fuel_g`` is the forward run's fuel; ``penalty_g`` the
comfort penalties that run incurred; ``objective_g`` their sum; ``dp_objective_g`` the DP's
J_0 (``dp_fuel_g``: its deprecated alias); ``interpolation_gap_g`` = objective_g -
dp_objective_g. Every percentage compares like with like (:func:`pct_above` refuses a fuel
against an objective).

Two more run families beside the table's: a warm start with an empty rotor
(``hybrid-warm-empty``, as in sweeps/flywheel_capacity.yaml), which splits the saving lost by
the cold start into a rotor part and a temperature part; and the hybrid runs with the Fig. 7
rule (``modes.flywheel_engage_min_j``) toggled, so that results.md reports the paper's
figures and the Fig. 7 start with the rule on and off.

Outputs (``run_paper``): ``results.csv``, ``results.md`` (ours beside the paper's figures),
``results.json``, ``fig6.png`` and ``fig7.png``.
"""

from __future__ import annotations

import csv
import math
import multiprocessing as mp
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mhems import strict_json
from mhems.atomic import atomic_open, atomic_path
from mhems.cycles import MISSING, PAPER_CYCLES, load_cycle
from mhems.params import load_plant_params
from mhems.settings import Setting, get_setting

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
#: The paper's end of "engine driving only" on the cold NEDC [s] (Sec. VI-B, Fig. 7).
PAPER_ENGINE_ONLY_S = 160.0
#: The Fig. 7 rule's value for the "rule on" runs when params/plant.yaml has it off
#: (``modes.flywheel_engage_min_j`` = 0): assumed, to match the paper's Fig. 7 (docs/DP.md sec. 5).
FIG7_ENGAGE_MIN_J = 30000.0
#: A warm start with an empty, idling rotor (as sweeps/flywheel_capacity.yaml defines it):
#: against hybrid-warm it prices the 75 kJ Table II puts in the rotor, against hybrid-cold the
#: temperature alone.
WARM_EMPTY = Setting("hybrid-warm-empty", "hybrid", 3, 0.0, "operating")


def setting_of(name: str) -> Setting:
    """A Table II setting, or :data:`WARM_EMPTY` by its name."""
    return WARM_EMPTY if name == WARM_EMPTY.name else get_setting(name)


@dataclass(frozen=True)
class Figure:
    """A figure in grams with its basis: ``"fuel"`` (the forward run's fuel) or
    ``"objective"`` (fuel + comfort penalties, or the DP's J_0)."""

    value: float | None
    basis: str


def fuel(x: float | None) -> Figure:
    """``x`` [g] as a fuel figure."""
    return Figure(x, "fuel")


def objective(x: float | None) -> Figure:
    """``x`` [g] as an objective figure (fuel + penalties, or J_0)."""
    return Figure(x, "objective")


def _same_basis(a: Figure, b: Figure, what: str) -> None:
    if not (isinstance(a, Figure) and isinstance(b, Figure)):
        raise TypeError(f"{what}: takes two Figure values (fuel(x) or objective(x)), got "
                        f"{type(a).__name__} and {type(b).__name__}")
    if a.basis != b.basis:
        raise TypeError(f"{what}: a {a.basis} figure compared with a {b.basis} figure: compare like with like")


def pct_above(a: Figure, b: Figure) -> float | None:
    """100 (a - b) / b for two figures of the same basis (None if either is unknown).

    Raises
    ------
    TypeError
        If ``a`` and ``b`` are not both :class:`Figure` of one basis (a fuel against an
        objective is a bug in the caller, not bad input).
    """
    _same_basis(a, b, "pct_above")
    return _pct(a.value, b.value)


def saving_pct(conv: Figure, hyb: Figure) -> float | None:
    """The hybrid's saving 100 (conventional - hybrid) / conventional, same basis (fuel).

    Raises
    ------
    TypeError
        As :func:`pct_above`.
    """
    _same_basis(conv, hyb, "saving_pct")
    return _saving(conv.value, hyb.value)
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
    engage_min_j: float | None = None  # the Fig. 7 rule's value for this task (None: the parameters')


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
    rule_runs: list[dict[str, Any]] = field(default_factory=list)  # hybrid runs with the Fig. 7 rule toggled
    rule: dict[str, Any] = field(default_factory=dict)  # the Fig. 7 rule of the table's runs and of rule_runs
    rule_per_cycle: list[dict[str, Any]] = field(default_factory=list)  # per_cycle of the toggled runs
    rule_overall: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"runs": self.runs, "per_cycle": self.per_cycle, "overall": self.overall,
                "paper": PAPER, "wall_s": round(self.wall_s, 3), "files": self.files,
                "comfort": self.comfort, "free_runs": self.free_runs, "fig7_rule": self.rule,
                "rule_runs": self.rule_runs, "rule_per_cycle": self.rule_per_cycle,
                "rule_overall": self.rule_overall,
                "infeasible_runs": self.infeasible_runs(), "feasible": not self.infeasible_runs()}

    def infeasible_runs(self) -> list[str]:
        """The table's runs (and the free runs) with a step where no control was feasible
        ("cycle setting[, no theta][, no comfort constraints]")."""
        return [f"{r['cycle']} {r['setting']}{'' if r['with_theta'] else ', no theta'}"
                f"{'' if r.get('comfort', 'default') == 'default' else ', no comfort constraints'}"
                f"{'' if r.get('rule') in (None, 'default') else ', Fig. 7 rule toggled'}"
                for r in [*self.runs, *self.free_runs, *self.rule_runs] if r.get("infeasible_steps")]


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


HYBRID_SETTINGS = ("hybrid-cold", "hybrid-warm", WARM_EMPTY.name)


def _tasks(cycles: tuple[str, ...], grids, levels: int = 0, free: bool = False,
           rule_toggle: float | None = None) -> list[Task]:
    """The solves: per grid level and cycle the hybrid (both starts and the empty-rotor warm
    start), the conventional car and the no-theta hybrid; at the table's grids also the free
    hybrid runs (``free``) and the hybrid with the Fig. 7 rule at ``rule_toggle`` (not None)."""
    out = []
    for lv, g in enumerate([grids] + error_grids(grids, levels)):
        n_e, n_t, n_s = g.energy_j.size, g.temp_c.size, g.sigma.size
        for c in cycles:
            n = load_cycle(c).n_steps
            out.append(Task(c, "hybrid", True, HYBRID_SETTINGS, n * n_e * n_t * (n_s + 2) * 2, g, lv))
            out.append(Task(c, "conventional", True, ("conventional-cold", "conventional-warm"), n * n_t, g, lv))
            out.append(Task(c, "hybrid", False, ("hybrid-cold",), n * n_e * (n_s + 2) * 2, g, lv))
            if free and lv == 0:
                out.append(Task(c, "hybrid", True, ("hybrid-cold", "hybrid-warm"), n * n_e * n_t * (n_s + 2) * 2,
                                g, lv, comfort=False))
            if rule_toggle is not None and lv == 0:
                out.append(Task(c, "hybrid", True, HYBRID_SETTINGS, n * n_e * n_t * (n_s + 2) * 2, g, lv,
                                engage_min_j=rule_toggle))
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
    toggled = task.engage_min_j is not None
    if toggled:
        params = with_engage_min(params, task.engage_min_j)
    cycle = load_cycle(task.cycle)
    grids = task.grids if task.grids is not None else grids
    store_cache = store_cache and task.level == 0 and task.comfort and not toggled
    want_traces = want_traces and task.level == 0 and task.comfort and not toggled
    first = DPProblem(cycle, setting_of(task.settings[0]), params, grids, task.with_theta)
    res0 = solve(first)
    out = []
    out_res = []
    for name in task.settings:
        res = res0 if name == task.settings[0] else res0.for_setting(setting_of(name))
        out_res.append(res)
        rec = res.summary()
        rec["grid_level"] = task.level
        rec["comfort"] = "default" if task.comfort else "none"
        rec["rule"] = "toggled" if toggled else "default"
        rec["engage_min_j"] = float(params.modes.flywheel_engage_min_j)
        tr = res.trajectory
        rec["engine_only_s"] = _first_rotor_traction_s(tr)
        rec["first_engine_off_s"] = _first_engine_off_s(tr)
        rec["engine_driving_until_s"] = _engine_driving_until_s(tr)
        if store_cache and name != WARM_EMPTY.name:  # not a Table II setting: nothing will look it up
            p = cache.store(res)
            rec["policy_file"] = str(p)
            rec["policy_bytes"] = p.stat().st_size
        if want_traces and task.with_theta and task.cycle == "nedc":
            rec["trace"] = _trace(tr)
        out.append(rec)
    if task.powertrain == "hybrid" and task.with_theta and len(out) >= 2:
        # does the cold start's E_r join the warm start's trajectory? (Fig. 7, Sec. VI-B)
        e_cold = res0.trajectory.rotor_energy_j
        e_warm = out_res[1].trajectory.rotor_energy_j
        if e_warm is not None:
            n0 = min(300, e_cold.size - 1)
            out[0]["e_mean_abs_diff_vs_warm_kj"] = float(np.mean(np.abs(e_cold[n0:] - e_warm[n0:])) / 1000.0)
    return out


def with_engage_min(params, reserve_j: float):
    """``params`` with the Fig. 7 rule ``modes.flywheel_engage_min_j`` set to ``reserve_j``."""
    import dataclasses

    return dataclasses.replace(params, modes=dataclasses.replace(params.modes, flywheel_engage_min_j=float(reserve_j)))


def rule_toggle_value(params) -> float:
    """The Fig. 7 rule's value of the toggled runs: :data:`FIG7_ENGAGE_MIN_J` when the
    parameters have it off, 0 (off) when they have it on."""
    return FIG7_ENGAGE_MIN_J if params.modes.flywheel_engage_min_j == 0.0 else 0.0


def _first_rotor_traction_s(tr) -> float | None:
    """First time the rotor helps propel the car (mode 1 with traction, or mode 2) [s].

    Mode 1 at standstill is only "engine off" (start-stop), not flywheel driving, so it
    does not count: this is the end of the paper's "engine driving only" phase (Fig. 7).
    """
    m = np.asarray(tr.mode)
    hit = np.flatnonzero(((m == 1) & (tr.signals["p_wheel_w"] > 0.0)) | (m == 2))
    return float(tr.cycle.time_s[hit[0]]) if hit.size else None


def _engine_driving_until_s(tr) -> float | None:
    """First time the mode is not engine driving (mode 3) [s]: the end of the paper's
    "restricted to engine driving" (Sec. VI-B); None if the run never leaves mode 3."""
    hit = np.flatnonzero(np.asarray(tr.mode) != 3)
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
        f = {s: fuel(by.get((c, s, True), {}).get("fuel_g")) for s in (*SETTINGS, WARM_EMPTY.name)}
        nt = by.get((c, "hybrid-cold", False), {})
        hc = by.get((c, "hybrid-cold", True), {})
        w = {s: by.get((c, s, True), {}).get("warmup_s") for s in SETTINGS}
        row = {
            "cycle": c, **{f"fuel_g[{s}]": f[s].value for s in (*SETTINGS, WARM_EMPTY.name)},
            **{f"l_per_100km[{s}]": by.get((c, s, True), {}).get("fuel_l_per_100km") for s in SETTINGS},
            # the hybrid-cold run's objective beside its fuel: penalties and J_0 on their own keys
            **{f"{k}[hybrid-cold]": hc.get(k) for k in ("penalty_g", "objective_g", "dp_objective_g",
                                                         "interpolation_gap_g")},
            "cold_increase_conventional_pct": pct_above(f["conventional-cold"], f["conventional-warm"]),
            "cold_increase_hybrid_pct": pct_above(f["hybrid-cold"], f["hybrid-warm"]),
            # fuel saving of the hybrid = (conventional - hybrid) / conventional
            "saving_warm_pct": saving_pct(f["conventional-warm"], f["hybrid-warm"]),
            "saving_cold_pct": saving_pct(f["conventional-cold"], f["hybrid-cold"]),
            # the warm start with an empty rotor: the saving without Table II's E_max / 2
            "saving_warm_empty_pct": saving_pct(f["conventional-warm"], f[WARM_EMPTY.name]),
            **{f"warmup_s[{s}]": w[s] for s in ("conventional-cold", "hybrid-cold")},
            "warmup_hybrid_vs_conventional_pct": _pct(w["hybrid-cold"], w["conventional-cold"]),
            "engine_only_s": by.get((c, "hybrid-cold", True), {}).get("engine_only_s"),
            "first_engine_off_s": by.get((c, "hybrid-cold", True), {}).get("first_engine_off_s"),
            "engine_driving_until_s": by.get((c, "hybrid-cold", True), {}).get("engine_driving_until_s"),
            "infeasible_steps": sum(int(r.get("infeasible_steps") or 0) for r in runs if r["cycle"] == c),
            "e_mean_abs_diff_vs_warm_kj": by.get((c, "hybrid-cold", True), {}).get("e_mean_abs_diff_vs_warm_kj"),
            "n_steps": n_steps[c], "n_stops": (n_stops or {}).get(c),
            "fuel_g[hybrid-cold, no theta]": nt.get("fuel_g"),
            "objective_g[hybrid-cold, no theta]": nt.get("objective_g"),
            "engine_starts[hybrid-cold, no theta]": nt.get("engine_starts"),
            # the no-theta EMS's cost, in fuel (its fuel against the 3-state run's fuel) and in the
            # DP's objective (fuel + penalties against fuel + penalties, and against J_0)
            "no_theta_extra_pct": pct_above(fuel(nt.get("fuel_g")), f["hybrid-cold"]),
            "no_theta_extra_objective_pct": pct_above(objective(nt.get("objective_g")),
                                                      objective(hc.get("objective_g"))),
            "no_theta_extra_vs_dp_pct": pct_above(objective(nt.get("objective_g")),
                                                  objective(hc.get("dp_objective_g"))),
        }
        if row["saving_warm_pct"] is not None and row["saving_cold_pct"] is not None:
            row["saving_lost_points"] = row["saving_warm_pct"] - row["saving_cold_pct"]
        else:
            row["saving_lost_points"] = None
        # the saving lost, split: the rotor's initial energy (warm - warm with an empty rotor)
        # plus the temperature (warm with an empty rotor - cold); the two add up to the whole
        we = row["saving_warm_empty_pct"]
        row["saving_lost_rotor_points"] = (None if we is None or row["saving_warm_pct"] is None
                                           else row["saving_warm_pct"] - we)
        row["saving_lost_temperature_points"] = (None if we is None or row["saving_cold_pct"] is None
                                                 else we - row["saving_cold_pct"])
        row["first_traction_s"] = row["engine_only_s"]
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
        row["saving_warm_pct_free"] = saving_pct(f["conventional-warm"], fuel(row["fuel_g[hybrid-warm, free]"]))
        row["saving_cold_pct_free"] = saving_pct(f["conventional-cold"], fuel(row["fuel_g[hybrid-cold, free]"]))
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
           "saving_lost_points", "no_theta_extra_pct", "no_theta_extra_objective_pct", "no_theta_extra_vs_dp_pct",
           "warmup_hybrid_vs_conventional_pct", "saving_warm_empty_pct", "saving_lost_rotor_points",
           "saving_lost_temperature_points")
ERROR_KEYS = (tuple(f"fuel_g[{s}]" for s in (*SETTINGS, WARM_EMPTY.name))
              + ("fuel_g[hybrid-cold, no theta]", "objective_g[hybrid-cold, no theta]", "objective_g[hybrid-cold]")
              + FIGURES)


def add_errors(rows: list[dict], *coarse: list[dict]) -> None:
    """``<key>_err`` and ``<key>_err_basis``: the discretisation error of each figure at the
    table's grids, from the same figure on grids with E and theta steps 2x (and 4x, ...)
    coarser (``coarse``: their rows, finest first), by the rule of ``mhems converge``
    (:func:`mhems_offline.converge.error_estimate`): with one coarser level first order is
    assumed (|f_h - f_2h|); with two, the observed order from f_h, f_2h, f_4h gives
    |f_h - f_2h| / (2^p - 1) when it lies in [0.5, 4], else the sequence is not in the
    asymptotic range and the ± is the finest difference |f_h - f_2h|."""
    from mhems_offline.converge import error_estimate

    by = [{r["cycle"]: r for r in c} for c in coarse]
    for r in rows:
        for k in ERROR_KEYS:
            seq = [r.get(k)] + [(b.get(r["cycle"]) or {}).get(k) for b in by]
            r[f"{k}_err"], r[f"{k}_err_basis"] = error_estimate(seq)


def _pm(x: Any, err: Any, nd: int = 1, unit: str = "", basis: str = "") -> str:
    """``x ± err unit``; ``*`` after the error when it is a finest difference of a sequence not
    in the asymptotic range (``basis``, :func:`mhems_offline.converge.error_estimate`)."""
    if err is None or x is None:
        return _fmt(x, nd, unit)
    star = "*" if basis.startswith("not in") else ""
    return f"{_fmt(x, nd)} ± {err:.{nd}f}{star}{unit}"


def _fmt(x: Any, nd: int = 1, unit: str = "") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{nd}f}{unit}"


def _warm(x: float | None, row: dict) -> str:
    return f"not reached in {row['n_steps']} s" if x is None else f"{x:.0f} s"


def _fmt_rng(r: list[float] | None, nd: int = 1, unit: str = " %") -> str:
    return "-" if r is None else f"{r[0]:.{nd}f} - {r[1]:.{nd}f}{unit}"


def write_csv(path: Path, runs: list[dict]) -> None:
    cols = ["cycle", "setting", "powertrain", "with_theta", "comfort", "engage_min_j", "fuel_g", "fuel_l_per_100km",
            "penalty_g", "objective_g", "dp_model", "dp_objective_g", "interpolation_gap_g", "interpolation_gap_pct",
            "warmup_s", "engine_only_s", "first_engine_off_s", *DRIVABILITY, "solve_s",
            "states_per_stage", "controls", "feasible", "infeasible_steps", "infeasible_at", "dead_states",
            "energy_balance_rel", "lookup", "distance_km", "grid_level"]
    with atomic_open(path, "w", newline="") as f:  # an old results.csv survives a failure
        w = csv.writer(f)
        w.writerow(cols)
        for r in runs:
            w.writerow(["" if r.get(c) is None else r.get(c) for c in cols])
        for m in MISSING:
            w.writerow([m] + ["not public"] + [""] * (len(cols) - 2))


def _fuel_lines(res: PaperResult) -> list[str]:
    """The fuel of every run of the table (with its ±)."""
    rows = res.per_cycle
    L = ["", "## Fuel per run", "",
         "| cycle | conv. cold | conv. warm | hybrid cold | hybrid warm | hybrid cold, no theta |",
         "|---|---|---|---|---|---|"]
    inf = {(r["cycle"], r["setting"], r["with_theta"]): r.get("infeasible_steps") or 0 for r in res.runs}
    for r in rows:
        cells = []
        for s in SETTINGS:
            n_inf = inf.get((r["cycle"], s, True), 0)
            cells.append(f"{_pm(r[f'fuel_g[{s}]'], r.get(f'fuel_g[{s}]_err'), basis=r.get(f'fuel_g[{s}]_err_basis', ''))} g"
                         f" / {_fmt(r[f'l_per_100km[{s}]'], 2)} l"
                         + (f" **INFEASIBLE ({n_inf} steps)**" if n_inf else ""))
        nt = r["fuel_g[hybrid-cold, no theta]"]
        n_inf = inf.get((r["cycle"], "hybrid-cold", False), 0)
        nk = "fuel_g[hybrid-cold, no theta]"
        cells.append(f"{_pm(nt, r.get(f'{nk}_err'), basis=r.get(f'{nk}_err_basis', ''))} g"
                     + (f" **INFEASIBLE ({n_inf} steps)**" if n_inf else ""))
        L.append(f"| {LABELS.get(r['cycle'], r['cycle'])} | " + " | ".join(cells) + " |")
    for m in MISSING:
        L.append(f"| {LABELS.get(m, m)} | not public | not public | not public | not public | not public |")
    return L


def _per_cycle_lines(rows: list[dict]) -> list[str]:
    """The per-cycle figures beside the paper's."""
    L: list[str] = []
    L += ["", "## Figures beside the paper's", "",
          "| cycle | cold increase conv. | cold increase hybrid | saving warm | saving cold | saving lost "
          "| warm-up conv. cold | warm-up hybrid cold | hybrid vs conv. warm-up | first flywheel traction (hybrid cold) "
          "| no-theta extra fuel |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        e = lambda k, nd=1, u=" %": _pm(r[k], r.get(f"{k}_err"), nd, u, r.get(f"{k}_err_basis", ""))  # noqa: E731
        L.append(f"| {LABELS.get(r['cycle'], r['cycle'])} | {e('cold_increase_conventional_pct')} "
                 f"| {e('cold_increase_hybrid_pct')} | {e('saving_warm_pct')} "
                 f"| {e('saving_cold_pct')} | {e('saving_lost_points', 1, ' pt')} "
                 f"| {_warm(r['warmup_s[conventional-cold]'], r)} | {_warm(r['warmup_s[hybrid-cold]'], r)} "
                 f"| {_fmt(r['warmup_hybrid_vs_conventional_pct'], 0, ' %')} | {_fmt(r['engine_only_s'], 0, ' s')} "
                 f"| {e('no_theta_extra_pct', 2)} |")
    for m in MISSING:
        L.append(f"| {LABELS.get(m, m)} | " + " | ".join(["not public"] * 10) + " |")
    return L


def _overall_lines(res: PaperResult, rows: list[dict], ov: dict) -> list[str]:
    """The ranges over the cycles beside the paper's figures."""
    L: list[str] = []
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
    L += [f"| EMS without theta: extra fuel on the cold plant (fuel vs fuel) | {_fmt_rng(ov['no_theta_extra_pct'], 2)} "
          f"| {PAPER['no_theta_extra_pct']} |",
          f"| EMS without theta: extra objective (fuel + penalties vs fuel + penalties) "
          f"| {_fmt_rng(ov['no_theta_extra_objective_pct'], 2)} | {PAPER['no_theta_extra_pct']} |"]
    return L


def write_markdown(path: Path, res: PaperResult, cycles: tuple[str, ...]) -> None:
    rows, ov = res.per_cycle, res.overall
    bad = res.infeasible_runs()
    L = ["# Paper reproduction (Section VI)", "",
         "Fuel (`fuel_g`) from the forward simulation of each DP policy on its plant, comfort penalties "
         "excluded. The DP minimises an objective, fuel + comfort penalties: results.csv has per run the "
         "penalties (`penalty_g`), the objective (`objective_g`), the DP's J_0 (`dp_objective_g`) and "
         "their difference (`interpolation_gap_g`). Every percentage compares a fuel with a fuel or an "
         "objective with an objective. Our plant stands in for the paper's unpublished model [24], so the "
         "numbers differ; the directions are what must hold (docs/DP.md).", "",
         (f"**{len(bad)} run(s) have infeasible steps and do not meet the cycle's demand: {', '.join(bad)}.**"
          if bad else "Every run met the cycle's demand in every step (no infeasible step)."), "",
         (f"Grids: {res.grids_note}. ± is the discretisation error of each figure at these grids, "
          f"estimated from grids twice as coarse by the rule of `mhems converge`: first order assumed with "
          f"one coarser level; with two, the observed order, or the finest difference marked * when the "
          f"sequence is not in the asymptotic range." if res.grids_note else ""), "",
         f"Comfort constraints (hybrid): {_comfort_text(res.comfort)} (the runs without them: section "
         f"\"Comfort constraints and drivability\").", ""]
    L += _fuel_lines(res) + _per_cycle_lines(rows) + _comfort_markdown(res, rows, ov) + _overall_lines(res, rows, ov)
    L += _objective_markdown(rows) + _no_theta_markdown(rows) + _saving_lost_markdown(rows, ov)
    L += _fig7_markdown(res, rows, ov)
    L += ["", f"EHV ({MISSING.get('ehv', 'missing')}): not public, not reproduced.", "",
          f"Wall time of all solves: {res.wall_s:.1f} s.", ""]
    with atomic_open(path, "w") as f:
        f.write("\n".join(L))


def _objective_markdown(rows: list[dict]) -> list[str]:
    """Fuel, penalties, objective and J_0 of the hybrid-cold runs, each in its own column."""
    L = ["", "## Fuel and objective (hybrid cold)", "",
         "fuel: the forward run's fuel; penalties: the comfort penalties it incurred; objective = fuel + "
         "penalties, what the DP minimises; J_0: the DP's optimum of the objective, interpolated on the "
         "grid; gap = objective - J_0.", "",
         "| cycle | fuel | penalties | objective | J_0 | gap |", "|---|---|---|---|---|---|"]
    for r in rows:
        k = lambda key: r.get(f"{key}[hybrid-cold]")  # noqa: E731
        L.append(f"| {LABELS.get(r['cycle'], r['cycle'])} | {_fmt(r.get('fuel_g[hybrid-cold]'), 2, ' g')} "
                 f"| {_fmt(k('penalty_g'), 2, ' g')} | {_fmt(k('objective_g'), 2, ' g')} "
                 f"| {_fmt(k('dp_objective_g'), 2, ' g')} | {_fmt(k('interpolation_gap_g'), 2, ' g')} |")
    return L


def _no_theta_markdown(rows: list[dict]) -> list[str]:
    """The no-theta EMS's cost on the cold plant in fuel and in objective, each with its ±."""
    L = ["", "## EMS without theta on the cold plant: in fuel and in objective", "",
         "fuel: the no-theta run's fuel against the 3-state run's fuel; objective: its fuel + penalties "
         "against the 3-state run's fuel + penalties; vs J_0: its objective against the 3-state DP's J_0 "
         "(both objectives). The no-theta EMS makes more engine starts, so its objective cost exceeds its "
         "fuel cost.", "",
         "| cycle | extra fuel | extra objective | objective vs J_0 | engine starts, 3-state / no theta |",
         "|---|---|---|---|---|"]
    for r in rows:
        e = lambda k: _pm(r.get(k), r.get(f"{k}_err"), 2, " %", r.get(f"{k}_err_basis", ""))  # noqa: E731
        L.append(f"| {LABELS.get(r['cycle'], r['cycle'])} | {e('no_theta_extra_pct')} "
                 f"| {e('no_theta_extra_objective_pct')} | {e('no_theta_extra_vs_dp_pct')} "
                 f"| {_fmt(r.get('engine_starts[hybrid-cold]'), 0)} / "
                 f"{_fmt(r.get('engine_starts[hybrid-cold, no theta]'), 0)} |")
    return L


def _saving_lost_markdown(rows: list[dict], ov: dict) -> list[str]:
    """The saving lost by the cold start as rotor part + temperature part."""
    L = ["", "## The saving lost by the cold start, split", "",
         f"Table II's warm start has E_max / 2 in the rotor, the cold start an empty one. A warm start "
         f"with an empty rotor (`{WARM_EMPTY.name}`) splits the loss: rotor part = saving warm - saving "
         f"warm with an empty rotor; temperature part = saving warm with an empty rotor - saving cold.", "",
         "| cycle | saving warm | saving warm, empty rotor | saving cold | lost | rotor part | temperature part |",
         "|---|---|---|---|---|---|---|"]
    for r in rows:
        e = lambda k, u=" %": _pm(r.get(k), r.get(f"{k}_err"), 1, u, r.get(f"{k}_err_basis", ""))  # noqa: E731
        L.append(f"| {LABELS.get(r['cycle'], r['cycle'])} | {e('saving_warm_pct')} | {e('saving_warm_empty_pct')} "
                 f"| {e('saving_cold_pct')} | {e('saving_lost_points', ' pt')} | {e('saving_lost_rotor_points', ' pt')} "
                 f"| {e('saving_lost_temperature_points', ' pt')} |")
    L.append(f"| range | | {_fmt_rng(ov.get('saving_warm_empty_pct'))} | | "
             f"{_fmt_rng(ov.get('saving_lost_points'), 1, ' pt')} | {_fmt_rng(ov.get('saving_lost_rotor_points'), 1, ' pt')} "
             f"| {_fmt_rng(ov.get('saving_lost_temperature_points'), 1, ' pt')} |")
    return L


def _fig7_markdown(res: "PaperResult", rows: list[dict], ov: dict) -> list[str]:
    """The Fig. 7 start per cycle and the paper's figures with the Fig. 7 rule on and off."""
    rule = res.rule or {}
    if not res.rule_per_cycle:
        return []
    tab = rule.get("table_j", 0.0)
    on_rows, off_rows = (rows, res.rule_per_cycle) if tab else (res.rule_per_cycle, rows)
    on_ov, off_ov = (ov, res.rule_overall) if tab else (res.rule_overall, ov)
    on_j = tab if tab else rule.get("toggled_j")
    L = ["", "## The Fig. 7 start: the flywheel engagement rule on and off", "",
         f"The rule (`{rule.get('key')}`, {rule.get('source')}): the flywheel clutch engages the rotor "
         f"for driving (a switch from engine driving, mode 3, to mode 1 or 2) only while it holds at least "
         f"{on_j / 1000.0:g} kJ; below, the rotor is charged by braking only. Off: no such rule. The tables "
         f"above are with the rule {'on' if tab else 'off'}. First engine-off: the "
         f"first step in mode 1 (standstill included); first flywheel traction: the first step where the "
         f"rotor drives the car (mode 1 with traction, or mode 2). Paper: engine driving only for about "
         f"the first {PAPER_ENGINE_ONLY_S:.0f} s of the cold NEDC.", "",
         "| cycle | engine driving (mode 3) until, off / on | first engine-off, off / on "
         "| first flywheel traction, off / on | paper | warm-up hybrid vs conv., off / on "
         "| fuel hybrid cold, off / on | fuel hybrid warm, off / on |",
         "|---|---|---|---|---|---|---|---|"]
    on_by = {r["cycle"]: r for r in on_rows}
    for r in off_rows:
        o = on_by.get(r["cycle"], {})
        both = lambda k, nd=0, u=" s": f"{_fmt(r.get(k), nd, u)} / {_fmt(o.get(k), nd, u)}"  # noqa: E731
        L.append(f"| {LABELS.get(r['cycle'], r['cycle'])} | {both('engine_driving_until_s')} | {both('first_engine_off_s')} "
                 f"| {both('first_traction_s')} | {f'{PAPER_ENGINE_ONLY_S:.0f} s' if r['cycle'] == 'nedc' else '-'} "
                 f"| {both('warmup_hybrid_vs_conventional_pct', 0, ' %')} | {both('fuel_g[hybrid-cold]', 1, ' g')} "
                 f"| {both('fuel_g[hybrid-warm]', 1, ' g')} |")
    L += ["", "| figure | rule off | rule on | paper |", "|---|---|---|---|"]
    for key, label, nd, unit in (("cold_increase_hybrid_pct", "cold-start fuel increase, hybrid", 1, " %"),
                                 ("saving_warm_pct", "fuel saving, warm start", 1, " %"),
                                 ("saving_cold_pct", "fuel saving, cold start", 1, " %"),
                                 ("saving_lost_points", "saving lost by the cold start", 1, " points"),
                                 ("saving_lost_rotor_points", "... of it the rotor part", 1, " points"),
                                 ("saving_lost_temperature_points", "... of it the temperature part", 1, " points"),
                                 ("warmup_hybrid_vs_conventional_pct", "warm-up, hybrid vs conventional (longer by)",
                                  0, " %")):
        paper = PAPER.get(key, PAPER.get(key.replace("_pct", "_pct"), "-"))
        if key == "warmup_hybrid_vs_conventional_pct":
            paper = PAPER["warmup_hybrid_vs_conventional"]
        elif key.startswith("saving_lost_") and key != "saving_lost_points":
            paper = "-"
        L.append(f"| {label} | {_fmt_rng(off_ov.get(key), nd, unit)} | {_fmt_rng(on_ov.get(key), nd, unit)} "
                 f"| {paper} |")
    return L


#: The blocks ``mhems paper --report-into FILE`` writes (FILE has the markers of those it wants:
#: ``mhems_offline.docs_report``), each a table of results.md.
REPORT_BLOCKS = ("paper-fuel", "paper-per-cycle", "paper-comfort", "paper-figures", "paper-objective",
                 "paper-no-theta", "paper-saving-lost", "paper-fig7", "readme-paper")


def _table_only(lines: list[str]) -> str:
    """``lines`` without their leading "## heading" (a doc has its own)."""
    out = list(lines)
    while out and (not out[0].strip() or out[0].startswith("## ")):
        out.pop(0)
    return "\n".join(out)


def report_blocks(res: PaperResult) -> dict[str, str]:
    """The tables of results.md by block name (:data:`REPORT_BLOCKS`), for the docs."""
    rows, ov = res.per_cycle, res.overall
    note = (f"Grids: {res.grids_note}; comfort constraints: {_comfort_text(res.comfort)}; Fig. 7 rule "
            f"`{(res.rule or {}).get('key', 'modes.flywheel_engage_min_j')}` = "
            f"{(res.rule or {}).get('table_j', 0.0) / 1000.0:g} kJ. Fuel: forward simulation, penalties excluded.")
    return {"paper-fuel": note + "\n\n" + _table_only(_fuel_lines(res)),
            "paper-per-cycle": _table_only(_per_cycle_lines(rows)),
            "paper-comfort": _table_only(_comfort_markdown(res, rows, ov)),
            "paper-figures": _table_only(_overall_lines(res, rows, ov)),
            "paper-objective": _table_only(_objective_markdown(rows)),
            "paper-no-theta": _table_only(_no_theta_markdown(rows)),
            "paper-saving-lost": _table_only(_saving_lost_markdown(rows, ov)),
            "paper-fig7": _table_only(_fig7_markdown(res, rows, ov)) or "(run without the Fig. 7 rule toggled)",
            "readme-paper": "\n".join(_readme_lines(res))}


def _readme_lines(res: PaperResult) -> list[str]:
    """README's "What you get": the NEDC figures of the table, the ranges of the no-theta
    cost and the paper run's wall time."""
    rows, ov = res.per_cycle, res.overall
    n = next((r for r in rows if r["cycle"] == "nedc"), None)
    L = ["| | |", "|---|---|"]
    if n:
        cc, cw = n["fuel_g[conventional-cold]"], n["fuel_g[conventional-warm]"]
        L.append(f"| conventional NEDC (engine driving) | {_fmt(cw, 1, ' g')} warm, {_fmt(cc, 1, ' g')} cold "
                 f"({_fmt(n['cold_increase_conventional_pct'], 1, ' %')} more), warm-up "
                 f"{_fmt(n['warmup_s[conventional-cold]'], 0, ' s')} |")
        L.append(f"| DP-optimal hybrid, NEDC ({res.grids_note}), default comfort constraints | "
                 f"{_pm(n['fuel_g[hybrid-warm]'], n.get('fuel_g[hybrid-warm]_err'))} g warm, "
                 f"{_pm(n['fuel_g[hybrid-cold]'], n.get('fuel_g[hybrid-cold]_err'))} g cold (fuel, penalties "
                 f"excluded): {_fmt(n['saving_warm_pct'], 1, ' %')} / {_fmt(n['saving_cold_pct'], 1, ' %')} saving; "
                 f"{_fmt(n.get('engine_starts[hybrid-cold]'), 0)} engine starts ({_fmt(n.get('n_stops'), 0)} stops); "
                 f"objective {_fmt(n.get('objective_g[hybrid-cold]'), 1, ' g')} (J_0 "
                 f"{_fmt(n.get('dp_objective_g[hybrid-cold]'), 1, ' g')}) |")
        if res.free_runs:
            L.append(f"| the same without comfort constraints | {_fmt(n.get('fuel_g[hybrid-warm, free]'), 1, ' g')} warm, "
                     f"{_fmt(n.get('fuel_g[hybrid-cold, free]'), 1, ' g')} cold: "
                     f"{_fmt(n.get('saving_warm_pct_free'), 1, ' %')} / {_fmt(n.get('saving_cold_pct_free'), 1, ' %')}; "
                     f"{_fmt(n.get('engine_starts[hybrid-cold, free]'), 0)} engine starts |")
        L.append(f"| saving lost by the cold start, NEDC | {_fmt(n['saving_lost_points'], 1, ' points')}: rotor "
                 f"{_fmt(n['saving_lost_rotor_points'], 1)} + temperature {_fmt(n['saving_lost_temperature_points'], 1)} |")
        L.append(f"| cold NEDC start: engine driving (mode 3) until / first flywheel traction | "
                 f"{_fmt(n.get('engine_driving_until_s'), 0, ' s')} / {_fmt(n.get('engine_only_s'), 0, ' s')} "
                 f"(paper: about {PAPER_ENGINE_ONLY_S:.0f} s; Fig. 7 rule "
                 f"{(res.rule or {}).get('table_j', 0.0) / 1000.0:g} kJ) |")
    L.append(f"| EMS without the temperature state, on the cold plant (five cycles) | "
             f"{_fmt_rng(ov.get('no_theta_extra_pct'), 2)} fuel, {_fmt_rng(ov.get('no_theta_extra_objective_pct'), 2)} "
             f"objective (fuel + penalties) |")
    L.append(f"| `mhems paper`: {len(res.runs) + len(res.free_runs) + len(res.rule_runs) + len(res.error_runs)} runs "
             f"| {res.wall_s:.0f} s of solves on this machine |")
    return L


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
              client=None, rule_toggle: bool = True) -> PaperResult:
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
    rule_toggle
        Also solve the hybrid runs with the Fig. 7 rule (``modes.flywheel_engage_min_j``)
        toggled (:func:`rule_toggle_value`): results.md then reports the paper's figures and
        the Fig. 7 start with the rule on and off.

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
    toggle = rule_toggle_value(params) if rule_toggle else None
    tasks = _tasks(tuple(cycles), grids, error_levels, free=free, rule_toggle=toggle)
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
    every = (*SETTINGS, WARM_EMPTY.name)
    runs.sort(key=lambda r: (r["grid_level"], order[r["cycle"]], not r["with_theta"], every.index(r["setting"])))
    coarse = [[r for r in runs if r["grid_level"] == lv] for lv in range(1, error_levels + 1)]
    coarse = [c for c in coarse if c]
    free_runs = [r for r in runs if r["grid_level"] == 0 and r["comfort"] == "none"]
    rule_runs = [r for r in runs if r["grid_level"] == 0 and r.get("rule") == "toggled"]
    runs = [r for r in runs if r["grid_level"] == 0 and r["comfort"] == "default" and r.get("rule") != "toggled"]
    n_stops = {c.name: cycle_stops(c) for c in loaded}
    rows, overall = _derive(runs, names, n_steps, free_runs, n_stops)
    if coarse:
        add_errors(rows, *[_derive(c, names, n_steps)[0] for c in coarse])
    rule_rows, rule_overall = [], {}
    if rule_runs:  # the table with the Fig. 7 rule toggled: its hybrid runs, the same conventional ones
        conv = [r for r in runs if r["powertrain"] == "conventional"]
        rule_rows, rule_overall = _derive(conv + rule_runs, names, n_steps, None, n_stops)
    g = grids.to_dict()
    note = (f"E_r step {g['energy_j']['step']:g} J, theta step {g['temp_c']['step']:g} K, sigma step "
            f"{g['sigma']['step']:g}")
    on = params.modes.flywheel_engage_min_j
    rule = {"key": "modes.flywheel_engage_min_j", "source": "assumed, to match the paper's Fig. 7",
            "table_j": float(on), "toggled_j": toggle}
    res = PaperResult(runs, rows, overall, wall, error_runs=[r for c in coarse for r in c], grids_note=note,
                      free_runs=free_runs, comfort=comfort_dict(params), rule_runs=rule_runs, rule=rule,
                      rule_per_cycle=rule_rows, rule_overall=rule_overall)
    files = {"csv": out / "results.csv", "md": out / "results.md", "fig6": out / "fig6.png", "fig7": out / "fig7.png"}
    write_csv(files["csv"], runs + free_runs + rule_runs)
    write_markdown(files["md"], res, names)
    plot_fig6(files["fig6"], rows)
    sel = {k: traces[k] for k in ("hybrid-cold", "hybrid-warm", "conventional-cold") if k in traces}
    if sel:
        plot_fig7(files["fig7"], sel)
    else:
        files.pop("fig7")
    res.files = {k: str(v) for k, v in files.items()}
    with atomic_open(out / "results.json", "w") as f:
        f.write(strict_json.dumps(res.to_json(), indent=2))
    return res
