"""The causal strategies' engine-stop guard (mhems.strategies.stop_guard, causal.StopReserve):
known numbers, the chain check, the preview's trust, and a formerly-overriding case."""

from __future__ import annotations

import numpy as np
import pytest

from mhems.cycles import Cycle, load_cycle
from mhems.model.interp import Q_INF
from mhems.model.plant import State
from mhems.simulate import simulate
from mhems.strategies import make_strategy, stop_guard
from mhems.strategies.causal import StopReserve
from mhems.strategies.stop_guard import TRUST_ERROR_M_S, TRUST_STEPS, PreviewTrust, StopGuard
from mhems.strategy_file import StrategyFile

KMH = 1 / 3.6


@pytest.fixture(scope="module")
def hwfet_stop():
    """HWFET step 255 (77.49 km/h, -0.045 m/s2), where the SDP trained on the five paper
    cycles stopped the engine on 31.3 kJ: the driver then accelerated (+0.22 m/s2), the rotor
    fell to 11.3 kJ, below what drives the car at 78 km/h, and the plant's guard started the
    engine by the starter (1 override)."""
    c = load_cycle("hwfet")
    return c, float(c.step_speed_m_s[255]), float(c.step_accel_m_s2[255])


@pytest.fixture()
def margin_sdp(flat_sdp):
    """The flat sdp file with the margin that ``mhems train`` writes (0.1 m/s2)."""
    md = dict(flat_sdp.metadata, options={**flat_sdp.metadata["options"], "accel_margin_m_s2": 0.1})
    return StrategyFile(md, flat_sdp.arrays)


def test_the_rotor_must_keep_what_drives_the_car_at_the_lock_s_last_speed(plant):
    r = StopReserve(plant, 0.0, 0.8, accel_margin_m_s2=0.1)
    # 0.5 J_f (i_g ratio_min i_fd / r_w)^2 v^2: 12.52 kJ at 78 km/h, 5.15 kJ at 50 km/h
    assert r.k_ratio * (78 * KMH) ** 2 == pytest.approx(12_520.2, rel=1e-4)
    assert r.k_ratio * (50 * KMH) ** 2 == pytest.approx(5_144.6, rel=1e-4)
    # at standstill it is the restart energy (1.82 kJ), as before (no wheel power at v = 0)
    assert r.reserve_j(0.0, 0.0) == pytest.approx(1_822.5, abs=0.1) == r.e_min


def test_the_guard_refuses_the_hwfet_stop_and_allows_it_with_more_energy(plant, hwfet_stop):
    _c, v, a = hwfet_stop
    r = StopReserve(plant, 0.0, 0.8, accel_margin_m_s2=0.1)
    g = StopGuard(r)
    assert v / KMH == pytest.approx(77.49, abs=0.01) and a == pytest.approx(-0.0447, abs=1e-4)
    # keep 12.47 kJ (21.63 m/s at the lock's end) + 2 s of the power at +0.1 m/s2 over 0.8
    assert r.reserve_j(v, a) == pytest.approx(33_437.8, abs=1.0)
    assert not g.allows_stop((31_299.0, 3, 80.0), v, a)  # what the SDP did
    assert g.allows_stop((35_000.0, 3, 80.0), v, a)
    assert g.allows_stop((5_000.0, 1, 80.0), v, a)  # the engine is off already: no new lock


def _slice(cycle: Cycle, lo: int, hi: int) -> Cycle:
    return Cycle("slice", "", np.arange(hi - lo + 1, dtype=np.float64), cycle.speed_kmh[lo:hi + 1].copy())


def test_the_hwfet_case_has_no_override_and_the_stop_would_have_had_one(plant, margin_sdp, hwfet_stop):
    c = _slice(hwfet_stop[0], 255, 262)
    x0 = State(31_299.0, 3, 80.0)
    s = make_strategy("sdp", plant, policy=margin_sdp)  # cost-to-go 0: it stops wherever the guard lets it
    tr = simulate(c, plant, x0, s.controller())
    assert tr.overrides == {"sigma": 0, "engine": 0, "starter": 0, "trace_miss": 0}
    assert int(tr.mode[0]) == 3

    def stop_first(k, x, v, a):  # the stop the guard refused, then the strategy
        return (1, 0.0) if k == 0 else s.controller()(k, x, v, a)

    forced = simulate(c, plant, x0, stop_first)
    assert forced.overrides["starter"] == 1  # the case the guard is for: this test can fail


