"""mu_e, mu_t, C_p and the thermal ODE against the paper's equations (1)-(4) and Table I."""

import math

import numpy as np
import pytest

from mhems.model import step, thermal
from mhems.model.layout import packed


def test_multipliers_at_20c_by_hand(params):
    P = packed(params).scalars
    # eq. (3): 1 + c_e1 (80 - 20) exp(c_e2 (80 - 20)), c in 1/K = Table I / 1000
    assert thermal.multiplier(20.0, 3.4e-3, 16e-3, P) == pytest.approx(1 + 0.0034 * 60 * math.exp(0.96))
    assert thermal.multiplier(20.0, 3.4e-3, 16e-3, P) == pytest.approx(1.532786, abs=1e-6)
    # eq. (4): transmission
    assert thermal.multiplier(20.0, 4.2e-3, 7.5e-3, P) == pytest.approx(1 + 0.0042 * 60 * math.exp(0.45))
    assert thermal.multiplier(80.0, 3.4e-3, 16e-3, P) == 1.0
    assert thermal.multiplier(95.0, 3.4e-3, 16e-3, P) == 1.0


def test_model_uses_the_multipliers(params):
    _, _, _, s = step((0.0, 3, np.array([20.0, 50.0, 80.0])), (3, 0.0), (10.0, 0.3), params)
    d = np.array([60.0, 30.0, 0.0])
    assert s["mu_e"] == pytest.approx(1 + 3.4e-3 * d * np.exp(16e-3 * d))
    assert s["mu_t"] == pytest.approx(1 + 4.2e-3 * d * np.exp(7.5e-3 * d))
    # the fuel and CVT loss at 20 C are those of 80 C times the multipliers (same operating point
    # only for the fuel at idle, where no CVT is involved)
    _, _, _, idle = step((0.0, 3, np.array([20.0, 80.0])), (3, 0.0), (0.0, 0.0), params)
    assert idle["p_fuel_w"][0] / idle["p_fuel_w"][1] == pytest.approx(s["mu_e"][0])


def test_constant_heat_closed_form(params):
    """With no ambient loss (theta = theta_amb) a constant heat P raises theta by P dt / C_p per step."""
    P = packed(params).scalars
    cap = 180 * 630 * 0.62
    q = 5000.0
    th = 20.0
    for k in range(1, 301):
        th = thermal.next_temp_c(th, q - thermal.ambient_w(th, P), 1.0, P)
    # closed form of C dth/dt = q - cA (th - 20): th = 20 + q/cA (1 - exp(-cA t / C))
    ca = 10 * 2.6
    exact = 20 + q / ca * (1 - math.exp(-ca * 300 / cap))
    assert th == pytest.approx(exact, rel=2e-4)  # forward Euler, dt cA / C = 3.7e-4
    assert thermal.next_temp_c(20.0, q, 1.0, P) == pytest.approx(20 + q / cap)


def test_cap_at_operating_and_floor_at_ambient(params):
    P = packed(params).scalars
    assert thermal.next_temp_c(79.99, 1e6, 1.0, P) == 80.0
    assert thermal.next_temp_c(80.0, -1e6, 1.0, P) == 80.0  # d theta / dt = 0 at theta_op
    assert thermal.next_temp_c(20.5, -1e6, 1.0, P) == 20.0


def test_exhaust_fraction_positive_over_speed_range(params):
    P = packed(params).scalars
    for rpm in (800, 1000, 3000, 6000):
        frac = thermal.exhaust_w(1.0, rpm * math.pi / 30, P)
        assert 0.0 < frac < 1.0
    assert thermal.exhaust_w(1.0, 6000 * math.pi / 30, P) == pytest.approx(0.42 - 2e-4 * 628.3185, rel=1e-6)
