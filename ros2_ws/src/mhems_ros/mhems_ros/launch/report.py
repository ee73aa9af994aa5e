"""The summary of an emulation (``mhems emulate``'s JSON and table): the plant's statistics
beside the offline forward simulation of the same strategy, the recording's account, the
nodes' exit status, and the problems that fail a finished run (exit 1): a trace miss beyond
the tolerance of ``params/overrides.yaml`` (the plant's guard, ``mhems.model.override``:
overridden steps alone leave the fuel a valid figure, as offline), more deadline misses than
``--max-misses``, an incomplete recording."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mhems_ros.launch.run_config import RunConfig
from mhems_ros.core.timing import percentile
from mhems_ros.launch.supervisor import RunResult, describe_exit

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


def decision_times(bag: Path | None, ems_stats: Any = None) -> dict[str, float | None]:
    """p50 / p99 / max of the EMS's per-step decision time [ms]: from the recording
    (``EmsCommand.compute_time_ms`` of every step), else p50 / p99 from the EMS's final
    statistics (``ems_stats``: ``/mhems/ems_stats``; no max there); None without either."""
    keys = ("ems_decision_ms_p50", "ems_decision_ms_p99", "ems_decision_ms_max")
    t: list[float] = []
    if bag is not None and Path(bag).is_file():
        from mhems.bag.errors import BagError
        from mhems.bag.reader import read_messages
        from mhems.names import TOPIC_COMMAND

        try:
            t = sorted(float(m.compute_time_ms) for _l, _p, m in read_messages(bag, TOPIC_COMMAND))
        except BagError:
            t = []
    if t:
        return dict(zip(keys, (percentile(t, 50.0), percentile(t, 99.0), t[-1])))
    if ems_stats is not None and int(ems_stats.steps) > 0:  # steps: the commands it sent
        return dict(zip(keys, (float(ems_stats.ems_decision_ms_p50), float(ems_stats.ems_decision_ms_p99), None)))
    return dict.fromkeys(keys)


def ems_figures(bag: Path | None, ems_stats: Any = None) -> dict[str, Any]:
    """The EMS's own count of steps decided without a valid preview (``preview_fallbacks``):
    the last final ``EmulationStats`` the EMS published on ``/mhems/ems_stats``, read from the
    recording, else as the launcher received it (``ems_stats``); None without either."""
    out: dict[str, Any] = {"preview_fallbacks": None}
    last: list[Any] = []
    if bag is not None and Path(bag).is_file():
        from mhems.bag.errors import BagError
        from mhems.bag.reader import read_messages
        from mhems.names import TOPIC_EMS_STATS

        try:
            last = [m for _l, _p, m in read_messages(bag, TOPIC_EMS_STATS) if m.finished]
        except BagError:
            last = []
    if last:
        out["preview_fallbacks"] = int(last[-1].preview_fallbacks)
    elif ems_stats is not None:
        out["preview_fallbacks"] = int(ems_stats.preview_fallbacks)
    return out


def _steps(s: Any, finished: bool, recording: dict[str, Any] | None) -> dict[str, Any]:
    """The steps the plant took: its statistics' count, published every ``stats_period_s``;
    for a plant that died before the end, the recording's count of states when it holds more
    (the plant publishes state 0 and then one state per step), so the summary does not lag
    the bag."""
    from mhems.names import TOPIC_STATE

    steps = int(s.steps) if s is not None else 0
    recorded = int((recording or {}).get("received", {}).get(TOPIC_STATE, 0)) - 1
    if not finished and recorded > steps:
        return {"steps": recorded, "steps_source": "recording"}
    return {"steps": steps, "steps_source": "plant statistics"}


def summarize(config: RunConfig, result: RunResult, offline: float | None,
              offline_infeasible_steps: int | None) -> dict[str, Any]:
    """The summary dict (``exit_code`` inside)."""
    s = result.stats
    dt = config.series.dt_s
    finished = bool(s is not None and s.finished)
    fuel = float(s.fuel_g) if s is not None else None
    status = {}
    failed = []
    for c in result.children.values():
        status[c.node_name] = c.code
        # crashed, refused to start, exited before the end, or had to be killed
        if c.code != 0 or c.exited_early or c.forced:
            failed.append(c.node_name)
    swaps_ok = [e for e in result.events if e.accepted]
    out: dict[str, Any] = {
        "outcome": result.outcome,
        "finished": finished,
        "run_id": config.run_id,
        "clock": config.req.clock,
        "rtf_requested": config.req.rtf if config.req.clock == "realtime" else None,
        "setting": config.setting.name,
        "cycle": config.series.cycle_name,
        "cycle_sha256": config.series.cycle_sha256,
        "speed_noise_m_s": config.req.speed_noise_m_s,
        "replay": config.req.replay,
        "strategy": config.strategy_name,
        "policy": config.policy_path or None,
        "policy_sha256": config.strategy_sha256,
        "params_sha256": config.params.sha256,
        "fuel_g": fuel,
        "offline_fuel_g": offline,
        "fuel_rel_diff": (abs(fuel - offline) / abs(offline)) if fuel is not None and offline else None,
        **_steps(s, finished, result.recording),
        "n_steps": config.series.n_steps,
        "rtf": float(s.rtf) if s is not None else None,
        "loop_time_s": (s.steps * dt / s.rtf) if s is not None and s.rtf > 0 else None,
        "latency_ms_p50": float(s.latency_ms_p50) if s is not None else None,
        "latency_ms_p99": float(s.latency_ms_p99) if s is not None else None,
        "latency_ms_max": float(s.latency_ms_max) if s is not None else None,
        "deadline_misses": int(s.deadline_misses) if s is not None else None,
        "fallback_steps": int(s.fallback_steps) if s is not None else None,
        "infeasible_steps": int(s.infeasible_steps) if s is not None else None,
        "feasible": (s is not None and int(s.infeasible_steps) == 0),
        **_guard(s),
        **_drivability(s),
        "offline_infeasible_steps": offline_infeasible_steps,
        "lookup": config.req.lookup,
        "preview": config.provider.name if config.provider is not None else None,
        "preview_horizon_s": config.horizon_steps * dt if config.provider is not None else None,
        "preview_source": None if config.provider is None else "recorded" if config.req.replay else "provider",
        **ems_figures(config.record_path if result.recording is not None else None, result.ems_stats),
        "policy_swaps": int(s.policy_swaps) if s is not None else len(swaps_ok),
        "policy_events": [{"step": int(e.step), "strategy": e.strategy, "path": e.path,
                           "policy_sha256": e.policy_sha256, "accepted": bool(e.accepted), "reason": e.reason}
                          for e in result.events],
        "record": str(config.record_path) if config.record_path else None,
        "record_complete": None if result.recording is None else result.recording["complete"],
        "record_received": None if result.recording is None else result.recording["received"],
        "record_lost": None if result.recording is None else result.recording["lost"],
        "record_problem": None if result.recording is None else result.recording["problem"],
        **decision_times(config.record_path if result.recording is not None else None, result.ems_stats),
        "max_misses": config.max_misses,
        "exit_status": status,
        "cpu_s": result.cpu_s,
        "failed_nodes": failed,
        "forced_stop": {c.node_name: c.forced for c in result.children.values() if c.forced},
        "shm_segments_removed": len(result.shm_removed),
        "shm_segments_removed_at_start": len(result.shm_removed_at_start),
        "domain_id": config.req.domain_id,
        "log_dir": str(result.run_dir),
    }
    problems = []
    if s is not None and out["fuel_valid"] is False:
        problems.append(out["fuel_note"])  # a trace miss beyond the tolerance
    if s is not None and int(s.deadline_misses) > config.max_misses:
        problems.append(f"{int(s.deadline_misses)} deadline misses (more than --max-misses {config.max_misses}; "
                        f"achieved rtf {float(s.rtf):.1f})")
    if result.recording is not None and not result.recording["complete"]:
        problems.append(f"incomplete recording: {result.recording['problem']}")
    out["problems"] = problems
    if result.outcome.startswith("interrupted"):
        code = EXIT_INTERRUPTED
    elif not finished or failed or problems:
        code = EXIT_FAILED
    else:
        code = EXIT_OK
    out["exit_code"] = code
    out["log_tail"] = {c.node_name: _tail(c.log_path) for c in result.children.values()
                       if c.node_name in failed} if failed else {}
    return out


def _tail(path: Path, n: int = 15) -> list[str]:
    try:
        return path.read_text(errors="replace").splitlines()[-n:]
    except OSError:
        return []


def _drivability(s: Any) -> dict[str, Any]:
    """The drivability figures of the plant's ``EmulationStats`` (mhems.drivability; None: unknown)."""
    if s is None:
        return dict.fromkeys(("engine_starts", "engine_starts_per_km", "mode_switches", "min_engine_on_s",
                              "min_engine_off_s"))
    nan_none = lambda x: None if x != x else float(x)  # noqa: E731  (NaN: no complete interval)
    return {"engine_starts": int(s.engine_starts), "engine_starts_per_km": float(s.engine_starts_per_km),
            "mode_switches": int(s.mode_switches), "min_engine_on_s": nan_none(s.min_engine_on_s),
            "min_engine_off_s": nan_none(s.min_engine_off_s)}


