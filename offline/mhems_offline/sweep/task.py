"""The task of a sweep, run on a Dask worker: one backward DP solve, one row per setting.

``run_group(problems, keys)`` solves ``problems[0]`` (Problem -> Solver -> Result), evaluates
the same solution from the other problems' initial states (``DPResult.for_setting``: the
problems share cycle, parameters, grids and powertrain), optionally stores each policy in
the policy cache, and returns one flat, JSON-ready row per problem. It never raises: an
exception becomes a row with ``success`` False and the error text, so one bad point does not
stop the others.

Figures of a row beside ``DPResult.summary()``'s (``trajectory_figures``): warm-up times,
the temperature at the end, and how the rotor is used while the powertrain is cold and over
the first ``window_s`` seconds (mean and peak stored energy, energy the engine puts into
the rotor in mode 2, mean engine power), which is what the flywheel-capacity study needs.
"""

from __future__ import annotations

import math
import os
import socket
import time
import traceback
from typing import Any

import numpy as np

#: Bumped when the figures of a row change meaning: rows of another version are solved again.
ROW_VERSION = 1
SUMMARY_KEYS = ("success", "message", "fuel_g", "fuel_l_per_100km", "dp_fuel_g", "forward_minus_dp_pct",
                "warmup_s", "infeasible_steps", "dead_states", "solve_s", "forward_s", "compile_s", "controls",
                "distance_km")


def _worker_label() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _utc() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def error_row(key: str, exc: BaseException | str) -> dict[str, Any]:
    """The row of a point that failed: ``success`` False and the error text."""
    if isinstance(exc, str):
        text, tb = exc, None
    else:
        text = f"{type(exc).__name__}: {exc}"
        tb = "".join(traceback.format_exception(exc, limit=-6)) if exc.__traceback__ is not None else None
    return {"key": key, "row_version": ROW_VERSION, "status": "error", "success": False, "error": text,
            "traceback": tb, "worker": _worker_label(), "finished_utc": _utc()}


def _r(x: Any, n: int = 4) -> float | None:
    if x is None:
        return None
    x = float(x)
    return round(x, n) if math.isfinite(x) else None


def trajectory_figures(tr, temp_ambient_c: float, temp_operating_c: float, dt_s: float,
                       window_s: float) -> dict[str, Any]:
    """Warm-up and rotor-use figures of a forward-simulated trajectory.

    Parameters
    ----------
    tr : mhems.simulate.Trajectory
    temp_ambient_c, temp_operating_c : float
        theta_amb and theta_op of the plant [degC].
    dt_s : float
        Time step [s].
    window_s : float
        Length of the window at the start of the cycle [s].

    Returns
    -------
    dict
        ``half_warmup_s`` (first time at (theta_amb + theta_op) / 2), ``temp_end_c``,
        ``cold_s`` (steps that start below theta_op), and, over the cold steps (``*_cold``)
        and over the first ``window_s`` seconds (``*_window``): mean and peak rotor energy
        [kJ], energy the engine puts into the rotor in mode 2 [kJ], mean engine power while
        it runs [kW], heat into the powertrain [kJ] and fuel [g]; ``first_traction_s``
        (first time the rotor helps propel the car), ``rotor_energy_start_kj`` and
        ``rotor_energy_end_kj``. Means over no steps are None.
    """
    theta = np.asarray(tr.temp_powertrain_c, dtype=float)
    e = np.asarray(tr.rotor_energy_j, dtype=float)[:-1]
    mode = np.asarray(tr.mode)
    t = np.asarray(tr.cycle.time_s, dtype=float)
    sig = tr.signals
    p_fly = np.asarray(sig["p_flywheel_w"], dtype=float)
    p_eng = np.asarray(sig["p_engine_w"], dtype=float)
    p_heat = np.asarray(sig["p_heat_w"], dtype=float)
    fuel = np.asarray(sig["fuel_g"], dtype=float)
    half = 0.5 * (temp_ambient_c + temp_operating_c)
    hit = np.flatnonzero(theta >= half - 1e-9)
    cold = theta[:-1] < temp_operating_c - 1e-9
    window = t[:-1] < window_s - 1e-9
    charge = np.where((mode == 2) & (p_fly > 0.0), p_fly, 0.0) * dt_s
    engine_on = (mode != 1) & (p_eng > 0.0)
    out: dict[str, Any] = {"half_warmup_s": float(t[hit[0]]) if hit.size else None,
                           "temp_end_c": _r(theta[-1], 3), "cold_s": float(np.count_nonzero(cold) * dt_s)}
    for name, m in (("cold", cold), ("window", window)):
        k = np.count_nonzero(m)
        on = m & engine_on
        out[f"rotor_energy_mean_{name}_kj"] = _r(np.mean(e[m]) / 1000.0, 3) if k else None
        out[f"rotor_energy_max_{name}_kj"] = _r(np.max(e[m]) / 1000.0, 3) if k else None
        out[f"engine_to_rotor_{name}_kj"] = _r(np.sum(charge[m]) / 1000.0, 3)
        out[f"engine_power_mean_{name}_kw"] = _r(np.mean(p_eng[on]) / 1000.0, 3) if np.any(on) else None
        out[f"heat_{name}_kj"] = _r(np.sum(p_heat[m]) * dt_s / 1000.0, 3)
        out[f"fuel_{name}_g"] = _r(np.sum(fuel[m]), 4)
        out[f"mode2_share_{name}"] = _r(np.count_nonzero(m & (mode == 2)) / k, 4) if k else None
    out["engine_to_rotor_kj"] = _r(np.sum(charge) / 1000.0, 3)
    ea = np.asarray(tr.rotor_energy_j, dtype=float)
    out["rotor_energy_start_kj"] = _r(ea[0] / 1000.0, 3)
    out["rotor_energy_end_kj"] = _r(ea[-1] / 1000.0, 3)
    traction = np.flatnonzero(((mode == 1) & (np.asarray(sig["p_wheel_w"]) > 0.0)) | (mode == 2))
    out["first_traction_s"] = float(t[traction[0]]) if traction.size else None
    return out


