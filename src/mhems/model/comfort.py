"""Comfort constraints on driving modes and mode switches (paper Sec. III, ``modes`` in
params/plant.yaml): the minimum engine-on and engine-off times, and the modes forbidden by
the driving condition. The per-switch penalty table is applied in ``plant.finish``.

**The previous-mode state code.** A minimum dwell time needs the time the engine has spent
in its current state. It is carried in the state's second component, phi_pre, as an
integer code (docs/MODEL.md, "Comfort constraints")::

    code = phi_pre + 3 * lock          phi_pre = the mode of the previous step (1, 2, 3)
    lock = steps the engine must still stay in its state (on: modes 2, 3; off: mode 1)

An engine start (leaving mode 1) sets ``lock = n_on - 1``, an engine stop (entering mode 1)
``lock = n_off - 1`` (the step just taken counts), every other step ``max(lock - 1, 0)``;
while ``lock > 0`` a control that changes the engine state is infeasible. ``n_on`` and
``n_off`` are ``modes.engine_on_min_s`` / ``engine_off_min_s`` in steps (rounded up; 0 or 1
step: no constraint). A free state (lock 0) has ``code == phi_pre``: without dwell times
every code is the plain mode 1, 2 or 3, as before the constraints existed, and a run starts
free (x(0) has lock 0: the setting does not say how long its engine has been running).

Why a code and not a fourth state: the contract ``step(x, u, w, params)``, the plant's state
message and every caller keep x = (E_r, phi_pre, theta_p); the DP already treats phi_pre
exactly (no interpolation), so the lock is exact too.

Switches between modes 2 and 3 leave the engine running (only the flywheel clutch Cf
changes): they are not dwell-constrained, only penalised (``modes.switch_penalty_g``) and
subject to the acceleration rule.

Condition-dependent rules (``inf`` disables each):

* ``mode1_speed_max_kmh``: no flywheel driving (engine off) above this step-mean speed;
* ``switch_accel_max_m_s2``: no mode switch while the car accelerates harder than this.

All rules concern the hybrid: the conventional car never switches.
"""

from __future__ import annotations

import math

from mhems.model.jit import model_inline, model_kernel
from mhems.model.layout import AMAX, DWELL_OFF, DWELL_ON, HYBRID, V1MAX, dwell_steps  # noqa: F401 (re-exported)

#: Largest code a uint8 (PlantState.mode_prev, the policy file's axis) can carry.
CODE_MAX = 255


@model_inline
def decode(code):
    """(phi_pre, lock) of a previous-mode code (an int >= 1)."""
    lock = (code - 1) // 3
    return code - 3 * lock, lock


@model_inline
def code_ok(code, P):
    """True for a code that is a state: phi_pre 1..3 with a lock below its engine state's
    minimum dwell (the conventional car: no lock)."""
    if code < 1:
        return False
    m, lock = decode(code)
    if P[HYBRID] < 0.5:
        return code <= 3
    n = P[DWELL_OFF] if m == 1 else P[DWELL_ON]
    return lock == 0 or lock < n


@model_inline
def lock_allows(code, m):
    """Whether the dwell lock of ``code`` allows the control mode ``m`` (an engine start or
    stop needs lock 0)."""
    m_pre, lock = decode(code)
    return lock == 0 or (m_pre == 1) == (m == 1)


@model_inline
def forbidden(code, m, v, a, P):
    """True where a comfort rule forbids mode ``m`` from the state code ``code`` at the
    step-mean speed ``v`` [m/s] and acceleration ``a`` [m/s2] (hybrid only)."""
    if P[HYBRID] < 0.5:
        return False
    if not lock_allows(code, m):
        return True
    if m == 1 and v > P[V1MAX]:
        return True
    m_pre = decode(code)[0]
    if m != m_pre and a > P[AMAX]:
        return True
    return False


@model_inline
def allowed_modes(code, v, a, P):
    """(mode 1, mode 2, mode 3) not ``forbidden`` from ``code`` at (v, a), decoded once (the
    DP's per-state entry, ``plant.step_controls``)."""
    if P[HYBRID] < 0.5:
        return True, True, True
    m_pre, lock = decode(code)
    switch_ok = not (a > P[AMAX])
    ok1 = (switch_ok or m_pre == 1) and not (v > P[V1MAX]) and (lock == 0 or m_pre == 1)
    ok2 = (switch_ok or m_pre == 2) and (lock == 0 or m_pre != 1)
    ok3 = (switch_ok or m_pre == 3) and (lock == 0 or m_pre != 1)
    return ok1, ok2, ok3


@model_inline
def next_code_int(code, m, P):
    """The code after a step with mode ``m`` from ``code`` (both ints)."""
    if P[HYBRID] < 0.5:
        return m
    m_pre, lock = decode(code)
    if (m_pre == 1) != (m == 1):  # engine start or stop
        n = P[DWELL_OFF] if m == 1 else P[DWELL_ON]
        lock = max(int(n) - 1, 0)
    else:
        lock = max(lock - 1, 0)
    return m + 3 * lock


@model_kernel
def next_code(phi_pre, phi, P):
    """phi_pre of the next state after a step with mode ``phi`` from ``phi_pre`` (floats, as
    ``step_one`` takes them); an input that is not a valid mode or code gives ``phi``
    rounded (the step is infeasible anyway)."""
    if not (phi >= 0.5 and phi <= 3.5 and phi_pre >= 0.5 and phi_pre <= CODE_MAX + 0.5):
        return phi if phi != phi else float(math.floor(phi + 0.5))
    return float(next_code_int(int(phi_pre + 0.5), int(phi + 0.5), P))


# --- Python helpers (not compiled) ---------------------------------------------------------
def mode_of(code: int) -> int:
    """The previous mode phi_pre (1..3) of a state code."""
    return int(code) - 3 * ((int(code) - 1) // 3)


def lock_of(code: int) -> int:
    """Steps the engine must still stay in its state, from a state code."""
    return (int(code) - 1) // 3


def state_codes(n_on: int, n_off: int) -> tuple[int, ...]:
    """Every code of the hybrid's phi_pre axis, ascending: modes 1..3 free, then the locked."""
    out = []
    for lock in range(max(n_on, n_off)):
        for m in (1, 2, 3):
            if lock == 0 or lock < (n_off if m == 1 else n_on):
                out.append(m + 3 * lock)
    return tuple(out)
