"""The plant: one step of the mechanical hybrid (or its conventional counterpart).

``step(x, u, w, params) -> (x_next, stage_cost_g, infeasible, signals)`` is the single model
contract of mhems. The DP calls it on whole state x control grids, the plant node and the
baseline simulation on scalars. It broadcasts like numpy and never raises in its hot path:
infeasibility is a boolean mask.

State x = (E_r [J], phi_pre, theta_p [degC]); control u = (phi [1..3], sigma [0..1]);
exogenous w = (v [m/s], a [m/s^2]) (step-mean speed and step acceleration of the cycle).
phi_pre is the previous mode (1..3) plus 3 x the steps left of a minimum engine-on or
engine-off time (``mhems.model.comfort``; without dwell times it is the previous mode);
``step`` returns the next code, ``comfort.next_code`` computes it for scalar callers.
Comfort rules (the dwell lock, modes forbidden by speed or acceleration) and the switch
penalties are part of the model: a control they forbid is infeasible for every caller.

Modes (docs/MODEL.md has the full derivation):

* phi = 1, flywheel driving: engine off (Ce open). The rotor drives or brakes the car through
  the CVT; below the ratio range the transmission clutch Ct slips (launch), a rotor slower than
  the car can only be charged, through the slipping flywheel clutch Cf (closed form).
* phi = 2, hybrid driving: engine and rotor both on the primary shaft, engine speed = rotor
  speed / i_f. The engine drives the car and gives the fraction sigma of its spare torque to
  the rotor. Braking power also goes to the rotor.
* phi = 3, engine driving: the engine drives the car on its best operating point (static
  optimisation of the ratio); the rotor idles (spin loss only). Braking: the rotor recuperates
  as in mode 1 and the engine idles (Ce open). Conventional car: friction brakes.

Every step reports its power flows; they close the mechanical balance
``P_e - P_flywheel = P_wheel + P_fd + P_t + P_c + P_spin + P_brake + P_start`` to round-off
(``P_flywheel`` = dE_r/dt, ``P_wheel`` < 0 when braking), and the heat into the powertrain is
``P_heat = (P_f - P_e - P_x) + P_t + P_c + P_start - P_a``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from mhems.model import clutch, comfort, cvt, engine, flywheel, thermal, vehicle
from mhems.model.jit import model_inline, model_kernel
from mhems.model.layout import (
    CE1, CE2, CT1, CT2, DT, EMAX, ESTART, ETAFD, HYBRID, FLY_GEAR_RATIO, IFD, JFLY, LHV, NSIG, RMAX, RMIN,
    RESTART_FLY, RESTART_MIN, RW, ENGAGE_MIN, S_FUEL, S_MUE, S_MUT, S_PA, S_PBRAKE, S_PC, S_PE, S_PEN, S_PF, S_PFD, S_PFLY, S_PHEAT,
    S_PSPIN, S_PSTART, S_PT, S_PW, S_PX, S_RATIO, S_TE, S_WE, S_WF, SIGNALS, STARTEFF, WIDLE,
    WMAX, WMIN, packed,
)
from mhems.model.layout import CX1, CX2, HEAT_CAPACITY, TAMB, TFRIC, TOP, USEMAP, WILLANS_EFF  # the DP's fast entry
from mhems.params import PlantParams


class State(NamedTuple):
    """Plant state x = (E_r, phi_pre, theta_p); ``mode_prev`` is the previous-mode code
    (``mhems.model.comfort``: the previous mode 1..3 when no dwell lock is running)."""

    rotor_energy_j: float
    mode_prev: int
    temp_powertrain_c: float


@model_kernel
def _recuperate(p_avail_w, w_out, w_p0, e0, spin_w, mu_t, P):
    """Take braking power ``p_avail_w`` (> 0, at the CVT output) into the rotor.

    Returns (p_sec_used_w, p_t_w, p_c_w, rotor_gain_j, ratio). Nothing is taken (the clutches
    open and the friction brakes do the work) when the rotor is faster than the car allows,
    when the CVT loss would exceed the braking power, or when the rotor is full.
    """
    dt = P[DT]
    cap_j = P[EMAX] - e0 + spin_w * dt  # rotor energy room over the step (spin loss included)
    if w_out <= 0.0 or p_avail_w <= 0.0 or cap_j <= 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    if w_p0 > P[RMAX] * w_out:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    if w_p0 >= P[RMIN] * w_out:  # ratio fits: no slip
        ratio = w_p0 / w_out
        p_prim = p_avail_w - cvt.loss_w(w_p0, p_avail_w, ratio, mu_t, P)
        if p_prim <= 0.0:
            return 0.0, 0.0, 0.0, 0.0, 0.0
        p_prim = min(p_prim, cap_j / dt)
        p_sec = min(cvt.output_for_input_w(p_prim, w_p0, ratio, mu_t, P), p_avail_w)
        return p_sec, p_sec - p_prim, 0.0, p_prim * dt, ratio
    # rotor slower than the car at the smallest ratio: Cf slips, closed form (clutch.py)
    ratio = P[RMIN]
    w_in = ratio * w_out
    p_prim = p_avail_w - cvt.loss_w(w_in, p_avail_w, ratio, mu_t, P)
    if p_prim <= 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    j_p = P[JFLY] * P[FLY_GEAR_RATIO] * P[FLY_GEAR_RATIO]  # rotor inertia seen on the primary shaft
    t, gain, slip_j = clutch.charge_slow_rotor(p_prim / w_in, w_in, w_p0, j_p, cap_j, dt)
    if t <= 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    p_prim = t * w_in
    p_sec = min(cvt.output_for_input_w(p_prim, w_in, ratio, mu_t, P), p_avail_w)
    return p_sec, p_sec - p_prim, slip_j / dt, gain, ratio


@model_kernel
def road_load(v, a, P):
    """(P_wheel, w_out, P_out) of a step: wheel power [W], the CVT secondary speed the car
    asks for [rad/s] and the power at the CVT output [W] (final-drive loss included)."""
    p_w = vehicle.wheel_power_w(v, a, P)
    w_out = v / P[RW] * P[IFD]
    if p_w >= 0.0:
        p_out = p_w / P[ETAFD]
    else:
        p_out = p_w * P[ETAFD]
    return p_w, w_out, p_out


@model_kernel
def temp_terms(theta0, P):
    """(mu_e, mu_t, P_ambient) at the powertrain temperature ``theta0``."""
    mu_e = thermal.multiplier(theta0, P[CE1], P[CE2], P)
    mu_t = thermal.multiplier(theta0, P[CT1], P[CT2], P)
    return mu_e, mu_t, thermal.ambient_w(theta0, P)


@model_kernel
def rotor_terms(e0, hybrid, P):
    """(rotor speed, its speed on the primary shaft, spin loss [W]) at rotor energy ``e0``."""
    w_f0 = flywheel.speed_rad_s(e0, P) if hybrid else 0.0
    w_p0 = w_f0 / P[FLY_GEAR_RATIO]
    spin = flywheel.spin_loss_w(w_f0, P) if hybrid else 0.0
    spin = min(spin, e0 / P[DT])  # an idling rotor cannot lose more than it holds
    return w_f0, w_p0, spin


@model_kernel
def mode1(e0, w_p0, spin, w_out, p_out, mu_t, P):
    """Flywheel driving (engine off). Returns (ok, P_t, P_c, ratio, rotor energy in [J],
    power through Ct at the CVT output [W])."""
    ok = True
    p_t = 0.0
    p_c = 0.0
    ratio = 0.0
    p_rotor_in = 0.0
    p_sec_used = 0.0
    if p_out > 0.0:
        ok, p_in, p_t, p_c, ratio = cvt.drive(w_p0, w_out, p_out, mu_t, P)
        p_rotor_in = -p_in * P[DT]
        p_sec_used = p_out
    elif p_out < 0.0:
        p_sec, p_t, p_c, gain, ratio = _recuperate(-p_out, w_out, w_p0, e0, spin, mu_t, P)
        p_rotor_in = gain
        p_sec_used = -p_sec
    return ok, p_t, p_c, ratio, p_rotor_in, p_sec_used


@model_kernel
def mode2_drive(w_p0, w_out, p_out, mu_t, P, tq_w, tq_t):
    """Hybrid driving up to the choice of sigma (everything sigma does not change).

    Returns (ok, w_e, P_cvt_in, P_t, P_c, ratio, P_sec_used, T_drive, T_spare): the engine
    torque is T_drive + sigma T_spare (``mode2_engine``).
    """
    ok = True
    w_e = w_p0
    if w_e < P[WMIN] * (1 - 1e-12) or w_e > P[WMAX] * (1 + 1e-12):
        ok = False
    w_e = min(max(w_e, P[WMIN]), P[WMAX])
    p_cvt_in = 0.0
    p_t = 0.0
    p_c = 0.0
    ratio = 0.0
    p_sec_used = 0.0
    if p_out > 0.0:
        drive_ok, p_cvt_in, p_t, p_c, ratio = cvt.drive(w_e, w_out, p_out, mu_t, P)
        if not drive_ok:
            ok = False
        p_sec_used = p_out
    else:
        ratio = P[RMAX] if w_out <= 0.0 else min(max(w_e / w_out, P[RMIN]), P[RMAX])
        fits = w_out > 0.0 and P[RMIN] * w_out <= w_e <= P[RMAX] * w_out
        if p_out < 0.0 and fits:  # braking power flows to the primary shaft
            p_t = cvt.loss_w(w_e, -p_out, ratio, mu_t, P)
            p_cvt_in = p_out + p_t
            p_sec_used = p_out
        else:  # Ct open, the CVT spins with the primary shaft
            p_t = cvt.loss_w(w_e, 0.0, ratio, mu_t, P)
            p_cvt_in = p_t
    t_drive = max(p_cvt_in / w_e, 0.0)
    t_max = engine.max_torque_nm(w_e, tq_w, tq_t)
    if t_drive > t_max:
        ok = False
    return ok, w_e, p_cvt_in, p_t, p_c, ratio, p_sec_used, t_drive, max(t_max - t_drive, 0.0)


@model_inline
def mode2_engine(sigma, w_e, p_cvt_in, t_drive, t_spare, P):
    """(P_e [W], rotor energy in [J]) of hybrid driving with the fraction ``sigma`` of the
    spare torque going to the rotor."""
    t_e = t_drive + sigma * t_spare
    p_e = t_e * w_e
    return p_e, (p_e - p_cvt_in) * P[DT]


@model_kernel
def mode3_coast(e0, w_p0, spin, w_out, p_out, mu_t, hybrid, P):
    """Engine mode when the car does not ask for traction (P_out <= 0): the engine idles, the
    rotor recuperates as in mode 1 (hybrid). Returns (w_e, P_t, P_c, ratio, rotor energy
    in, P_sec_used). With P_out > 0 the engine drives on ``engine.best_operating_point``."""
    if hybrid and p_out < 0.0:
        _ok, p_t, p_c, ratio, p_rotor_in, p_sec_used = mode1(e0, w_p0, spin, w_out, p_out, mu_t, P)
        return P[WIDLE], p_t, p_c, ratio, p_rotor_in, p_sec_used
    return P[WIDLE], 0.0, 0.0, 0.0, 0.0, 0.0


@model_inline
def finish(e0, theta0, m, m_pre, hybrid, engine_on, w_e, p_e, p_t, p_c, p_rotor_in, p_sec_used, spin,
           mu_e, p_a, p_w, p_out, P, map_w, map_t, map_f, pen):
    """What every mode shares after its power flows: the engine start, the rotor energy and
    its limits, fuel, heat, temperature, friction brakes and the switch penalty.

    Returns (E_r next, theta next, fuel [g], penalty [g], infeasible, P_e (start work
    included), P_f, P_x, P_heat, P_brake, P_fd, P_start).
    """
    dt = P[DT]
    bad = False
    # engine start when leaving flywheel driving: by the rotor (restart_source flywheel: a
    # rotor that cannot pay it makes the step infeasible) or by a starter motor, paid by fuel
    p_start = 0.0
    p_f_start = 0.0
    p_e_run = p_e  # engine power for its own operating point (start work excluded)
    fly_restart = P[RESTART_FLY] > 0.5
    e1 = e0 + p_rotor_in - spin * dt
    if hybrid and m_pre == 1 and m != 1:
        p_start = P[ESTART] / dt
        if fly_restart:
            if e1 < P[ESTART]:
                bad = True
            e1 -= P[ESTART]
        else:
            p_f_start = p_start / P[STARTEFF]
            p_e += p_start
    # engine off only while the rotor can restart it, before and after the step
    if hybrid and m == 1 and fly_restart and (e0 < P[RESTART_MIN] or e1 < P[RESTART_MIN]):
        bad = True
    # the flywheel clutch Cf engages the rotor for driving (mode 3 -> 1 or 2) only while the rotor
    # holds modes.flywheel_engage_min_j at the start of the step (0: no rule); below, the rotor
    # is charged by braking only. Assumed, to match the paper's Fig. 7 (docs/DP.md sec. 5)
    if hybrid and m_pre == 3 and m != 3 and e0 < P[ENGAGE_MIN]:
        bad = True
    if e1 < -1e-9 or e1 > P[EMAX] * (1 + 1e-12):
        bad = True
    e1 = min(max(e1, 0.0), P[EMAX])
    if not hybrid:
        e1 = 0.0

    p_f = 0.0
    if engine_on:
        p_f = mu_e * (engine.fuel_power_nominal_w(p_e_run, w_e, P, map_w, map_t, map_f) + p_f_start)
    p_x = thermal.exhaust_w(p_f, w_e, P) if p_f > 0.0 else 0.0

    # friction brakes take the braking power the driveline did not
    p_brake = 0.0
    p_fd = 0.0
    if p_w >= 0.0:
        p_fd = p_out - p_w
    else:
        p_wheel_used = p_sec_used / P[ETAFD]  # <= 0
        p_fd = p_sec_used - p_wheel_used
        p_brake = p_wheel_used - p_w
    p_heat = (p_f - p_e - p_x) + p_t + p_c + p_start - p_a
    theta1 = thermal.next_temp_c(theta0, p_heat, dt, P)

    fuel_g = p_f * dt / P[LHV] * 1000.0
    penalty = pen[m_pre - 1, m - 1] if hybrid else 0.0
    if penalty == math.inf:
        bad = True
    return e1, theta1, fuel_g, penalty, bad, p_e, p_f, p_x, p_heat, p_brake, p_fd, p_start


@model_kernel
def step_one(e0, phi_pre, theta0, phi, sigma, v, a, P, tq_w, tq_t, map_w, map_t, map_f, pen, s):
    """One step of the plant for one (x, u, w); fills the signal vector ``s`` (length NSIG).

    Returns (E_r next [J], theta next [degC], stage cost [g], infeasible).

    Built from the pieces above (``road_load``, ``temp_terms``, ``rotor_terms``, one body per
    mode, ``finish``); the DP solver calls the same pieces in another loop order.
    """
    for i in range(NSIG):
        s[i] = 0.0
    infeasible = False
    hybrid = P[HYBRID] > 0.5
    # comparisons written so that NaN inputs are flagged, never cast or propagated
    phi_ok = phi >= 0.5 and phi <= 3.5
    pre_ok = phi_pre >= 0.5 and phi_pre <= comfort.CODE_MAX + 0.5
    m = int(phi + 0.5) if phi_ok else 3
    code = int(phi_pre + 0.5) if pre_ok else 3
    pre_ok = pre_ok and comfort.code_ok(code, P)
    if not (phi_ok and pre_ok) or abs(phi - m) > 1e-9:
        infeasible = True
        m = 3
        code = 3
    m_pre = comfort.decode(code)[0]
    if not hybrid and m != 3:
        infeasible = True
        m = 3
    if comfort.forbidden(code, m, v, a, P):  # dwell lock, mode 1 above a speed, switch while accelerating
        infeasible = True
    if not (sigma >= -1e-12 and sigma <= 1.0 + 1e-12) or not (e0 >= 0.0) or not (e0 <= P[EMAX] * (1 + 1e-12)):
        infeasible = True
    sigma = min(max(sigma, 0.0), 1.0) if sigma == sigma else 0.0
    if not (math.isfinite(v) and math.isfinite(a) and math.isfinite(theta0)):
        infeasible = True
    e0 = min(max(e0, 0.0), P[EMAX]) if hybrid and e0 == e0 else 0.0

    mu_e, mu_t, p_a = temp_terms(theta0, P)
    p_w, w_out, p_out = road_load(v, a, P)
    w_f0, w_p0, spin = rotor_terms(e0, hybrid, P)

    ok = True
    engine_on = m != 1
    w_e = 0.0
    p_e = 0.0
    if m == 1:
        ok, p_t, p_c, ratio, p_rotor_in, p_sec_used = mode1(e0, w_p0, spin, w_out, p_out, mu_t, P)
    elif m == 2:
        ok, w_e, p_cvt_in, p_t, p_c, ratio, p_sec_used, t_drive, t_spare = mode2_drive(
            w_p0, w_out, p_out, mu_t, P, tq_w, tq_t)
        p_e, p_rotor_in = mode2_engine(sigma, w_e, p_cvt_in, t_drive, t_spare, P)
    elif p_out > 0.0:  # m == 3, traction
        ok, w_e, p_e, p_t, p_c, ratio = engine.best_operating_point(
            w_out, p_out, mu_t, P, tq_w, tq_t, map_w, map_t, map_f)
        p_rotor_in = 0.0
        p_sec_used = p_out
    else:  # m == 3, idle or recuperation
        w_e, p_t, p_c, ratio, p_rotor_in, p_sec_used = mode3_coast(e0, w_p0, spin, w_out, p_out, mu_t, hybrid, P)
    if not ok:
        infeasible = True

    e1, theta1, fuel_g, penalty, bad, p_e, p_f, p_x, p_heat, p_brake, p_fd, p_start = finish(
        e0, theta0, m, m_pre, hybrid, engine_on, w_e, p_e, p_t, p_c, p_rotor_in, p_sec_used, spin,
        mu_e, p_a, p_w, p_out, P, map_w, map_t, map_f, pen)
    if bad:
        infeasible = True
    s[S_FUEL] = fuel_g
    s[S_PEN] = penalty
    s[S_PW] = p_w
    s[S_PF] = p_f
    s[S_PE] = p_e
    s[S_PT] = p_t
    s[S_PC] = p_c
    s[S_PFD] = p_fd
    s[S_PX] = p_x
    s[S_PA] = p_a
    s[S_PHEAT] = p_heat
    s[S_PSPIN] = spin
    s[S_PBRAKE] = p_brake
    s[S_PFLY] = (e1 - e0) / P[DT]
    s[S_PSTART] = p_start
    s[S_WE] = w_e
    s[S_TE] = p_e / w_e if w_e > 0.0 else 0.0
    s[S_WF] = w_f0
    s[S_RATIO] = ratio
    s[S_MUE] = mu_e
    s[S_MUT] = mu_t
    return e1, theta1, fuel_g + penalty, infeasible


@model_kernel
def step_controls(buf, e0, theta0, mu_e, mu_t, p_a, w_p0, spin, v, a, p_w, w_out, p_out, op,
                  cls_rep, c_mode, c_sig, has_mode, P, tq_w, tq_t, map_w, map_t, map_f, pen):
    """``step_one`` for every (phi_pre class, control) of one state at once (the DP's entry).

    ``buf[c * nC + j]`` gets (E_r', theta', stage cost) of the phi_pre code ``cls_rep[c]``
    (valid codes only) and control (``c_mode[j]``, ``c_sig[j]``) at the stage's (v, a); the
    cost is +inf where ``step_one`` reports the control infeasible. The state (``e0`` already clipped to [0, E_max], ``theta0``) comes
    with its ``temp_terms`` and ``rotor_terms`` (``grid_terms``), the stage with its
    ``stage_terms`` (``op``: the row of mode 3's operating point at this temperature, used
    when P_out > 0); ``c_mode, c_sig, has_mode`` are a ``control_table``.

    Same pieces and the same arithmetic as ``step_one``, so the results are bit-identical
    (tests/src/model/test_plant.py); only the loop order differs: each mode's body is
    evaluated once per state, and per control only what depends on sigma and phi_pre.
    """
    nC = c_mode.shape[0]
    hybrid = P[HYBRID] > 0.5
    # mode 1
    ok1 = False
    pt1 = pc1 = rin1 = ps1 = 0.0
    if has_mode[0]:
        ok1, pt1, pc1, _r, rin1, ps1 = mode1(e0, w_p0, spin, w_out, p_out, mu_t, P)
    # mode 2, up to sigma
    ok2 = False
    we2 = pin2 = pt2 = pc2 = ps2 = td2 = tsp2 = 0.0
    if has_mode[1]:
        ok2, we2, pin2, pt2, pc2, _r, ps2, td2, tsp2 = mode2_drive(w_p0, w_out, p_out, mu_t, P, tq_w, tq_t)
    # mode 3
    ok3 = has_mode[2]
    we3 = pe3 = pt3 = pc3 = rin3 = ps3 = 0.0
    if ok3:
        if p_out > 0.0:
            ok3 = op[0] > 0.5
            we3, pe3, pt3, pc3 = op[1], op[2], op[3], op[4]
            ps3 = p_out
        else:
            we3, pt3, pc3, _r, rin3, ps3 = mode3_coast(e0, w_p0, spin, w_out, p_out, mu_t, hybrid, P)
    for c in range(cls_rep.shape[0]):
        code = cls_rep[c]
        m_pre = comfort.decode(code)[0]
        # the comfort rules depend on (code, mode, v, a), not on sigma: once per class
        f1, f2, f3 = comfort.allowed_modes(code, v, a, P)
        ok1c = ok1 and f1
        ok2c = ok2 and f2
        ok3c = ok3 and f3
        for j in range(nC):
            m = c_mode[j]
            r = c * nC + j
            buf[r, 2] = math.inf
            if m == 1:
                if not ok1c:
                    continue
                on, w_e, p_e, p_t, p_c, rin, ps = False, 0.0, 0.0, pt1, pc1, rin1, ps1
            elif m == 2:
                if not ok2c:
                    continue
                p_e, rin = mode2_engine(c_sig[j], we2, pin2, td2, tsp2, P)
                on, w_e, p_t, p_c, ps = True, we2, pt2, pc2, ps2
            else:
                if not ok3c:
                    continue
                on, w_e, p_e, p_t, p_c, rin, ps = True, we3, pe3, pt3, pc3, rin3, ps3
            e1, t1, fuel, penalty, bad = finish(e0, theta0, m, m_pre, hybrid, on, w_e, p_e, p_t, p_c, rin, ps, spin,
                                                mu_e, p_a, p_w, p_out, P, map_w, map_t, map_f, pen)[:5]
            if bad:
                continue
            buf[r, 0] = e1
            buf[r, 1] = t1
            buf[r, 2] = fuel + penalty


@model_kernel
def stage_terms(v, a, mu_t_of, P, tq_w, tq_t, map_w, map_t, map_f, op):
    """``road_load`` of a stage and, when it asks for traction, mode 3's engine operating
    point per temperature (it depends on the stage and mu_t only, not on the rotor):
    ``op[it]`` = (ok, w_e, P_e, P_t, P_c) at ``mu_t_of[it]`` (``op`` of shape (n_theta, 5)).

    Returns (P_wheel, w_out, P_out) as ``road_load``.
    """
    p_w, w_out, p_out = road_load(v, a, P)
    if p_out > 0.0:
        for it in range(mu_t_of.shape[0]):
            ok, w_e, p_e, p_t, p_c, _ratio = engine.best_operating_point(
                w_out, p_out, mu_t_of[it], P, tq_w, tq_t, map_w, map_t, map_f)
            op[it, 0] = 1.0 if ok else 0.0
            op[it, 1] = w_e
            op[it, 2] = p_e
            op[it, 3] = p_t
            op[it, 4] = p_c
    return p_w, w_out, p_out


@model_inline
def mode2_willans_row(out_e, out_t, out_g, j_lo, j_hi, c_sig, e0, theta0, m_pre, ok, w_e, p_cvt_in, p_t, p_c, t_drive, t_spare,
                      spin, mu_e, p_a, P, pen):
    """``finish`` of hybrid driving (mode 2) for the controls ``j_lo .. j_hi - 1`` (sigma
    ``c_sig[j]``) of one state and phi_pre ``m_pre``, under the Willans line (``P[USEMAP]`` 0):
    ``out_e[j], out_t[j], out_g[j]`` = (E_r', theta', stage cost), the cost +inf where
    ``step_one`` reports the control infeasible (``ok`` False: ``mode2_drive`` or a comfort
    rule forbids mode 2 here). The DP's fast entry (``mhems_offline.dp.solver``).

    The same operations in the same order as ``mode2_engine`` then ``finish`` (so the results
    equal ``step_controls`` bit for bit; tests/offline/dp/test_kernel.py), arranged so that the
    loop over sigma vectorises: what does not depend on sigma is computed once, every
    branch that does is a select, and the outputs are three 1-D arrays (stores into the rows
    of one 2-D array keep LLVM from vectorising).
    """
    hybrid = P[HYBRID] > 0.5
    dt = P[DT]
    spin_dt = spin * dt
    fly_restart = P[RESTART_FLY] > 0.5
    start = hybrid and m_pre == 1  # leaving mode 1: an engine start
    p_start = P[ESTART] / dt if start else 0.0
    sub_start = start and fly_restart  # paid by the rotor
    add_start = start and not fly_restart  # paid by a starter motor (fuel)
    p_f_start = p_start / P[STARTEFF] if add_start else 0.0
    e_start = P[ESTART]
    bad0 = not ok
    if hybrid and m_pre == 3 and e0 < P[ENGAGE_MIN]:
        bad0 = True
    penalty = pen[m_pre - 1, 1] if hybrid else 0.0
    if penalty == math.inf:
        bad0 = True
    e_max = P[EMAX]
    e_hi = P[EMAX] * (1 + 1e-12)
    tf_w = P[TFRIC] * w_e
    eff = P[WILLANS_EFF]
    cx = P[CX1] - P[CX2] * w_e  # thermal.exhaust_w's factor
    hot = theta0 >= P[TOP]
    t_op = P[TOP]
    t_amb = P[TAMB]
    cap = P[HEAT_CAPACITY]
    lhv = P[LHV]
    # unsigned indices: numba wraps a signed index that could be negative (a select per
    # access), which turns the row's stores into scalar ones (3x slower, measured)
    for j in range(np.uint64(j_lo), np.uint64(j_hi)):
        t_e = t_drive + c_sig[j] * t_spare
        p_e = t_e * w_e
        e1 = e0 + (p_e - p_cvt_in) * dt - spin_dt
        bad = bad0
        if sub_start:
            bad = bad | (e1 < e_start)
            e1 = e1 - e_start
        p_e_run = p_e
        if add_start:
            p_e = p_e + p_start
        bad = bad | (e1 < -1e-9) | (e1 > e_hi)
        e1 = min(max(e1, 0.0), e_max)
        if not hybrid:
            e1 = 0.0
        p_f = mu_e * ((p_e_run + tf_w) / eff + p_f_start)
        p_x = cx * p_f if p_f > 0.0 else 0.0
        p_heat = (p_f - p_e - p_x) + p_t + p_c + p_start - p_a
        t1 = min(max(theta0 + p_heat * dt / cap, t_amb), t_op)
        out_e[j] = e1
        out_t[j] = t_op if hot else t1
        out_g[j] = math.inf if bad else p_f * dt / lhv * 1000.0 + penalty


@model_inline
def step_controls_soa(out, e0, theta0, mu_e, mu_t, p_a, w_p0, spin, v, a, p_w, w_out, p_out, op,
                      cls_rep, c_mode, c_sig, has_mode, j2_lo, j2_hi, P, tq_w, tq_t, map_w, map_t, map_f, pen):
    """``step_controls`` with its results in structure-of-arrays form: ``out[c, 0, j]``,
    ``out[c, 1, j]``, ``out[c, 2, j]`` = (E_r', theta', stage cost) of the phi_pre code
    ``cls_rep[c]`` and control j (``out`` of shape (groups, 3, >= controls)).

    The controls ``j2_lo .. j2_hi - 1`` must be mode 2 (the sigma row, ascending j): under
    the Willans line they are evaluated by ``mode2_willans_row`` (a loop that vectorises);
    every other control, and all of them with a tabulated fuel map, as in ``step_controls``.
    Same pieces and the same arithmetic, so the same bits (tests/offline/dp/test_kernel.py).
    """
    nC = c_mode.shape[0]
    hybrid = P[HYBRID] > 0.5
    willans = P[USEMAP] < 0.5
    # mode 1
    ok1 = False
    pt1 = pc1 = rin1 = ps1 = 0.0
    if has_mode[0]:
        ok1, pt1, pc1, _r, rin1, ps1 = mode1(e0, w_p0, spin, w_out, p_out, mu_t, P)
    # mode 2, up to sigma
    ok2 = False
    we2 = pin2 = pt2 = pc2 = ps2 = td2 = tsp2 = 0.0
    if has_mode[1]:
        ok2, we2, pin2, pt2, pc2, _r, ps2, td2, tsp2 = mode2_drive(w_p0, w_out, p_out, mu_t, P, tq_w, tq_t)
    # mode 3
    ok3 = has_mode[2]
    we3 = pe3 = pt3 = pc3 = rin3 = ps3 = 0.0
    if ok3:
        if p_out > 0.0:
            ok3 = op[0] > 0.5
            we3, pe3, pt3, pc3 = op[1], op[2], op[3], op[4]
            ps3 = p_out
        else:
            we3, pt3, pc3, _r, rin3, ps3 = mode3_coast(e0, w_p0, spin, w_out, p_out, mu_t, hybrid, P)
    for c in range(cls_rep.shape[0]):
        code = cls_rep[c]
        m_pre = comfort.decode(code)[0]
        f1, f2, f3 = comfort.allowed_modes(code, v, a, P)
        ok1c = ok1 and f1
        ok2c = ok2 and f2
        ok3c = ok3 and f3
        oc = out[c]
        r_lo = j2_lo if willans else 0
        r_hi = j2_hi if willans else 0
        if r_hi > r_lo:
            mode2_willans_row(oc[0], oc[1], oc[2], r_lo, r_hi, c_sig, e0, theta0, m_pre, ok2c, we2, pin2, pt2, pc2, td2, tsp2,
                              spin, mu_e, p_a, P, pen)
        for j in range(nC):
            if r_lo <= j < r_hi:
                continue
            m = c_mode[j]
            oc[2, j] = math.inf
            if m == 1:
                if not ok1c:
                    continue
                on, w_e, p_e, p_t, p_c, rin, ps = False, 0.0, 0.0, pt1, pc1, rin1, ps1
            elif m == 2:
                if not ok2c:
                    continue
                p_e, rin = mode2_engine(c_sig[j], we2, pin2, td2, tsp2, P)
                on, w_e, p_t, p_c, ps = True, we2, pt2, pc2, ps2
            else:
                if not ok3c:
                    continue
                on, w_e, p_e, p_t, p_c, rin, ps = True, we3, pe3, pt3, pc3, rin3, ps3
            e1, t1, fuel, penalty, bad = finish(e0, theta0, m, m_pre, hybrid, on, w_e, p_e, p_t, p_c, rin, ps, spin,
                                                mu_e, p_a, p_w, p_out, P, map_w, map_t, map_f, pen)[:5]
            if bad:
                continue
            oc[0, j] = e1
            oc[1, j] = t1
            oc[2, j] = fuel + penalty


@model_kernel
def _step_many(e, phi_pre, theta, phi, sigma, v, a, P, tq_w, tq_t, map_w, map_t, map_f, pen,
               out_e, out_pre, out_theta, out_cost, out_inf, out_sig):
    for i in range(e.shape[0]):
        e1, t1, c, inf = step_one(e[i], phi_pre[i], theta[i], phi[i], sigma[i], v[i], a[i],
                                  P, tq_w, tq_t, map_w, map_t, map_f, pen, out_sig[:, i])
        out_pre[i] = comfort.next_code(phi_pre[i], phi[i], P)
        out_e[i] = e1
        out_theta[i] = t1
        out_cost[i] = c
        out_inf[i] = inf


def kernel_args(params: PlantParams) -> tuple:
    """The packed parameter arrays in the order ``step_one`` takes them after ``a``."""
    pk = packed(params)
    return (pk.scalars, pk.torque_speed_rad_s, pk.torque_max_nm, pk.map_speed_rad_s,
            pk.map_torque_nm, pk.map_fuel_w, pk.switch_penalty_g)


def grid_terms(energy_j, temp_c, kargs: tuple) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
    """The state-grid inputs of ``step_controls``: ``(e0, w_p0, spin)`` per grid energy (E_r
    clipped to [0, E_max] as ``step_one`` does) and ``(mu_e, mu_t, p_a)`` per grid
    temperature. ``kargs`` is ``kernel_args(params)``."""
    P = kargs[0]
    hybrid = bool(P[HYBRID] > 0.5)
    rotor = np.empty((3, len(energy_j)))
    for i, e in enumerate(energy_j):
        e0 = min(max(float(e), 0.0), float(P[EMAX])) if hybrid else 0.0
        rotor[0, i] = e0
        _w_f0, rotor[1, i], rotor[2, i] = rotor_terms(e0, hybrid, P)
    temp = np.array([temp_terms(float(t), P) for t in temp_c]).reshape(len(temp_c), 3).T.copy()
    return tuple(rotor), tuple(temp)


def control_table(controls, hybrid: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(c_mode, c_sig, has_mode)`` of ``step_controls`` for controls ``[(phi, sigma), ...]``:
    ``has_mode[m - 1]`` is False for a mode no control uses, and for modes 1 and 2 on the
    conventional car (``step_one`` rejects them)."""
    c_mode = np.array([m for m, _ in controls], dtype=np.int64)
    c_sig = np.array([s for _, s in controls], dtype=np.float64)
    has_mode = np.array([bool((c_mode == m).any()) and (m == 3 or hybrid) for m in (1, 2, 3)])
    return c_mode, c_sig, has_mode


def step(x, u, w, params: PlantParams):
    """Advance the plant one time step.

    Parameters
    ----------
    x : tuple of array_like
        ``(rotor_energy_j, mode_prev, temp_powertrain_c)``; mode_prev is the previous-mode
        code (``mhems.model.comfort``).
    u : tuple of array_like
        ``(mode, sigma)``: mode 1, 2 or 3; sigma in [0, 1] (used in mode 2).
    w : tuple of array_like
        ``(speed_m_s, accel_m_s2)``: step-mean speed and acceleration of the cycle.
    params : PlantParams
        Plant parameters including the powertrain (``params.with_powertrain``).

    Returns
    -------
    x_next : tuple of ndarray
        ``(rotor_energy_j, mode_prev, temp_powertrain_c)`` after the step (mode_prev: the
        code of ``mode`` with its dwell lock, ``comfort.next_code``; = mode without dwell times).
    stage_cost_g : ndarray
        Fuel of the step plus any mode-switch penalty [g].
    infeasible : ndarray of bool
        True where the control violates a limit (the state is still advanced, clipped).
    signals : dict of str to ndarray
        Every power flow and operating quantity of the step (``mhems.model.SIGNALS``).

    All inputs broadcast against each other; outputs have the broadcast shape.
    """
    arrs = np.broadcast_arrays(*(np.asarray(q, dtype=np.float64) for q in (*x, *u, *w)))
    shape = arrs[0].shape
    flat = [np.ascontiguousarray(q).ravel() for q in arrs]
    n = flat[0].shape[0]
    out_e = np.empty(n)
    out_p = np.empty(n)
    out_t = np.empty(n)
    out_c = np.empty(n)
    out_i = np.empty(n, dtype=np.bool_)
    out_s = np.empty((NSIG, n))
    _step_many(*flat, *kernel_args(params), out_e, out_p, out_t, out_c, out_i, out_s)
    x_next = (out_e.reshape(shape), out_p.reshape(shape), out_t.reshape(shape))
    signals = {name: out_s[k].reshape(shape) for k, name in enumerate(SIGNALS)}
    return x_next, out_c.reshape(shape), out_i.reshape(shape), signals
