"""Training and evaluation of the causal EMS strategies (``sdp``, ``ecms``).

* ``train_sdp``: the Markov chain of the training cycles and the SDP value iteration
  (``mhems_offline.causal.sdp``), written as an ``sdp`` strategy file (``mhems.strategy_file``).
* ``train_ecms``: the equivalence factor from the DP's cost-to-go slope along the DP
  trajectories of the training cycles (``mhems_offline.causal.ecms``), as an ``ecms`` file.
* ``get_or_train``: either, cached by content hash under ``<cache>/strategies/``.
* ``evaluate``: a strategy on any cycle by forward simulation, beside the cycle's DP optimum
  (``mhems_offline.dp.cache.get_or_solve``), with the per-step decision time.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from mhems.cycles import Cycle, load_cycle, perturb_speed
from mhems.errors import ParameterError
from mhems.params import load_plant_params
from mhems.preview import horizon_steps_of
from mhems.settings import get_setting
from mhems.strategy_file import FORMAT_VERSION, StrategyFile, load_strategy_file, make_metadata
from mhems_offline.dp.cache import cache_dir, get_or_solve
from mhems_offline.dp.problem import DPGrids

#: Bumped whenever a change to the training can change its results (part of the cache keys).
#: Per kind: "ecms" 3: its tuning runs the runtime's stop guard, which now also holds the present speed.
TRAIN_VERSION = {"sdp": "2", "ecms": "3"}
KINDS = ("sdp", "ecms")

#: Default options of each kind (``mhems train`` can override a few; docs/CAUSAL.md says why).
SDP_DEFAULTS: dict[str, Any] = {
    "energy_step_j": 2500.0, "temp_step_k": 5.0, "sigma_step": 0.1, "gamma": 0.995, "tol_g": 1e-2,
    "max_iter": 600, "stable_iter": 20, "risk": 0.05, "reserve_power_w": 0.0, "drive_efficiency": 0.8,
    "accel_margin_m_s2": 0.1,
}
ECMS_DEFAULTS: dict[str, Any] = {
    "band_edges_c": [35.0, 50.0, 65.0, 79.5], "sigma_step": 0.05, "tune": True,
    "kp_grid": [0.0, 0.5, 1.0], "scale_grid": [0.9, 1.0, 1.1], "reserve_power_w": 0.0,
    "reserve_quantile": 1.0, "reserve_quantile_grid": [1.0, 0.99, 0.98, 0.95],
    "drive_efficiency": 0.8, "accel_margin_m_s2": 0.1,
}


def _options(kind: str, options: dict[str, Any] | None) -> dict[str, Any]:
    base = dict(SDP_DEFAULTS if kind == "sdp" else ECMS_DEFAULTS)
    for k, v in (options or {}).items():
        if k not in base:
            raise ParameterError(f"{kind} training: unknown option {k!r} (known: {', '.join(sorted(base))})")
        base[k] = v
    from mhems.errors import StrategyError
    from mhems.strategies.causal import check_accel_margin

    try:  # checked now: a file with a margin the runtime refuses must not be trained
        check_accel_margin(base["accel_margin_m_s2"])
    except StrategyError as exc:
        raise ParameterError(f"{kind} training: {exc}") from None
    return base


def _cycles(names: Sequence[str | Cycle]) -> list[Cycle]:
    out = [c if isinstance(c, Cycle) else load_cycle(c) for c in names]
    if not out:
        raise ParameterError("--cycles: at least one training cycle is needed")
    return out


def _cycle_meta(cycles: Sequence[Cycle]) -> list[dict[str, Any]]:
    return [{"name": c.name, "sha256": c.sha256, "n_steps": c.n_steps} for c in cycles]


def train_sdp(cycles: Sequence[str | Cycle], setting_name: str, params_path=None, *, with_theta: bool = True,
              options: dict[str, Any] | None = None,
              progress: Callable[[int, float], None] | None = None) -> tuple[StrategyFile, dict[str, Any]]:
    """The SDP strategy of ``cycles`` (module docstring); returns (file, training summary).

    Raises
    ------
    CycleError, SettingError, ParameterError, ProblemError
        Bad cycles, setting, parameters or options.
    """
    from mhems_offline.causal.sdp import estimate_chain, quantise, solve_sdp

    opt = _options("sdp", options)
    cyc = _cycles(cycles)
    setting = get_setting(setting_name)
    params = load_plant_params(params_path)
    plant = setting.plant(params)
    grids = DPGrids.from_steps(float(opt["energy_step_j"]), float(opt["temp_step_k"]), float(opt["sigma_step"]),
                               energy_max_j=plant.flywheel.energy_max_j, temp_min_c=plant.thermal.temp_ambient_c,
                               temp_max_c=plant.thermal.temp_operating_c, source="sdp options")
    t0 = time.perf_counter()
    chain = estimate_chain(cyc)
    res = solve_sdp(chain, setting, params, grids, with_theta=with_theta, gamma=float(opt["gamma"]),
                    tol_g=float(opt["tol_g"]), max_iter=int(opt["max_iter"]),
                    stable_iter=int(opt["stable_iter"]), risk=float(opt["risk"]), progress=progress)
    pb = res.problem
    nb = chain.n_bins
    q = np.empty(res.Jnext.shape, dtype=np.uint16)
    off = np.empty(nb)
    scale = np.empty(nb)
    for i in range(nb):
        q[i], off[i], scale[i] = quantise(res.Jnext[i])
    axis = np.array(pb.mode_prev_axis, dtype=np.uint8)
    cls = np.array([pb.class_of_code[c] for c in pb.mode_prev_axis], dtype=np.uint8)
    arrays = {
        "speed_edges_m_s": chain.speed_edges_m_s, "accel_edges_m_s2": chain.accel_edges_m_s2,
        "cell_bin": chain.cell_bin.astype(np.int64), "bin_speed_m_s": chain.bin_speed_m_s,
        "bin_accel_m_s2": chain.bin_accel_m_s2, "transition": chain.transition,
        "energy_axis_j": np.asarray(pb.energy_axis_j, dtype=np.float64),
        "temp_axis_c": np.asarray(pb.temp_axis_c, dtype=np.float64), "mode_prev_axis": axis,
        "mode_prev_class": cls, "control_mode": np.array([m for m, _ in pb.controls], dtype=np.uint8),
        "control_sigma": np.array([s for _, s in pb.controls], dtype=np.float64),
        "cost_q": q, "cost_offset_g": off, "cost_scale_g": scale,
    }
    summary = {
        "strategy": "sdp", "with_theta": with_theta, "setting": setting.name, "training_cycles": [c.name for c in cyc],
        "bins": nb, "states_per_bin": pb.states_per_stage, "states": res.states, "controls": pb.n_controls,
        "iterations": res.iterations, "converged": res.converged, "converged_by": res.converged_by,
        "span_g": res.span_g,
        "solve_s": round(res.solve_s, 3), "compile_s": round(res.compile_s, 3),
        "train_s": round(time.perf_counter() - t0, 3), "dead_states": res.dead_states,
        "grids": grids.to_dict(), "gamma": res.gamma,
    }
    md = make_metadata("sdp", powertrain=setting.powertrain, params_sha256=plant.sha256,
                       params_source=plant.source, with_theta=with_theta, training_cycles=_cycle_meta(cyc),
                       setting=setting.name, options=opt, bins={"n": nb, "counts": chain.counts.tolist()},
                       grids=grids.to_dict(), training=summary)
    return StrategyFile(md, arrays, where="sdp strategy (not saved)"), summary


def train_ecms(cycles: Sequence[str | Cycle], setting_name: str, params_path=None, *, with_theta: bool = True,
               options: dict[str, Any] | None = None, grids: DPGrids | None = None,
               progress: Callable[[int, int], None] | None = None) -> tuple[StrategyFile, dict[str, Any]]:
    """The ECMS strategy of ``cycles`` (``mhems_offline.causal.ecms``); returns (file, summary)."""
    from mhems_offline.causal.ecms import fit_ecms

    opt = _options("ecms", options)
    cyc = _cycles(cycles)
    setting = get_setting(setting_name)
    params = load_plant_params(params_path)
    plant = setting.plant(params)
    t0 = time.perf_counter()
    fit = fit_ecms(cyc, setting, params_path, with_theta=with_theta, options=opt, grids=grids, progress=progress)
    opt = dict(opt, reserve_power_w=fit["reserve_power_w"])  # the runtime reads the tuned reserve from here
    sig = np.round(np.arange(0.0, 1.0 + 1e-9, float(opt["sigma_step"])), 12)
    controls = [(1, 0.0), *((2, float(s)) for s in sig), (3, 0.0)]
    edges = np.asarray(opt["band_edges_c"] if with_theta else [], dtype=np.float64)
    arrays = {"band_edges_c": edges, "band_lambda_g_per_j": np.asarray(fit["band_lambda_g_per_j"], dtype=np.float64),
              "reserve_speed_edges_m_s": fit["reserve_speed_edges_m_s"],
              "reserve_accel_edges_m_s2": fit["reserve_accel_edges_m_s2"], "reserve_table_j": fit["reserve_table_j"],
              "control_mode": np.array([m for m, _ in controls], dtype=np.uint8),
              "control_sigma": np.array([s for _, s in controls], dtype=np.float64)}
    train_s = round(time.perf_counter() - t0, 3)
    summary = {"strategy": "ecms", "with_theta": with_theta, "setting": setting.name,
               "training_cycles": [c.name for c in cyc], "controls": len(controls),
               "train_s": train_s, "solve_s": train_s,
               **{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in fit.items()}}
    md = make_metadata("ecms", powertrain=setting.powertrain, params_sha256=plant.sha256, params_source=plant.source,
                       with_theta=with_theta, training_cycles=_cycle_meta(cyc), setting=setting.name, options=opt,
                       **{"lambda": {"kp": fit["kp"], "e_target_j": fit["e_target_j"],
                                     "band_lambda_g_per_j": fit["band_lambda_g_per_j"]}},
                       training=summary)
    return StrategyFile(md, arrays, where="ecms strategy (not saved)"), summary


def train_key(kind: str, cycles: Sequence[Cycle], setting_name: str, params_sha256: str, with_theta: bool,
              options: dict[str, Any]) -> str:
    """Content hash of a training: its inputs, the model and training code versions."""
    from mhems.model.jit import model_source_sha256
    from mhems_offline.dp.solver import SOLVER_VERSION

    ident = {"kind": kind, "cycles": [c.sha256 for c in cycles], "setting": dataclasses.asdict(get_setting(setting_name)),
             "params_sha256": params_sha256, "with_theta": with_theta, "options": options,
             "train_version": TRAIN_VERSION[kind], "solver_version": SOLVER_VERSION, "format_version": FORMAT_VERSION,
             "model_sha256": model_source_sha256()}
    return hashlib.sha256(json.dumps(ident, sort_keys=True, default=str).encode()).hexdigest()


def get_or_train(kind: str, cycles: Sequence[str | Cycle], setting_name: str, params_path=None, *,
                 with_theta: bool = True, options: dict[str, Any] | None = None,
                 directory: Path | None = None) -> tuple[Path, dict[str, Any]]:
    """The strategy file of a training, trained only if the cache has no valid copy.

    Returns (path, training summary + ``cached``).
    """
    if kind not in KINDS:
        raise ParameterError(f"--strategy: unknown causal strategy {kind!r}; known: {', '.join(KINDS)}")
    cyc = _cycles(cycles)
    setting = get_setting(setting_name)
    plant = setting.plant(load_plant_params(params_path))
    opt = _options(kind, options)
    key = train_key(kind, cyc, setting.name, plant.sha256, with_theta, opt)
    d = directory or (cache_dir() / "strategies")
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", "+".join(c.name for c in cyc))[:80]
    path = d / f"{kind}-{stem}-{setting.name}-{'theta' if with_theta else 'notheta'}-{key[:16]}.npz"
    if path.exists():
        try:
            sf = load_strategy_file(path, kind=kind, powertrain=plant.powertrain, params_sha256=plant.sha256)
            return path, dict(sf.metadata.get("training", {}), cached=True, strategy_file=str(path))
        except Exception:  # noqa: BLE001 - a damaged cache entry is trained again and overwritten
            pass
    train = train_sdp if kind == "sdp" else train_ecms
    sf, summary = train(cyc, setting.name, params_path, with_theta=with_theta, options=opt)
    sf.save(path)
    return path, dict(summary, cached=False, strategy_file=str(path))


def _noisy_cycle(cycle: Cycle, sigma_m_s: float, seed: int) -> Cycle:
    """The perturbed cycle, backed by a CSV in the cache (so the DP cache can solve it by path)."""
    from mhems_offline.causal.cycle_files import cycle_source

    noisy = perturb_speed(cycle, sigma_m_s, seed)
    return Cycle(noisy.name, cycle_source(noisy), noisy.time_s, noisy.speed_kmh)


def _provider(name: str, cycle: Cycle, horizon_s, params, strategy_file, preview_options, *,
              horizon_steps: int | None = None):
    """The preview provider ``name`` for ``cycle`` (``markov``: the chain of ``strategy_file``
    unless the options name another file)."""
    from mhems.preview import make_provider

    opts = dict(preview_options or {})
    if name == "markov" and "strategy_file" not in opts:
        if strategy_file is None:
            raise ParameterError("--preview markov needs an sdp strategy file (its Markov chain)")
        opts["strategy_file"] = strategy_file
    n = horizon_steps if horizon_steps is not None else horizon_steps_of(horizon_s, params.simulation.time_step_s)
    return make_provider(name, cycle, n, **opts)


def _rmse(name: str, cycle: Cycle, params, strategy_file, preview_options) -> dict[str, float]:
    """The provider's forecast error [km/h] at each look-ahead of ``RMSE_LOOKAHEADS_S``."""
    from mhems.preview import RMSE_LOOKAHEADS_S
    from mhems.preview.rmse import preview_rmse_kmh

    n = int(round(max(RMSE_LOOKAHEADS_S) / params.simulation.time_step_s))
    provider = _provider(name, cycle, None, params, strategy_file, preview_options, horizon_steps=n)
    return preview_rmse_kmh(provider, cycle, RMSE_LOOKAHEADS_S)


