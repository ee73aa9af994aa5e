"""Flat layout of parameters and signals for the compiled model kernel.

numba kernels take plain arrays; this module fixes which slot holds which value. The
index names are module constants so that numba folds them at compile time.
"""

from __future__ import annotations

import math

import numpy as np

from mhems.errors import ParameterError
from mhems.params import RPM, PackedParams, PlantParams

SCALARS = (
    "dt", "hybrid", "mass", "rot_factor", "drag_area", "c_r", "rho", "r_wheel", "g",
    "i_fd", "eta_fd", "ratio_min", "ratio_max", "tau0", "k_tau", "k_i",
    "willans_eff", "friction_torque", "w_idle", "w_min", "w_max", "lhv", "e_start",
    "start_eff", "use_map", "n_cand", "e_max", "j_fly", "spin_loss_lin", "spin_loss_quad", "fly_gear_ratio",
    "theta_amb", "theta_op", "heat_capacity", "c_amb", "ce1", "ce2", "ct1", "ct2", "cx1", "cx2",
    "restart_flywheel", "restart_min_j", "dwell_on_steps", "dwell_off_steps", "mode1_speed_max_m_s",
    "switch_accel_max_m_s2", "engage_min_j",
)
(DT, HYBRID, MASS, ROT, CDA, CR, RHO, RW, G, IFD, ETAFD, RMIN, RMAX, TAU0, KTAU, KI,
 WILLANS_EFF, TFRIC, WIDLE, WMIN, WMAX, LHV, ESTART, STARTEFF, USEMAP, NCAND, EMAX, JFLY, SPIN_LIN,
 SPIN_QUAD, FLY_GEAR_RATIO, TAMB, TOP, HEAT_CAPACITY, CAMB, CE1, CE2, CT1, CT2, CX1, CX2, RESTART_FLY, RESTART_MIN, DWELL_ON, DWELL_OFF,
 V1MAX, AMAX, ENGAGE_MIN) = range(len(SCALARS))
#: Scalars that may be +inf (a comfort rule switched off); every other one must be finite.
MAY_BE_INF = frozenset({"mode1_speed_max_m_s", "switch_accel_max_m_s2"})

#: Signals every step reports, in the order of the kernel's signal vector (all per step).
SIGNALS = (
    "fuel_g", "penalty_g", "p_wheel_w", "p_fuel_w", "p_engine_w", "p_cvt_loss_w",
    "p_clutch_loss_w", "p_final_drive_loss_w", "p_exhaust_w", "p_ambient_w", "p_heat_w",
    "p_spin_loss_w", "p_brake_w", "p_flywheel_w", "p_start_w", "engine_speed_rad_s",
    "engine_torque_nm", "flywheel_speed_rad_s", "cvt_ratio", "mu_e", "mu_t",
)
(S_FUEL, S_PEN, S_PW, S_PF, S_PE, S_PT, S_PC, S_PFD, S_PX, S_PA, S_PHEAT, S_PSPIN, S_PBRAKE,
 S_PFLY, S_PSTART, S_WE, S_TE, S_WF, S_RATIO, S_MUE, S_MUT) = range(len(SIGNALS))
NSIG = len(SIGNALS)


def dwell_steps(dwell_s: float, dt_s: float) -> int:
    """A minimum dwell [s] in steps of ``dt_s``, rounded up (1 step = no constraint)."""
    if not dwell_s > 0.0:
        return 1
    return max(1, int(math.ceil(dwell_s / dt_s - 1e-9)))


def packed(p: PlantParams) -> PackedParams:
    """``pack(p)``, computed once per parameter object (kept on it; a ``dataclasses.replace``
    copy packs its own values)."""
    pk = p.__dict__.get("_packed")
    if pk is None:
        pk = pack(p)
        p.__dict__["_packed"] = pk  # frozen dataclass: set in the instance dict, as cached_property does
    return pk


