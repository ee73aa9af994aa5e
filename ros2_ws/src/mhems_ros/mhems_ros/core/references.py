"""The per-step reference of a run (``ReferenceSeries``): from a cycle, or as recorded on
``/mhems/reference`` in an MCAP bag. The cycle player publishes it; the launcher checks the
run against it and simulates it offline. Nothing here imports rclpy.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mhems.bag.errors import BagError
from mhems.cycles import Cycle
from mhems.names import TOPIC_REFERENCE


@dataclass(frozen=True)
class ReferenceSeries:
    """The per-step reference of a run: from a cycle, or as recorded in a bag."""

    cycle_name: str
    cycle_sha256: str
    time_s: tuple[float, ...]
    speed_m_s: tuple[float, ...]
    accel_m_s2: tuple[float, ...]
    source: str

    @property
    def n_steps(self) -> int:
        return len(self.time_s)

    @property
    def dt_s(self) -> float:
        return self.time_s[1] - self.time_s[0] if self.n_steps > 1 else 1.0

    @property
    def end_time_s(self) -> float:
        """t_n, the time at the end of the last step."""
        return self.time_s[-1] + self.dt_s


def series_from_cycle(cycle: Cycle) -> ReferenceSeries:
    n = cycle.n_steps
    return ReferenceSeries(cycle.name, cycle.sha256, tuple(float(t) for t in cycle.time_s[:n]),
                           tuple(float(v) for v in cycle.step_speed_m_s),
                           tuple(float(a) for a in cycle.step_accel_m_s2), cycle.path)


def series_from_bag(path: str | Path) -> ReferenceSeries:
    """The reference recorded on ``/mhems/reference`` in an MCAP bag.

    Raises
    ------
    BagError
        If the bag cannot be read or fails a CRC (of a chunk, or of the data section, which
        covers the metadata records), has no reference topic or messages, mixes cycles, or
        misses steps.
    """
    from mhems.bag.check import verify_bag
    from mhems.bag.reader import read_messages

    path = Path(path)
    try:  # every CRC, the data section's too (it covers the metadata records), as `bag info` does
        verify_bag(path)
    except BagError as exc:
        raise BagError(f"replay: cannot take the reference from {path}: {exc}") from None
    by_step: dict[int, Any] = {}
    names: set[tuple[str, str]] = set()
    n_steps: set[int] = set()
    try:
        for _log, _pub, m in read_messages(path, TOPIC_REFERENCE):
            names.add((str(m.cycle_name), str(m.cycle_sha256)))
            n_steps.add(int(m.n_steps))
            by_step.setdefault(int(m.step), m)
    except BagError as exc:
        raise BagError(f"replay: cannot take the reference from {path}: {exc}") from None
    if not by_step:
        raise BagError(f"replay: {path} has no {TOPIC_REFERENCE} messages")
    if len(names) > 1:
        raise BagError(f"replay: {path} mixes the references of several cycles: "
                       + ", ".join(f"{a} ({b[:12]})" for a, b in sorted(names)))
    if len(n_steps) > 1:
        raise BagError(f"replay: {path}: inconsistent n_steps in {TOPIC_REFERENCE}: {sorted(n_steps)}")
    n = n_steps.pop()
    missing = [k for k in range(n) if k not in by_step]
    if missing:
        head = ", ".join(map(str, missing[:10])) + (" ..." if len(missing) > 10 else "")
        raise BagError(f"replay: {path}: the recorded reference misses {len(missing)} of {n} steps ({head})")
    name, sha = names.pop()
    msgs = [by_step[k] for k in range(n)]
    return ReferenceSeries(name, sha, tuple(float(m.time_s) for m in msgs),
                           tuple(float(m.speed_m_s) for m in msgs),
                           tuple(float(m.accel_m_s2) for m in msgs), str(path))


__all__ = ["ReferenceSeries", "series_from_bag", "series_from_cycle"]