def result_row(res, window_s: float) -> dict[str, Any]:
    """The row of one solved point: the summary's figures plus ``trajectory_figures``."""
    s = res.summary()
    row = {k: s.get(k) for k in SUMMARY_KEYS}
    row["status"] = "ok" if s.get("success") else "infeasible"
    row["error"] = None if s.get("success") else s.get("message")
    p = res.problem.plant
    if res.trajectory is not None:
        row.update(trajectory_figures(res.trajectory, p.thermal.temp_ambient_c, p.thermal.temp_operating_c,
                                      p.simulation.time_step_s, window_s))
    return row


def run_group(problems: list, keys: list[str], *, store_policies: bool = True,
              window_s: float = 300.0) -> list[dict[str, Any]]:
    """Solve ``problems[0]`` and evaluate the solution for every problem; one row each.

    Parameters
    ----------
    problems : list of DPProblem
        Problems that share cycle, parameters, grids, powertrain and with_theta (one
        backward solve serves them all); they differ in the setting's initial state.
    keys : list of str
        The cache key the client computed for each problem. A worker whose mhems computes
        another key runs other code: its rows are errors, not silently different figures.
    store_policies
        Also save each policy into the policy cache (on the worker's file system).
    window_s
        Window of the "first seconds" figures [s].

    Returns
    -------
    list of dict
        One row per problem with ``key``, ``success``, ``error``, the solve's figures,
        ``solve_shared`` (True when the row reused another setting's backward solve),
        ``threads``, ``worker``, ``task_s`` and ``finished_utc``.
    """
    from mhems_offline.dp import cache
    from mhems_offline.executor import task_threads
    from mhems_offline.dp.solver import solve

    t0 = time.perf_counter()
    try:
        threads = task_threads()
        for prob, key in zip(problems, keys):
            got = cache.cache_key(prob)
            if got != key:
                raise RuntimeError(f"the worker computes cache key {got[:16]} for {prob.cycle.name} "
                                   f"{prob.setting.name}, the client {key[:16]}: the worker runs other mhems code "
                                   f"(model, solver or parameters)")
        res0 = solve(problems[0])
    except Exception as exc:  # the task's boundary: every failure becomes rows, never a lost point
        return [error_row(k, exc) for k in keys]
    rows = []
    for i, (prob, key) in enumerate(zip(problems, keys)):
        try:
            res = res0 if i == 0 else res0.for_setting(prob.setting)
            if cache.cache_key(res.problem) != key:
                raise RuntimeError("for_setting gave another problem than the client planned")
            row = result_row(res, window_s)
            row["policy_file"] = str(cache.store(res)) if store_policies else None
        except Exception as exc:
            row = error_row(key, exc)
        row.update(key=key, row_version=ROW_VERSION, solve_shared=i > 0, threads=threads,
                   worker=_worker_label(), task_s=round(time.perf_counter() - t0, 4), finished_utc=_utc())
        rows.append(row)
    return rows
