"""Vehicle road load at the wheels."""

from mhems.model.jit import model_kernel
from mhems.model.layout import CDA, CR, G, MASS, RHO, ROT


@model_kernel
def wheel_power_w(v_m_s: float, a_m_s2: float, P) -> float:
    """Power demanded at the wheels [W] at step-mean speed ``v_m_s`` and acceleration ``a_m_s2``.

    F = f_rot m a + 0.5 rho c_d A v^2 + c_r m g (v > 0). With the step-mean speed the
    inertial work over a step equals the change of kinetic energy exactly.
    """
    m = P[MASS]
    force = P[ROT] * m * a_m_s2 + 0.5 * P[RHO] * P[CDA] * v_m_s * v_m_s
    if v_m_s > 0.0:
        force += P[CR] * m * P[G]
    return force * v_m_s