def _jsonable(options: dict[str, Any] | None) -> dict[str, Any] | None:
    return None if options is None else {k: (str(v) if isinstance(v, os.PathLike) else v) for k, v in options.items()}


def evaluate(strategy: str, cycle_name: str, setting_name: str, params_path=None, *,
             strategy_file: str | os.PathLike | None = None, speed_noise_m_s: float = 0.0, seed: int = 0,
             grids: DPGrids | None = None, with_dp: bool = True, keep_trajectory: bool = False,
             options: dict[str, Any] | None = None, preview: str | None = None, horizon_s: float | None = None,
             preview_options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Forward simulation of a strategy on a cycle beside the cycle's DP optimum.

    Parameters
    ----------
    strategy
        "sdp", "ecms", "mpc" (with ``strategy_file``: an sdp file for mpc) or "rule-based".
    preview, horizon_s, preview_options
        A route preview (``mhems.preview``: perfect, noisy, route, markov) of ``horizon_s``
        seconds, handed to the strategy every step (required by ``mpc``); its forecast error
        per look-ahead is reported (``preview_rmse_kmh``). ``markov`` reads its chain from
        ``strategy_file`` unless ``preview_options`` name another.
    speed_noise_m_s, seed
        A seeded perturbation of the speed trace (``mhems.cycles.perturb_speed``); the DP
        optimum is then the DP of the perturbed trace.
    with_dp
        Solve (or take from the cache) the DP optimum of the cycle: ``dp_fuel_g``, ``gap_pct``.

    Returns
    -------
    dict
        ``fuel_g``, ``dp_fuel_g`` (the DP's forward-simulated fuel with theta), ``gap_pct``,
        ``infeasible_steps`` (steps whose commanded control was infeasible, each overridden
        by the plant's guard), ``overrides`` by kind, ``trace_miss``, ``fuel_valid`` (False
        only for a trace miss beyond ``params/overrides.yaml``) and ``fuel_note``,
        ``warmup_s``, ``engine_starts``, decision time median / p99 [us], and the run's
        identity.
    """
    from mhems.simulate import simulate
    from mhems.strategies import make_strategy

    setting = get_setting(setting_name)
    params = setting.plant(load_plant_params(params_path))
    cyc = load_cycle(cycle_name)
    if speed_noise_m_s < 0 or not np.isfinite(speed_noise_m_s):
        raise ParameterError(f"--speed-noise: must be a finite number >= 0, got {speed_noise_m_s!r}")
    if speed_noise_m_s > 0:
        cyc = _noisy_cycle(cyc, speed_noise_m_s, seed)
    if strategy == "rule-based":
        if strategy_file is not None:
            raise ParameterError("--strategy rule-based takes no --strategy-file")
        strat = make_strategy("rule-based", params)
    else:
        if strategy_file is None:
            raise ParameterError(f"{strategy}: --strategy-file is required")
        opts = dict(options or {})
        if strategy == "mpc":
            if preview is None:
                raise ParameterError("--strategy mpc needs a route preview: --preview NAME --horizon S")
            opts.setdefault("horizon_steps", horizon_steps_of(horizon_s, params.simulation.time_step_s))
        strat = make_strategy(strategy, params, policy=strategy_file, **opts)
    provider = None
    if preview is not None:
        provider = _provider(preview, cyc, horizon_s, params, strategy_file, preview_options)
    cmd = strat.command
    times: list[int] = []
    pc = time.perf_counter_ns
    predict = provider.predict if provider is not None else None
    set_preview = getattr(strat, "set_preview", None) if strat.needs_preview else None

    def controller(k, state, v, a):
        p = predict(k) if predict is not None else None  # the provider's time is not the EMS's
        t = pc()
        if set_preview is not None:
            set_preview(k, p)
        c = cmd(k, state, v, a)
        times.append(pc() - t)
        return c[0], c[1]

    tr = simulate(cyc, params, setting.initial_state(params), controller)
    tus = np.array(times[1:] or times, dtype=np.float64) / 1000.0  # the first call may compile
    summ = tr.summary()
    out: dict[str, Any] = {
        "strategy": strategy, "strategy_file": None if strategy_file is None else str(strategy_file),
        "cycle": cyc.name, "cycle_sha256": cyc.sha256, "setting": setting.name,
        "speed_noise_m_s": float(speed_noise_m_s), "seed": int(seed) if speed_noise_m_s > 0 else None,
        "fuel_g": round(tr.fuel_g, 4), "infeasible_steps": summ["infeasible_steps"],
        "infeasible_at": tr.infeasible_steps[:20], "overrides": summ["overrides"], "trace_miss": summ["trace_miss"],
        "fuel_valid": summ["fuel_valid"], "fuel_note": summ["fuel_note"], "warmup_s": tr.warmup_s,
        "engine_starts": summ.get("engine_starts"), "mode_switches": summ.get("mode_switches"),
        "final_rotor_energy_j": round(float(tr.rotor_energy_j[-1]), 1),
        "decision_us_median": round(float(np.median(tus)), 2),
        "decision_us_p99": round(float(np.percentile(tus, 99)), 2),
    }
    if provider is not None:
        out.update(preview=preview, horizon_s=float(horizon_s), preview_options=_jsonable(preview_options),
                   preview_fallbacks=int(getattr(strat, "preview_fallbacks", 0)),
                   preview_rmse_kmh=_rmse(preview, cyc, params, strategy_file, preview_options))
    if strategy != "rule-based":
        md = strat.file.metadata
        out.update(with_theta=bool(md["with_theta"]), training_cycles=[c["name"] for c in md["training_cycles"]],
                   trained_setting=md["setting"])
    if with_dp:
        _path, dp = get_or_solve(cyc.path if speed_noise_m_s > 0 else cycle_name, setting.name, params_path, True,
                                 grids=grids)
        out["dp_fuel_g"] = dp.get("fuel_g")
        out["dp_warmup_s"] = dp.get("warmup_s")
        out["dp_engine_starts"] = dp.get("engine_starts")
        out["dp_policy_file"] = dp.get("policy_file")
        out["gap_pct"] = (round(100.0 * (tr.fuel_g / out["dp_fuel_g"] - 1.0), 3) if out["dp_fuel_g"] else None)
    if keep_trajectory:
        out["trajectory"] = tr
    return out
