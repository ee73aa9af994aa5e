"""Pushbelt CVT: ratio limits and loss map P_t = mu_t (tau_0 w_in + k_tau |P_out|)(1 + k_i |ln i|)."""

import math

from mhems.model.jit import model_kernel
from mhems.model.layout import KI, KTAU, RMAX, RMIN, TAU0


@model_kernel
def loss_factor(ratio: float, P) -> float:
    """Ratio factor 1 + k_i |ln i| of the loss map [-]."""
    return 1.0 + P[KI] * abs(math.log(ratio))


@model_kernel
def loss_w(w_in_rad_s: float, p_out_abs_w: float, ratio: float, mu_t: float, P) -> float:
    """CVT loss [W] at input speed, output power magnitude and reduction ratio."""
    return mu_t * (P[TAU0] * w_in_rad_s + P[KTAU] * p_out_abs_w) * loss_factor(ratio, P)


@model_kernel
def output_for_input_w(p_in_w: float, w_in_rad_s: float, ratio: float, mu_t: float, P) -> float:
    """Output power P_out >= 0 that leaves ``p_in_w`` at the input after the loss (inverse map).

    Solves P_out - P_t(P_out) = p_in for power flowing from the output to the input side
    (recuperation): P_out = (p_in + mu_t tau_0 w_in c) / (1 - mu_t k_tau c).
    """
    c = loss_factor(ratio, P)
    return (p_in_w + mu_t * P[TAU0] * w_in_rad_s * c) / (1.0 - mu_t * P[KTAU] * c)


@model_kernel
def drive(w_in_rad_s: float, w_out_rad_s: float, p_out_w: float, mu_t: float, P):
    """Drive the car from an input shaft at a given speed (power flows input -> output).

    The ratio is w_in / w_out when it lies in [ratio_min, ratio_max]. When the car is
    slower than the input allows (i > ratio_max) the transmission clutch Ct slips: it
    transmits the car-side torque T = P_out / w_out, the secondary runs at w_in / ratio_max
    and the slip loss is T x slip speed.

    Returns
    -------
    ok, p_in_w, p_cvt_loss_w, p_clutch_loss_w, ratio
        ``ok`` is False when the input is too slow for the car (i < ratio_min).
    """
    if w_in_rad_s <= 0.0 or w_out_rad_s <= 0.0:
        return False, 0.0, 0.0, 0.0, 0.0
    ratio = w_in_rad_s / w_out_rad_s
    if ratio < P[RMIN]:
        return False, 0.0, 0.0, 0.0, ratio
    p_sec = p_out_w
    p_slip = 0.0
    if ratio > P[RMAX]:
        ratio = P[RMAX]
        p_sec = p_out_w * (w_in_rad_s / ratio) / w_out_rad_s
        p_slip = p_sec - p_out_w
    p_t = loss_w(w_in_rad_s, abs(p_sec), ratio, mu_t, P)
    return True, p_sec + p_t, p_t, p_slip, ratio
