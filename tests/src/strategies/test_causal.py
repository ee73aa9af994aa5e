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
    # kept: the restart energy, or what drives the car at 10 m/s (2.67 kJ > 1.82 kJ)
    want = max(reserve.e_min, reserve.k_ratio * 10.0 ** 2) + 2 * hold_w * 1.0 / 0.8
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


def test_the_margin_raises_the_acceleration_of_the_reserve(plant):
    """With a margin m the reserve is the power of the present acceleration plus m, or of
    holding the speed plus m, over the 2 steps left of the lock at 80 %."""
    P = packed(plant).scalars
    r = StopReserve(plant, 0.0, 0.8, accel_margin_m_s2=0.1)
    # kept: what drives the car at the lock's last speed, 10 m/s + the lock's acceleration x 2 s
    def keep(a_x):
        return max(r.e_min, r.k_ratio * (10.0 + 2 * max(a_x, 0.0)) ** 2)

    hold = 2 * float(wheel_power_w(10.0, 0.1, P)) / 0.8
    assert r.reserve_j(10.0, -1.0) == pytest.approx(keep(-1.0) + hold, rel=1e-12)
    assert r.reserve_j(10.0, 0.0) == pytest.approx(keep(0.1) + hold, rel=1e-12)
    assert r.reserve_j(10.0, 0.5) == pytest.approx(keep(0.6) + 2 * float(wheel_power_w(10.0, 0.6, P)) / 0.8, rel=1e-12)
    assert r.reserve_j(10.0, 0.0) > StopReserve(plant, 0.0, 0.8).reserve_j(10.0, 0.0)


def _least_energy(plant, v, a, a_x):
    """The least rotor energy [J] (to 1 J) with which ``stop_holds`` passes from engine driving."""
    from mhems.model.plant import kernel_args
    from mhems.model.layout import NSIG
    import numpy as np

    from mhems.strategies.causal import stop_holds

    args, s = kernel_args(plant), np.empty(NSIG)
    lo, hi = 0.0, plant.flywheel.energy_max_j
    assert stop_holds(hi, 3.0, 80.0, v, a, a_x, *args, s)
    while hi - lo > 1.0:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if stop_holds(mid, 3.0, 80.0, v, a, a_x, *args, s) else (mid, hi)
    return hi


def test_the_lock_is_followed_at_the_extrapolated_acceleration(plant):
    """The present step runs at its own demand; the steps of the lock at a_x: a harder
    acceleration over the lock needs more energy, and a_x = a is the constant-acceleration rule."""
    base = _least_energy(plant, 10.0, 0.5, 0.5)
    harder = _least_energy(plant, 10.0, 0.5, 0.8)
    assert harder > base + 1000.0
    # the present step is not extrapolated: only a_x changes what the lock's later steps ask for
    assert _least_energy(plant, 10.0, 0.8, 0.5) > base


def test_the_margin_is_not_added_while_braking(plant):
    """Braking (a below the cruise band): the lock is followed at the present deceleration; a
    cruise or an acceleration at the present acceleration plus the margin."""
    from mhems.strategies.causal import CRUISE_ACCEL_M_S2

    r = StopReserve(plant, 0.0, 0.8, accel_margin_m_s2=0.3)
    assert r.lock_accel(-0.5) == -0.5
    assert r.lock_accel(-CRUISE_ACCEL_M_S2) == pytest.approx(0.3 - CRUISE_ACCEL_M_S2)
    assert r.lock_accel(0.0) == 0.3 and r.lock_accel(1.0) == 1.3
    assert StopReserve(plant, 0.0, 0.8).lock_accel(1.0) == 1.0


@pytest.mark.parametrize("bad", [-0.1, 10.0, float("nan")])
def test_a_bad_margin_is_refused(plant, bad):
    from mhems.errors import StrategyError

    with pytest.raises(StrategyError, match="accel_margin_m_s2"):
        StopReserve(plant, 0.0, 0.8, accel_margin_m_s2=bad)


def test_the_file_carries_the_margin_and_an_older_file_has_none(plant, flat_sdp):
    """The margin is a training option stored in the file; a file without it (trained before the
    margin existed) runs with the guard it was measured with (0); an option overrides both."""
    from mhems.strategy_file import StrategyFile
    from mhems.strategies import make_strategy

    assert "accel_margin_m_s2" not in flat_sdp.metadata["options"]
    assert make_strategy("sdp", plant, policy=flat_sdp).reserve.margin == 0.0
    md = dict(flat_sdp.metadata, options=dict(flat_sdp.metadata["options"], accel_margin_m_s2=0.1))
    sf = StrategyFile(md, flat_sdp.arrays, where="test file")
    assert make_strategy("sdp", plant, policy=sf).reserve.margin == 0.1
    assert make_strategy("sdp", plant, policy=sf, accel_margin_m_s2=0.2).reserve.margin == 0.2


def test_a_file_whose_margin_is_not_a_number_is_refused_naming_it(plant, flat_sdp):
    from mhems.errors import StrategyFileError
    from mhems.strategy_file import StrategyFile
    from mhems.strategies import make_strategy

    md = dict(flat_sdp.metadata, options=dict(flat_sdp.metadata["options"], accel_margin_m_s2="0.1"))
    with pytest.raises(StrategyFileError, match="bad.npz: option 'accel_margin_m_s2' is '0.1', not a number"):
        make_strategy("sdp", plant, policy=StrategyFile(md, flat_sdp.arrays, where="bad.npz"))