def test_the_chain_check_refuses_a_stop_into_a_dead_end_of_the_sdp(plant, flat_sdp):
    s = make_strategy("sdp", plant, policy=flat_sdp)
    g = s.stop_guard
    x, v, a = (60_000.0, 3, 60.0), 10.0, 0.0
    assert g.allows_stop(x, v, a, chain_bin=1)
    # the same file with +inf in every locked class of mode 1 (the codes 4, 7: a lock running)
    arrays = dict(flat_sdp.arrays)
    q = arrays["cost_q"].copy()
    for c, code in enumerate(arrays["mode_prev_axis"]):
        if int(code) in (4, 7):
            q[:, :, c, :] = Q_INF
    arrays["cost_q"] = q
    dead = make_strategy("sdp", plant, policy=StrategyFile(flat_sdp.metadata, arrays))
    assert not dead.stop_guard.allows_stop(x, v, a, chain_bin=1)
    assert dead.stop_guard.allows_stop(x, v, a)  # without the chain: the reserve alone lets it
    assert dead.stop_guard.allows_stop((60_000.0, 1, 60.0), v, a, chain_bin=1)  # off already


def test_the_preview_is_trusted_after_it_has_been_right_and_not_after_a_miss():
    t = PreviewTrust(3, 15, 1.0)
    speed = lambda j: 5.0 + 0.5 * j  # noqa: E731 - the car's speed at t_j [m/s]
    for k in range(3 + TRUST_STEPS):
        assert not t.trusted()
        v, a = 0.5 * (speed(k) + speed(k + 1)), 0.5  # the step-mean speed and acceleration
        t.record(k, np.array([speed(k + i) for i in range(1, 16)]), v, a)
    assert t.trusted()
    k = 3 + TRUST_STEPS
    t.record(k, np.array([speed(k + i) + (3.0 if i == 3 else 0.0) for i in range(1, 16)]), 0.5 * (speed(k) + speed(k + 1)), 0.5)
    assert t.trusted()  # that preview is judged three steps later
    for j in range(k + 1, k + 4):
        t.record(j, np.array([speed(j + i) for i in range(1, 16)]), 0.5 * (speed(j) + speed(j + 1)), 0.5)
    assert not t.trusted()  # off by 3 m/s > TRUST_ERROR_M_S at t_{k+3}
    assert TRUST_ERROR_M_S < 3.0
    t.record(k + 10, np.zeros(15), 0.0, 0.0)  # a gap starts over
    assert not t.trusted()


def test_the_variability_margin_is_the_factor_times_the_median_change(plant, monkeypatch):
    g = StopGuard(StopReserve(plant, 0.0, 0.8, accel_margin_m_s2=0.1))
    for k, a in enumerate((0.0, 0.5, 0.5, 0.5, 0.5)):  # one jump (a phase change): median 0
        g.observe(k, 10.0, a)
    monkeypatch.setattr(stop_guard, "VARIABILITY_FACTOR", 3.0)
    assert g.extra_margin_m_s2() == 0.0
    for k, a in enumerate((0.0, 0.2, -0.1, 0.3, 0.0, 0.4), start=5):  # a driver who wavers
        g.observe(k, 10.0, a)
    # the last five changes: 0.3, 0.3, 0.4, 0.3, 0.4 -> median 0.3
    assert g.extra_margin_m_s2() == pytest.approx(0.9)
    g.observe(20, 10.0, 0.0)  # a gap forgets
    assert g.extra_margin_m_s2() == 0.0
    monkeypatch.setattr(stop_guard, "VARIABILITY_FACTOR", 0.0)  # the default: off
    assert stop_guard.VARIABILITY_FACTOR == 0.0
