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
``results.json``, ``fig6.png`` and ``fig7.png``. Here: the solves (tasks, workers,
``run_paper``); the figures are ``paper_figures``', the files ``paper_report``'s.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mhems import strict_json
from mhems.atomic import atomic_open
from mhems.cycles import PAPER_CYCLES, load_cycle
from mhems.params import load_plant_params
from mhems.settings import get_setting
from mhems_offline.dp.comfort import has_comfort, with_engage_min, without_comfort
from mhems_offline.studies.paper_figures import (FIG7_ENGAGE_MIN_J, SETTINGS, WARM_EMPTY, PaperResult, add_errors,
                                                  cycle_stops, derive, setting_of)
from mhems_offline.studies.paper_report import plot_fig6, plot_fig7, write_csv, write_markdown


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


def _trace(tr) -> dict[str, list]:
    return {"t": tr.cycle.time_s[:-1].tolist(), "v_kmh": (tr.cycle.step_speed_m_s * 3.6).tolist(),
            "mode": tr.mode.tolist(), "sigma": tr.sigma.tolist(),
            "e_kj": (tr.rotor_energy_j[:-1] / 1000.0).tolist(), "theta_c": tr.temp_powertrain_c[:-1].tolist()}


def _worker_init(threads: int) -> None:
    import numba

    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))


def _run_task(task: Task, params_path: str | None, grids, store_cache: bool, want_traces: bool) -> list[dict]:
    """Solve one task; one record per setting (summary + optional NEDC trace)."""
    from mhems_offline.dp import cache
    from mhems_offline.dp.problem import DPProblem
    from mhems_offline.dp.solver import solve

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


def run_paper(out_dir: str | os.PathLike, *, jobs: int | None = None, params_path: str | None = None,
              grids=None, cycles: tuple[str, ...] = PAPER_CYCLES, store_cache: bool = True,
              progress: Callable[[int, int], None] | None = None, error_levels: int = 0,
              client=None, rule_toggle: bool = True, free_runs: bool = True) -> PaperResult:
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
        Also store every policy in the policy cache (``mhems_offline.dp.cache``).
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
    free_runs
        Also solve the hybrid runs without the comfort constraints (results.md's "free"
        columns: what the constraints cost); only when the parameters have constraints.

    Raises
    ------
    CycleError, ParameterError, ProblemError
        Before any solve starts, for a bad cycle, parameter or grid.
    """
    from mhems_offline.dp.problem import DPProblem, comfort_dict, load_dp_grids

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    grids = grids if grids is not None else load_dp_grids()
    params = load_plant_params(params_path)
    for c in cycles:  # fail before the pool starts
        cy = load_cycle(c)
        for s in SETTINGS:
            DPProblem(cy, get_setting(s), params, grids, True)
    free = free_runs and has_comfort(params)  # they differ from the table's only when there are constraints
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
    rows, overall = derive(runs, names, n_steps, free_runs, n_stops)
    if coarse:
        add_errors(rows, *[derive(c, names, n_steps)[0] for c in coarse])
    rule_rows, rule_overall = [], {}
    if rule_runs:  # the table with the Fig. 7 rule toggled: its hybrid runs, the same conventional ones
        conv = [r for r in runs if r["powertrain"] == "conventional"]
        rule_rows, rule_overall = derive(conv + rule_runs, names, n_steps, None, n_stops)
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
