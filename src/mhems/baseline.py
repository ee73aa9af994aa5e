"""The rule-based baseline over a cycle: the figures of ``mhems simulate``.

Conventional car: engine driving throughout; hybrid: ``mhems.strategy.RuleBased``.
"""

from __future__ import annotations

import os
from typing import Sequence


def baseline(cycle: str, powertrain: str, start: str, params_file: str | Sequence[str] | None = None,
             trace_csv: str | os.PathLike | None = None) -> dict:
    """Forward simulation of the rule-based baseline; the summary of ``mhems simulate --json``.

    ``params_file`` may be a list (a plant file and overlays, later wins); ``trace_csv``
    receives the per-step trace (``mhems.simulate.write_trace_csv``).
    """
    from mhems.cycles import load_cycle
    from mhems.params import load_plant_params
    from mhems.settings import get_setting
    from mhems.simulate import simulate, write_trace_csv
    from mhems.strategy import RuleBased

    setting = get_setting(f"{powertrain}-{start}")
    params = setting.plant(load_plant_params(params_file))
    c = load_cycle(cycle)
    tr = simulate(c, params, setting.initial_state(params), RuleBased(params))
    out = {"setting": setting.name, "powertrain": powertrain, "start": start,
           "strategy": "rule-based" if powertrain == "hybrid" else "engine driving (mode 3)",
           **tr.summary(), "params_sha256": params.sha256, "cycle_sha256": c.sha256}
    if trace_csv is not None:
        out["trace_file"] = str(write_trace_csv(trace_csv, tr))
    return out
