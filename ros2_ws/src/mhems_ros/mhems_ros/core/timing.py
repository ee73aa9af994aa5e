"""Sim-time stamps and the latency statistics of the plant."""

from __future__ import annotations

import math
from typing import Any


def stamp(t_msg: Any, t_s: float) -> None:
    """Set a ``builtin_interfaces/Time`` (e.g. ``header.stamp``) to sim time ``t_s`` [s]."""
    sec = math.floor(t_s)
    ns = int(round((t_s - sec) * 1e9))
    if ns >= 1_000_000_000:
        sec, ns = sec + 1, ns - 1_000_000_000
    t_msg.sec = int(sec)
    t_msg.nanosec = ns


def percentile(sorted_values: list[float], q: float) -> float:
    """Nearest-rank percentile of an already sorted list (0 for an empty list)."""
    if not sorted_values:
        return 0.0
    rank = max(1, math.ceil(q / 100.0 * len(sorted_values)))
    return sorted_values[min(rank, len(sorted_values)) - 1]

