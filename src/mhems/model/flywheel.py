"""Flywheel rotor: speed from energy and spin losses c_1 w + c_2 w^2."""

import math

from mhems.model.jit import model_kernel
from mhems.model.layout import JFLY, SPIN_LIN, SPIN_QUAD


@model_kernel
def speed_rad_s(energy_j: float, P) -> float:
    """Rotor speed [rad/s] of kinetic energy ``energy_j`` (E = 0.5 J w^2)."""
    return math.sqrt(2.0 * max(energy_j, 0.0) / P[JFLY])


@model_kernel
def spin_loss_w(w_rad_s: float, P) -> float:
    """Bearing and air losses of the rotor [W]."""
    return P[SPIN_LIN] * w_rad_s + P[SPIN_QUAD] * w_rad_s * w_rad_s
