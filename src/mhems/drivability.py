"""Drivability figures of a run: engine starts, mode switches, shortest engine-on / -off time.

One definition for every consumer: the offline runs (``mhems.simulate.Trajectory.drivability``,
``DPResult.summary``, the paper table) and the closed loop (the plant node feeds a
``DrivabilityCounter`` step by step and reports it in ``EmulationStats``).

* an **engine start** is a step that leaves mode 1 (phi_pre = 1, phi != 1), the first step
  included (it leaves the setting's initial mode);
* a **mode switch** is a step whose mode differs from the previous one;
* an **engine-on interval** is a maximal run of steps in modes 2 or 3, an **engine-off
  interval** one in mode 1; the shortest of each counts only intervals that begin with an
  engine start or stop inside the run and end with the opposite one (an interval cut by the
  start or the end of the cycle says nothing about a minimum dwell). None when there is none.

>>> c = DrivabilityCounter(mode_prev=3, dt_s=1.0)
>>> for m in (3, 1, 1, 2, 3, 1, 1, 1):
...     c.update(m, 10.0)
>>> d = c.summary()
>>> d["engine_starts"], d["mode_switches"], d["min_engine_on_s"], d["min_engine_off_s"]
(1, 4, 2.0, 2.0)
"""

from __future__ import annotations

import math
from typing import Any, Iterable

from mhems.model.comfort import mode_of

#: Keys of ``DrivabilityCounter.summary`` (the JSON of every run carries them).
KEYS = ("engine_starts", "engine_starts_per_km", "mode_switches", "min_engine_on_s", "min_engine_off_s")


class DrivabilityCounter:
    """Engine starts, mode switches and the shortest complete engine-on / -off intervals,
    updated one step at a time.

    Parameters
    ----------
    mode_prev : int
        phi_pre of the initial state (a previous-mode code: its mode counts).
    dt_s : float
        Time step [s].
    """

    __slots__ = ("dt_s", "mode", "engine_on", "inside", "run_steps", "engine_starts", "mode_switches",
                 "min_on_steps", "min_off_steps", "distance_m", "steps")

    def __init__(self, mode_prev: int, dt_s: float) -> None:
        self.dt_s = float(dt_s)
        self.mode = mode_of(mode_prev)
        self.engine_on = self.mode != 1
        self.inside = False  # the current interval began with a start or stop inside the run
        self.run_steps = 0
        self.engine_starts = 0
        self.mode_switches = 0
        self.min_on_steps: int | None = None
        self.min_off_steps: int | None = None
        self.distance_m = 0.0
        self.steps = 0

    def update(self, mode: int, speed_m_s: float = 0.0) -> None:
        """Count the step taken in ``mode`` at the step-mean ``speed_m_s`` [m/s]."""
        mode = int(mode)
        on = mode != 1
        if mode != self.mode:
            self.mode_switches += 1
        if self.mode == 1 and on:
            self.engine_starts += 1
        if on != self.engine_on:  # an interval ends here
            if self.inside:
                if self.engine_on:
                    self.min_on_steps = self.run_steps if self.min_on_steps is None else min(self.min_on_steps,
                                                                                              self.run_steps)
                else:
                    self.min_off_steps = self.run_steps if self.min_off_steps is None else min(self.min_off_steps,
                                                                                                self.run_steps)
            self.inside = True
            self.run_steps = 0
            self.engine_on = on
        self.run_steps += 1
        self.mode = mode
        self.steps += 1
        if math.isfinite(speed_m_s):
            self.distance_m += float(speed_m_s) * self.dt_s

    def summary(self, distance_km: float | None = None) -> dict[str, Any]:
        """The figures (``KEYS``); per km over ``distance_km`` (default: the distance counted)."""
        km = self.distance_m / 1000.0 if distance_km is None else float(distance_km)
        return {
            "engine_starts": self.engine_starts,
            "engine_starts_per_km": round(self.engine_starts / km, 4) if km > 0 else None,
            "mode_switches": self.mode_switches,
            "min_engine_on_s": None if self.min_on_steps is None else self.min_on_steps * self.dt_s,
            "min_engine_off_s": None if self.min_off_steps is None else self.min_off_steps * self.dt_s,
        }


def drivability(modes: Iterable[int], mode_prev0: int, distance_km: float, dt_s: float = 1.0) -> dict[str, Any]:
    """The drivability figures (``KEYS``) of a run with the modes ``modes`` from the initial
    previous-mode code ``mode_prev0`` over ``distance_km``."""
    c = DrivabilityCounter(mode_prev0, dt_s)
    for m in modes:
        c.update(int(m))
    return c.summary(distance_km)
