"""Drivability figures on hand-made mode sequences with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from mhems.cycles import Cycle
from mhems.drivability import KEYS, DrivabilityCounter, drivability
from mhems.simulate import Trajectory


@pytest.mark.parametrize("pre0,modes,want", [
    # engine on from the start (phi_pre 3): stop, 3 s off, start, 2 s on (2 -> 3 is a switch, not a start), stop
    (3, [3, 3, 1, 1, 1, 2, 3, 1, 1], dict(engine_starts=1, mode_switches=4, min_engine_on_s=2.0,
                                          min_engine_off_s=3.0)),
    # from engine off: the first step's start counts; the off interval cut by the start of the run does not
    (1, [1, 2, 2, 1, 3, 3, 3, 1, 2], dict(engine_starts=3, mode_switches=5, min_engine_on_s=2.0,
                                          min_engine_off_s=1.0)),
    # no switch at all: no complete interval
    (2, [2, 2, 2, 2], dict(engine_starts=0, mode_switches=0, min_engine_on_s=None, min_engine_off_s=None)),
    # one stop only: the off interval runs to the end of the cycle, the on interval began before it
    (3, [3, 1, 1], dict(engine_starts=0, mode_switches=1, min_engine_on_s=None, min_engine_off_s=None)),
    # a previous-mode code with a dwell lock counts as its mode (8 = mode 2 + 3 x 2 steps left)
    (8, [2, 1, 3], dict(engine_starts=1, mode_switches=2, min_engine_on_s=None, min_engine_off_s=1.0)),
])
def test_counts_on_known_sequences(pre0, modes, want):
    d = drivability(modes, pre0, distance_km=0.5, dt_s=1.0)
    assert set(d) == set(KEYS)
    for k, v in want.items():
        assert d[k] == v, k
    assert d["engine_starts_per_km"] == pytest.approx(want["engine_starts"] / 0.5)


def test_time_step_and_incremental_distance():
    c = DrivabilityCounter(mode_prev=3, dt_s=0.5)
    for m, v in zip([3, 1, 1, 1, 1, 2, 2, 2, 1], [10.0] * 9):
        c.update(m, v)
    d = c.summary()
    assert d["min_engine_off_s"] == 2.0 and d["min_engine_on_s"] == 1.5
    assert c.distance_m == pytest.approx(45.0)
    assert d["engine_starts_per_km"] == pytest.approx(1 / 0.045, rel=1e-3)
    assert DrivabilityCounter(1, 1.0).summary()["engine_starts_per_km"] is None  # no distance yet


def test_trajectory_summary_carries_the_figures():
    t = np.arange(7.0)
    cyc = Cycle("hand", "", t, np.array([0.0, 10.0, 20.0, 20.0, 20.0, 10.0, 0.0]))
    n = cyc.n_steps
    mode = np.array([3, 1, 1, 2, 2, 1])
    tr = Trajectory(cyc, np.zeros(n + 1), np.r_[3, mode], np.full(n + 1, 80.0), mode, np.zeros(n),
                    np.zeros(n, dtype=bool), {"fuel_g": np.zeros(n)}, temp_operating_c=80.0, fuel_density_kg_l=0.749)
    d = tr.summary()
    assert (d["engine_starts"], d["mode_switches"], d["min_engine_on_s"], d["min_engine_off_s"]) == (1, 3, 2.0, 2.0)
    assert d["engine_starts_per_km"] == pytest.approx(1 / cyc.distance_km, rel=1e-4)