def _guard(s: Any) -> dict[str, Any]:
    """The plant's guard in ``EmulationStats``: ``overrides`` by kind, ``trace_miss``,
    ``fuel_valid`` and ``fuel_note`` (None: unknown)."""
    from mhems.model.override import KINDS, check_trace_miss, fuel_note, trace_miss_figures

    if s is None:
        return {"overrides": None, "trace_miss": None, "fuel_valid": None, "fuel_note": None}
    overrides = {k: int(getattr(s, f"overrides_{k}")) for k in KINDS}
    miss = trace_miss_figures(s.trace_miss_s, s.trace_miss_max_deficit_kmh / 3.6, s.trace_miss_distance_short_m)
    problem = check_trace_miss(miss)
    return {"overrides": overrides, "trace_miss": miss, "fuel_valid": problem is None,
            "fuel_note": fuel_note(overrides, problem)}


def format_summary(s: dict[str, Any]) -> str:
    """The human-readable table of ``mhems emulate``."""
    def f(x: Any, fmt: str) -> str:
        return "-" if x is None else format(x, fmt)

    lines = [f"mhems emulate: {s['cycle']} | {s['setting']} | {s['strategy']} | {s['clock']}"
             + (f" at rtf {s['rtf_requested']:g}" if s.get("rtf_requested") else "")
             + (f" | replay of {s['replay']}" if s.get("replay") else "") + f" | {s['outcome']}"]
    rows = [
        ("fuel", f"{f(s['fuel_g'], '.4f')} g   (offline forward simulation {f(s['offline_fuel_g'], '.4f')} g, "
                 f"rel. diff {f(s['fuel_rel_diff'], '.1e')})"),
        ("steps", f"{s['steps']} / {s['n_steps']}"),
        ("real-time factor", f"{f(s['rtf'], '.1f')}  (loop {f(s['loop_time_s'], '.3f')} s)"),
        ("latency p50/p99/max", f"{f(s['latency_ms_p50'], '.3f')} / {f(s['latency_ms_p99'], '.3f')} / "
                                f"{f(s['latency_ms_max'], '.3f')} ms"),
        ("EMS decision p50/p99/max", f"{f(s.get('ems_decision_ms_p50'), '.3f')} / "
                                     f"{f(s.get('ems_decision_ms_p99'), '.3f')} / "
                                     f"{f(s.get('ems_decision_ms_max'), '.3f')} ms"),
        ("deadline misses", f(s["deadline_misses"], "d")),
        ("fallback steps", f(s["fallback_steps"], "d")),
        ("infeasible steps", f(s["infeasible_steps"], "d") + ("" if not s["infeasible_steps"] else
                                                              "  (commanded controls, overridden by the plant)")),
        ("overrides", "-" if s.get("overrides") is None else
         f"{sum(s['overrides'].values())}  (" + ", ".join(f"{k} {v}" for k, v in s["overrides"].items()) + ")"),
        ("trace miss", "-" if s.get("trace_miss") is None else
         f"{s['trace_miss']['seconds']:g} s behind, deficit up to {s['trace_miss']['max_speed_deficit_kmh']:.1f} "
         f"km/h, {s['trace_miss']['distance_short_m']:.1f} m short; fuel {s['fuel_note']}"),
        ("engine starts", f"{f(s['engine_starts'], 'd')}  ({f(s['engine_starts_per_km'], '.2f')} per km; mode "
                          f"switches {f(s['mode_switches'], 'd')}; shortest engine on / off "
                          f"{f(s['min_engine_on_s'], 'g')} / {f(s['min_engine_off_s'], 'g')} s)"),
        ("policy swaps", f(s["policy_swaps"], "d")),
        ("preview", "none" if not s.get("preview") else
         f"{s['preview']} {s['preview_horizon_s']:g} s ({s['preview_source']}); steps decided without it "
         f"(preview fallbacks) {f(s.get('preview_fallbacks'), 'd')}"),
        ("strategy", f"{s['strategy']} {s['policy'] or '(defaults)'} (sha256 {s['policy_sha256'][:12]})"),
        ("record", (s["record"] or "off") + ("" if s.get("record_complete") in (None, True) else
                                             f"  INCOMPLETE: {s['record_problem']}")),
        ("nodes", ", ".join(f"{k} {describe_exit(v)}" for k, v in s["exit_status"].items())),
    ]
    for e in s["policy_events"]:
        rows.append(("policy event", f"step {e['step']}: {'accepted' if e['accepted'] else 'refused'} "
                                     f"{e['strategy']} {e['path'] or '(defaults)'}"
                                     + ("" if e["accepted"] else f" ({e['reason']})")))
    for p in s.get("problems", []):
        rows.append(("FAILED", p))
    if s["failed_nodes"]:
        rows.append(("FAILED", ", ".join(s["failed_nodes"]) + (f"; logs in {s['log_dir']}" if s["log_dir"] else "")))
    w = max(len(r[0]) for r in rows)
    lines += [f"  {k:<{w}}  {v}" for k, v in rows]
    for name, tail in s.get("log_tail", {}).items():
        lines.append(f"  --- last lines of {name}:")
        lines += [f"    {t}" for t in tail]
    return "\n".join(lines)


__all__ = ["EXIT_FAILED", "EXIT_INTERRUPTED", "EXIT_OK", "EXIT_USAGE", "ems_figures", "format_summary", "summarize"]
