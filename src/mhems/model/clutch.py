"""Slipping clutch into a slower rotor, in closed form over one step."""

import math

from mhems.model.jit import model_kernel



@model_kernel
def charge_slow_rotor(torque_nm, w_fast, w_slow0, inertia, energy_cap_j, dt):
    """Torque-limited charge of a slower rotor through a slipping clutch over ``dt``.

    The clutch transmits a constant torque T from the faster side (speed ``w_fast``) to a
    rotor of inertia J starting at ``w_slow0``. Its speed rises linearly, so over the step
    the rotor gains T (w0 + w1)/2 dt with w1 = w0 + T dt / J (exactly 0.5 J (w1^2 - w0^2)),
    and the slip loss is T w_fast dt minus that. A rotor at rest gains T^2 dt^2 / (2 J).
    T is capped so that the rotor does not pass the fast side (the clutch would lock) and
    does not gain more than ``energy_cap_j``.

    Returns
    -------
    torque_nm, energy_gain_j, slip_loss_j
    """
    t_lock = inertia * max(w_fast - w_slow0, 0.0) / dt
    t = min(torque_nm, t_lock)
    if energy_cap_j <= 0.0:
        t = 0.0
    else:
        # gain(T) = T dt w0 + T^2 dt^2 / (2 J) <= cap
        t_cap = (-w_slow0 + math.sqrt(w_slow0 * w_slow0 + 2.0 * energy_cap_j / inertia)) * inertia / dt
        t = min(t, t_cap)
    t = max(t, 0.0)
    w1 = w_slow0 + t * dt / inertia
    gain = t * 0.5 * (w_slow0 + w1) * dt
    return t, gain, t * w_fast * dt - gain
