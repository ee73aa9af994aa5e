"""A strategy over a cycle, forward-simulated: the figures of ``mhems simulate``.

Default: the rule-based baseline (conventional car: engine driving throughout; hybrid:
``mhems.strategies.rule_based``); any strategy of the registry (``mhems.strategies``).
"""

from __future__ import annotations

import os
from typing import Callable, Sequence


def baseline(cycle: str, powertrain: str, start: str, params_file: str | Sequence[str] | None = None,
             trace_csv: str | os.PathLike | None = None, *, strategy: str = "rule-based",
             policy: str | os.PathLike | None = None, progress: Callable[[int, int], None] | None = None) -> dict:
    """Forward simulation of ``strategy``; the summary of ``mhems simulate --json``.

    ``params_file`` may be a list (a plant file and overlays, later wins); ``trace_csv``
    receives the per-step trace (``mhems.simulate.write_trace_csv``); ``policy`` is the file
    of ``dp-policy``. The summary carries the plant's ``overrides`` by kind, the
    ``trace_miss`` and ``fuel_valid`` (False only for a trace miss beyond the tolerance of
    ``params/overrides.yaml``; ``mhems simulate`` then exits 1). ``progress``: as
    ``mhems.simulate.simulate``'s.
    """
    from mhems.cycles import load_cycle
    from mhems.params import load_plant_params
    from mhems.settings import get_setting
    from mhems.simulate import simulate, write_trace_csv
    from mhems.strategies import make_strategy

    setting = get_setting(f"{powertrain}-{start}")
    params = setting.plant(load_plant_params(params_file))
    c = load_cycle(cycle)
    # a DP policy is checked against this cycle as it is loaded, before anything is built on it
    run_cycle = {"cycle_sha256": c.sha256, "cycle_name": c.name, "cycle_n_steps": c.n_steps}
    s = make_strategy(strategy, params, policy=policy, **(run_cycle if strategy == "dp-policy" else {}))
    tr = simulate(c, params, setting.initial_state(params), s.controller(), progress=progress)
    name = strategy if powertrain == "hybrid" or strategy != "rule-based" else "engine driving (mode 3)"
    out = {"setting": setting.name, "powertrain": powertrain, "start": start, "strategy": name,
           "policy": s.source, **tr.summary(), "params_sha256": params.sha256, "cycle_sha256": c.sha256}
    if trace_csv is not None:
        out["trace_file"] = str(write_trace_csv(trace_csv, tr))
    return out


def overrides_text(overrides: dict[str, int], trace_miss: dict[str, float]) -> str:
    """``overrides 3 (starter 3), trace miss 0 s`` for the one-line reports."""
    n = sum(overrides.values())
    kinds = ", ".join(f"{k} {v}" for k, v in overrides.items() if v)
    text = f"overrides {n}" + (f" ({kinds})" if kinds else "")
    if trace_miss["seconds"] > 0:
        return (text + f", trace miss {trace_miss['seconds']:g} s (deficit up to "
                f"{trace_miss['max_speed_deficit_kmh']:.1f} km/h, {trace_miss['distance_short_m']:.1f} m short)")
    return text + ", trace miss 0 s"
