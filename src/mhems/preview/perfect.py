"""The ``perfect`` preview: the trace itself (a known route: a test bench, a bus line)."""

from __future__ import annotations

from typing import Any

import numpy as np

from mhems.errors import StrategyError
from mhems.preview import trace_window


class PerfectPreview:
    """The trace's speed at t_{k+1} .. t_{k+H} (standstill beyond its end)."""

    name = "perfect"

    def __init__(self, cycle: Any, horizon_steps: int):
        self.cycle = cycle
        self.horizon_steps = int(horizon_steps)

    def predict(self, k: int) -> np.ndarray:
        return trace_window(self.cycle, k, self.horizon_steps)


def make(cycle: Any, horizon_steps: int, **options: Any) -> PerfectPreview:
    if options:
        raise StrategyError(f"perfect preview: unknown option {sorted(options)[0]!r} (it takes none)")
    return PerfectPreview(cycle, horizon_steps)