def pack(p: PlantParams) -> PackedParams:
    """Flatten ``p`` (SI units, per-kelvin coefficients) for the kernel."""
    v, c, e, f, t = p.vehicle, p.cvt, p.engine, p.flywheel, p.thermal
    md, dt = p.modes, p.simulation.time_step_s
    v1 = md.mode1_speed_max_kmh
    amax = md.switch_accel_max_m_s2
    values = dict(
        dt=p.simulation.time_step_s, hybrid=1.0 if p.powertrain == "hybrid" else 0.0,
        mass=p.mass_kg, rot_factor=v.rotating_mass_factor, drag_area=v.drag_area_m2,
        c_r=v.rolling_coefficient, rho=v.air_density_kg_m3, r_wheel=v.wheel_radius_m,
        g=v.gravity_m_s2, i_fd=v.final_drive_ratio, eta_fd=v.final_drive_efficiency,
        ratio_min=c.ratio_min, ratio_max=c.ratio_max, tau0=c.drag_torque_nm,
        k_tau=c.load_loss_fraction, k_i=c.ratio_loss_factor, willans_eff=e.willans_efficiency,
        friction_torque=e.friction_torque_nm, w_idle=e.idle_speed_rpm * RPM,
        w_min=e.min_load_speed_rpm * RPM, w_max=e.max_speed_rpm * RPM,
        lhv=e.lower_heating_value_j_kg, e_start=e.start_energy_j,
        start_eff=e.start_fuel_efficiency, use_map=1.0 if e.fuel_model == "map" else 0.0,
        n_cand=float(e.operating_point_candidates), e_max=f.energy_max_j,
        j_fly=f.inertia_kg_m2, spin_loss_lin=f.spin_loss_linear_w_s_rad, spin_loss_quad=f.spin_loss_quadratic_w_s2_rad2,
        fly_gear_ratio=f.gear_ratio, theta_amb=t.temp_ambient_c, theta_op=t.temp_operating_c,
        heat_capacity=t.heat_capacity_j_k, c_amb=t.heat_transfer_w_m2k * t.area_m2,
        ce1=t.fuel_coeff1_per_kk / 1000.0, ce2=t.fuel_coeff2_per_kk / 1000.0,
        ct1=t.cvt_coeff1_per_kk / 1000.0, ct2=t.cvt_coeff2_per_kk / 1000.0,
        cx1=t.exhaust_fraction_base, cx2=t.exhaust_fraction_slope_s_rad,
        restart_flywheel=1.0 if e.restart_source == "flywheel" else 0.0, restart_min_j=e.restart_energy_j,
        dwell_on_steps=float(dwell_steps(md.engine_on_min_s, dt)),
        dwell_off_steps=float(dwell_steps(md.engine_off_min_s, dt)),
        mode1_speed_max_m_s=math.inf if v1 is None else v1 / 3.6,
        switch_accel_max_m_s2=math.inf if amax is None else amax,
        engage_min_j=md.flywheel_engage_min_j,
    )
    scalars = np.array([values[k] for k in SCALARS], dtype=np.float64)
    if p.fuel_map is not None:
        ms, mt, mf = (np.asarray(a, dtype=np.float64) for a in p.fuel_map)
    else:  # unused placeholders of the right rank
        ms, mt, mf = np.zeros(2), np.zeros(2), np.zeros((2, 2))
    pen = np.asarray(p.modes.switch_penalty_g, dtype=np.float64)
    tq_w = np.asarray(e.max_torque_speed_rpm, dtype=np.float64) * RPM
    tq_t = np.asarray(e.max_torque_nm, dtype=np.float64)
    # the compiled kernels index these without bounds checks: the shapes must agree. The
    # loader checks them too, but a PlantParams built in code (dataclasses.replace) is not loaded
    if tq_t.shape != tq_w.shape or tq_w.ndim != 1:
        raise ParameterError("engine.max_torque_nm: length must equal engine.max_torque_speed_rpm")
    if mf.shape != (ms.size, mt.size) or ms.ndim != 1 or mt.ndim != 1:
        raise ParameterError("engine fuel map: must be a full speed x torque grid")
    if pen.shape != (3, 3):
        raise ParameterError("modes.switch_penalty_g: must be a 3 x 3 table (rows phi_pre, cols phi)")
    for a in (scalars, ms, mt, mf, pen, tq_w, tq_t):
        a.flags.writeable = False
    assert all(math.isfinite(x) or (k in MAY_BE_INF and x == math.inf) for k, x in zip(SCALARS, scalars))
    return PackedParams(
        scalars=scalars, torque_speed_rad_s=tq_w, torque_max_nm=tq_t,
        map_speed_rad_s=ms, map_torque_nm=mt, map_fuel_w=mf, switch_penalty_g=pen,
    )
