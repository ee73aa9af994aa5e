"""The causal engine-stop guard (mhems.strategies.causal.StopReserve): known answers."""

from __future__ import annotations

import pytest

from mhems.model.vehicle import wheel_power_w
from mhems.model.layout import packed
from mhems.strategies.causal import StopReserve


@pytest.fixture(scope="module")
def reserve(plant):
    return StopReserve(plant, 0.0, 0.8)


def test_the_reserve_holds_the_present_speed_through_the_lock(plant, reserve):
    """The 3 s lock leaves 2 steps after this one: the restart energy plus 2 s of the power that
    holds the present speed at 80 % (a deceleration may end), whether the car brakes or cruises."""
    P = packed(plant).scalars
    hold_w = float(wheel_power_w(10.0, 0.0, P))
    want = reserve.e_min + 2 * hold_w * 1.0 / 0.8
    assert reserve.n_rest == 2 and hold_w > 0
    assert reserve.reserve_j(10.0, -1.0) == pytest.approx(want, rel=1e-12)
    assert reserve.reserve_j(10.0, 0.0) == pytest.approx(want, rel=1e-12)
    assert reserve.allows_stop(want, 10.0, -1.0) and not reserve.allows_stop(want - 1.0, 10.0, -1.0)
    # an acceleration asks for its own power
    assert reserve.reserve_j(10.0, 1.0) > want


def test_both_rules(plant, reserve):
    """20 kJ cannot carry 3 s at 20 m/s and 1.5 m/s2; a full rotor carries a cruise."""
    assert not reserve.holds((20_000.0, 3, 80.0), 20.0, 1.5)
    assert reserve.holds((140_000.0, 3, 80.0), 20.0, 0.0)
    # the reserve of a lock is counted on the energy before the step, even when braking
    e = reserve.reserve_j(10.0, -1.0) - 1.0
    assert not reserve.holds((e, 3, 60.0), 10.0, -1.0)
