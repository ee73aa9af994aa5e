"""Powertrain temperature (paper eq. 1-2) and the multipliers mu_e, mu_t (eq. 3-4)."""

import math

from mhems.model.jit import model_inline, model_kernel
from mhems.model.layout import CAMB, CX1, CX2, HEAT_CAPACITY, TAMB, TOP


@model_kernel
def multiplier(temp_c: float, c1_per_k: float, c2_per_k: float, P) -> float:
    """mu = 1 + c1 (theta_op - theta) exp(c2 (theta_op - theta)) below theta_op, else 1."""
    d = P[TOP] - temp_c
    if d <= 0.0:
        return 1.0
    return 1.0 + c1_per_k * d * math.exp(c2_per_k * d)


@model_inline
def exhaust_w(p_fuel_w: float, w_e_rad_s: float, P) -> float:
    """Exhaust heat P_x = (c_x1 - c_x2 w_e) P_f [W]."""
    return (P[CX1] - P[CX2] * w_e_rad_s) * p_fuel_w


@model_kernel
def ambient_w(temp_c: float, P) -> float:
    """Convection to ambient P_a = c_a A_a (theta - theta_amb) [W]."""
    return P[CAMB] * (temp_c - P[TAMB])


@model_inline
def next_temp_c(temp_c: float, p_heat_w: float, dt: float, P) -> float:
    """Forward Euler of d(theta)/dt = P_heat / C_p, 0 at theta_op, kept in [theta_amb, theta_op]."""
    if temp_c >= P[TOP]:
        return P[TOP]
    t = temp_c + p_heat_w * dt / P[HEAT_CAPACITY]
    return min(max(t, P[TAMB]), P[TOP])
