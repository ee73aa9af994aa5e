"""Identification of the thermal coefficients from rig data (the paper's Sec. II.D).

Three least-squares fits (``scipy.optimize.least_squares``), one per rig experiment:

* ``fit_engine``: c_e1, c_e2 of the fuel multiplier mu_e (eq. 3) from ``temp_c,mu_e``
  (Fig. 2). The CSV holds mu_e *after* the correction for the CVT's own excess loss that
  the paper applies (its engine rig drives through a CVT): making that correction is the
  user's job, this module does not offer it (it needs the rig's CVT loss at every point).
* ``fit_transmission``: c_t1, c_t2 of the CVT loss multiplier mu_t (eq. 4) from
  ``temp_c,mu_t[,speed_kmh]``, one fit over every speed (Fig. 3).
* ``fit_thermal``: the heating coefficient c_h of eq. 2 from an oil temperature trace
  ``time_s,temp_c`` measured while the rig drives a cycle from a cold start (Fig. 4).

No second copy of the physics: the multipliers are the model's own
``mhems.model.thermal.multiplier``, fed with the model's own packed parameters (so the
per-kK units are converted where the model converts them, ``layout.pack``), and the heat
balance is the model's own ``step`` run by ``mhems.simulate.simulate`` under the baseline
controller of ``mhems simulate`` (``mhems.strategies.rule_based.RuleBased``; engine driving for the
conventional car).

Statistics of every fit: the 95 % confidence interval
``x +- t(0.975, n - p) sqrt(diag(s^2 (J^T J)^-1))`` with ``s^2 = sum(r^2) / (n - p)`` and
the Jacobian J of the residuals at the solution. A coefficient with no influence on the
residuals, an ill-conditioned J^T J, or an estimate on its bound is an error: the data
cannot identify it. The rig data are read by ``mhems_offline.identify.rig``; ``synth``
writes rig data from a parameter file in the three formats; ``overlay`` a parameter overlay
of the fitted keys (docs/IDENTIFY.md).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Sequence

import numpy as np
from scipy import stats
from scipy.optimize import OptimizeResult, least_squares

from mhems.cycles import Cycle
from mhems.model.layout import CE1, CE2, CT1, CT2, packed
from mhems.model.plant import State
from mhems.model.thermal import multiplier
from mhems.params import PlantParams, ThermalParams
from mhems_offline.errors import IdentificationError
from mhems_offline.identify.rig import (COEFF2_BOUND_PER_KK, CONDITION_MAX, HEATING_BOUNDS, KEYS, SYMBOLS,
                                        THERMAL_DIFF_STEP, THERMAL_REFINE_REL, THERMAL_SCAN_POINTS, UNITS, RigData)


class FitResult(OptimizeResult):
    """One coefficient fit (a scipy ``OptimizeResult``: attribute and key access).

    Attributes
    ----------
    fit : str
        ``engine``, ``transmission`` or ``thermal``.
    coefficients : dict of str to float
        Key of the ``thermal`` parameter section -> estimate, in the YAML's units (1/kK, -).
    std_error, ci95 : dict
        Key -> standard error and -> [low, high] of the 95 % confidence interval.
    params_values : dict of str to float
        The same keys in the parameter file used (the prior; not used by the fit, except
        as the thermal fit's starting point).
    rms_residual : float
        sqrt(mean(r^2)) of the used points, in ``residual_unit``: a multiplier fit's residual
        is relative, ``mu_measured / mu_fitted - 1`` (``-``); the thermal fit's is
        ``theta_simulated - theta_measured`` in K.
    points_used, points_dropped : int
        Rows fitted and rows left out; ``dropped_because`` counts the latter by reason.
    temp_operating_c : float
        theta_op of the fit [degC].
    condition_number : float
        cond(J D^-1), the Jacobian with unit columns (1 for one coefficient).
    data_file, data_sha256, params_source : str
        The rig CSV, its hash and the parameter file(s) the fit used.
    x, fun, jac, nfev, success, message, status
        As scipy's least_squares (x in ``coefficients`` order, ``fun`` the used residuals).
    fit_s : float
        Wall time of the fit [s].
    data : RigData
        The rows, ``used`` (bool per row) and, for the plot, ``model_x`` / ``model_y``: the
        fitted curve (temperature [degC] -> multiplier, or time [s] -> temperature [degC]).
    """

    def to_json(self) -> dict[str, Any]:
        """The JSON of ``mhems identify ... --json`` (plain Python types)."""
        return {
            "fit": self.fit, "data_file": self.data_file, "data_sha256": self.data_sha256,
            "params_source": self.params_source,
            "coefficients": dict(self.coefficients), "ci95": {k: list(v) for k, v in self.ci95.items()},
            "std_error": dict(self.std_error), "units": {k: UNITS[k] for k in self.coefficients},
            "symbols": {k: SYMBOLS[k] for k in self.coefficients}, "params_values": dict(self.params_values),
            "rms_residual": self.rms_residual, "residual_unit": self.residual_unit,
            "points_used": self.points_used, "points_dropped": self.points_dropped,
            "dropped_because": dict(self.dropped_because), "temp_operating_c": self.temp_operating_c,
            "condition_number": self.condition_number, "success": bool(self.success), "message": self.message,
            "nfev": int(self.nfev), "fit_s": self.fit_s, **self.get("extra", {}),
        }

    def overlay(self) -> dict[str, dict[str, float]]:
        """The parameter overlay of the fitted keys: ``{"thermal": {key: value}}``."""
        out = {"thermal": dict(self.coefficients)}
        out["thermal"].update(self.get("overlay_extra", {}))
        return out


def _statistics(jac: np.ndarray, resid: np.ndarray, x: np.ndarray, names: Sequence[str],
                where: str) -> dict[str, Any]:
    """Standard errors and 95 % intervals from the Jacobian at the solution.

    Raises
    ------
    IdentificationError
        If a coefficient has no influence on the residuals or J^T J is ill-conditioned.
    """
    n, p = jac.shape
    dof = n - p
    norms = np.linalg.norm(jac, axis=0)
    for name, nm in zip(names, norms):
        if not np.isfinite(nm) or nm == 0.0:
            raise IdentificationError(f"{where}: {name} ({SYMBOLS[name]}) is not identifiable: it does not "
                                      f"change the fitted values at the used points")
    jn = jac / norms
    _, sv, vt = np.linalg.svd(jn, full_matrices=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    if cond > CONDITION_MAX:
        raise IdentificationError(
            f"{where}: {', '.join(f'{k} ({SYMBOLS[k]})' for k in names)} are not identifiable from these data "
            f"(J^T J ill-conditioned, condition {cond:.3g} of the scaled Jacobian): the temperatures "
            f"do not span enough of the range below theta_op")
    s2 = float(resid @ resid) / dof
    # (J^T J)^-1 = D^-1 (Jn^T Jn)^-1 D^-1 with Jn = J D^-1, (Jn^T Jn)^-1 = V S^-2 V^T
    cov = s2 * (vt.T / sv ** 2) @ vt / np.outer(norms, norms)
    se = np.sqrt(np.diag(cov))
    tq = float(stats.t.ppf(0.975, dof))
    return dict(
        std_error={k: float(s) for k, s in zip(names, se)},
        ci95={k: [float(v - tq * s), float(v + tq * s)] for k, v, s in zip(names, x, se)},
        rms_residual=float(math.sqrt(float(resid @ resid) / n)), condition_number=cond,
    )


def _check_counts(where: str, n_used: int, n_below: int, n_par: int, top: float, dropped: dict[str, int]) -> None:
    why = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in dropped.items() if v) or "none dropped"
    if n_below == 0:
        raise IdentificationError(f"{where}: no point below the operating temperature {top:g} C ({why}): "
                                  f"nothing to fit")
    if n_used < n_par + 2:
        raise IdentificationError(f"{where}: too few points: {n_used} usable, need at least {n_par + 2} "
                                  f"to fit {n_par} coefficient(s) ({why})")


def _check_bounds(where: str, res: OptimizeResult, names: Sequence[str], lo: Sequence[float],
                  hi: Sequence[float], hint: str) -> None:
    for i, name in enumerate(names):
        if res.active_mask[i] != 0:
            bound = lo[i] if res.active_mask[i] < 0 else hi[i]
            raise IdentificationError(f"{where}: {name} ({SYMBOLS[name]}) ends on its bound {bound:g}: "
                                      f"not identifiable from these data ({hint})")


def _with_thermal(params: PlantParams, **values: float) -> PlantParams:
    """``params`` with some ``thermal`` values replaced (the loader's checks hold: in bounds)."""
    return dataclasses.replace(params, thermal=dataclasses.replace(params.thermal, **values))


# --- multiplier fits (eq. 3, eq. 4) -------------------------------------------------------
def multiplier_values(temp_c: np.ndarray, params: PlantParams, which: str) -> np.ndarray:
    """mu_e (``which='engine'``) or mu_t (``'transmission'``) of ``params`` at ``temp_c``.

    The model's own ``thermal.multiplier`` on the model's own packed parameters.
    """
    P = packed(params).scalars
    c1, c2 = (P[CE1], P[CE2]) if which == "engine" else (P[CT1], P[CT2])
    return np.array([multiplier(float(t), c1, c2, P) for t in np.ravel(temp_c)])


def _fit_multiplier(data: RigData, params: PlantParams, temp_operating_c: float | None) -> FitResult:
    t0 = time.perf_counter()
    which = data.kind
    names = KEYS[which]
    value_col = "mu_e" if which == "engine" else "mu_t"
    where = f"{data.path}"
    top = params.thermal.temp_operating_c if temp_operating_c is None else float(temp_operating_c)
    if not math.isfinite(top):
        raise IdentificationError(f"--temp-operating-c: must be finite, got {temp_operating_c!r}")
    base = _with_thermal(params, temp_operating_c=top)
    temp, mu = data.columns["temp_c"], data.columns[value_col]
    finite = np.isfinite(temp) & np.isfinite(mu)
    above = finite & (temp > top)
    used = finite & ~above
    dropped = {"non_finite": int(np.sum(~finite)), "above_temp_operating": int(np.sum(above))}
    T, y = temp[used], mu[used]
    _check_counts(where, int(used.sum()), int(np.sum(T < top)), len(names), top, dropped)

    def model(x: np.ndarray, temps: np.ndarray = T) -> np.ndarray:
        return multiplier_values(temps, _with_thermal(base, **dict(zip(names, map(float, x)))), which)

    lo, hi = [0.0, -COEFF2_BOUND_PER_KK], [np.inf, COEFF2_BOUND_PER_KK]
    x0 = _multiplier_guess(T, y, top, [getattr(params.thermal, k) for k in names])
    x0 = np.clip(x0, [1e-6, lo[1] + 1.0], [1e6, hi[1] - 1.0])
    # relative residuals: rig noise is relative to the measured flow (fuel, loss power), so
    # mu (1 + eps) with one eps sd at every temperature; with absolute residuals the cold,
    # noisier points would be under-weighted and the 95 % intervals would cover ~91 %
    res = least_squares(lambda x: y / model(x) - 1.0, x0, jac="3-point", bounds=(lo, hi), x_scale="jac")
    if not np.all(np.isfinite(res.fun)):
        raise IdentificationError(f"{where}: the fit produced non-finite residuals ({res.message})")
    symbol = "mu_e" if which == "engine" else "mu_t"
    _check_bounds(where, res, names, lo, hi, f"{symbol} shows no excess below theta_op {top:g} C"
                  if res.active_mask[0] else "check the data")
    st = _statistics(res.jac, res.fun, res.x, names, where)
    lo1 = st["ci95"][names[0]][0]
    if lo1 <= 0.0:
        # c_1 = 0 is eq. 3/4 without any excess; c_2 then has no meaning, whatever its interval
        raise IdentificationError(
            f"{where}: {names[0]} ({SYMBOLS[names[0]]}) = {res.x[0]:.4g} is not significantly above 0 (95 % CI "
            f"from {lo1:.4g}): the data show no {symbol} excess below theta_op {top:g} C, so {names[1]} "
            f"({SYMBOLS[names[1]]}) is not identifiable")
    grid = np.linspace(min(float(np.min(temp[np.isfinite(temp)])), top - 60.0), max(top + 10.0, float(
        np.max(temp[np.isfinite(temp)]))), 301)
    overlay_extra = {} if top == params.thermal.temp_operating_c else {"temp_operating_c": top}
    return FitResult(
        fit=which, coefficients={k: float(v) for k, v in zip(names, res.x)},
        params_values={k: float(getattr(params.thermal, k)) for k in names}, residual_unit="-",
        points_used=int(used.sum()), points_dropped=int((~used).sum()), dropped_because=dropped,
        temp_operating_c=top, data_file=str(data.path), data_sha256=data.sha256, params_source=params.source,
        x=res.x, fun=res.fun, jac=res.jac, nfev=res.nfev, success=res.success, status=res.status,
        message=res.message, data=data, used=used, model_x=grid, model_y=model(res.x, grid),
        overlay_extra=overlay_extra, fit_s=time.perf_counter() - t0, **st,
    )


def _multiplier_guess(temp: np.ndarray, mu: np.ndarray, top: float, fallback: Sequence[float]) -> np.ndarray:
    """Start of the fit: ln((mu - 1) / d) = ln c_1 + c_2 d is linear in d = theta_op - theta."""
    d = top - temp
    ok = (d > 0) & (mu > 1.0)
    if np.sum(ok) >= 2 and np.ptp(d[ok]) > 0:
        # weights mu - 1: the log's scatter is noise / (mu - 1), large near theta_op
        slope, icpt = np.polyfit(d[ok], np.log((mu[ok] - 1.0) / d[ok]), 1, w=mu[ok] - 1.0)
        x0 = np.array([math.exp(icpt) * 1000.0, slope * 1000.0])
        if np.all(np.isfinite(x0)):
            return x0
    return np.array(fallback, dtype=float)


def fit_engine(data: RigData, params: PlantParams, temp_operating_c: float | None = None) -> FitResult:
    """Fit c_e1, c_e2 of mu_e (eq. 3) to ``temp_c,mu_e`` rig data (Fig. 2).

    ``mu_e`` must already be corrected for the rig CVT's own excess loss (the paper's
    correction; the user's job). ``speed_rpm``/``torque_nm`` columns are not used.

    Parameters
    ----------
    data
        ``read_rig_csv(path, "engine")``.
    params
        Plant parameters: theta_op (unless ``temp_operating_c``) and the prior values.
    temp_operating_c
        theta_op of the fit [degC], if not the parameter file's.

    Returns
    -------
    FitResult
        Rows above theta_op (mu_e = 1 by eq. 3) and rows with a non-finite value are dropped.

    Raises
    ------
    IdentificationError
        Too few points, none below theta_op, or c_e1, c_e2 not identifiable.
    """
    if data.kind != "engine":
        raise IdentificationError(f"{data.path}: expected engine rig data, got {data.kind}")
    return _fit_multiplier(data, params, temp_operating_c)


def fit_transmission(data: RigData, params: PlantParams, temp_operating_c: float | None = None) -> FitResult:
    """Fit c_t1, c_t2 of mu_t (eq. 4) to ``temp_c,mu_t[,speed_kmh]`` rig data (Fig. 3).

    One fit over every speed (mu_t does not depend on the speed in eq. 4); ``speed_kmh``
    only groups the points of the plot. Parameters, returns and raises as ``fit_engine``.
    """
    if data.kind != "transmission":
        raise IdentificationError(f"{data.path}: expected transmission rig data, got {data.kind}")
    return _fit_multiplier(data, params, temp_operating_c)


# --- heating coefficient (eq. 2) ----------------------------------------------------------
def warmup_trace(cycle: Cycle, params: PlantParams, powertrain: str,
                 temp_initial_c: float | None = None):
    """Cold-start simulation of ``cycle`` with the baseline controller of ``mhems simulate``.

    Parameters
    ----------
    cycle, params
        The cycle and the plant parameters (any powertrain; ``powertrain`` is applied).
    powertrain
        ``conventional`` (engine driving) or ``hybrid`` (``RuleBased``).
    temp_initial_c
        theta_p(0) [degC]; the cold setting's (theta_amb) when None.

    Returns
    -------
    mhems.simulate.Trajectory
    """
    from mhems.settings import get_setting
    from mhems.simulate import simulate
    from mhems.strategies.rule_based import RuleBased

    setting = get_setting(f"{powertrain}-cold")
    p = setting.plant(params)
    x0 = setting.initial_state(p)
    if temp_initial_c is not None:
        x0 = State(x0.rotor_energy_j, x0.mode_prev, float(temp_initial_c))
    return simulate(cycle, p, x0, RuleBased(p))


def fit_thermal(data: RigData, params: PlantParams, cycle: Cycle, powertrain: str,
                temp_initial_c: float | None = None) -> FitResult:
    """Fit the heating coefficient c_h (eq. 2) to an oil temperature trace (Fig. 4).

    For a trial c_h the cycle is simulated from a cold start with the plant model (every
    other coefficient from ``params``) and its theta_p, linearly interpolated to the
    measured times, is compared with the measured ``temp_c``. Used: the rows before the
    trace first reaches theta_op (the paper fits "up to the thermostat opening"; the
    model stops heating there). Dropped: non-finite rows, times outside the cycle, and
    every row from the first one at or above theta_op on.

    Parameters
    ----------
    data
        ``read_rig_csv(path, "thermal")``: ``time_s`` [s from the cycle's start], ``temp_c``.
    params
        Plant parameters (their c_h is the starting point).
    cycle
        The cycle the rig drove.
    powertrain
        ``conventional`` or ``hybrid``.
    temp_initial_c
        theta_p(0) of the simulation [degC]; theta_amb of ``params`` when None.

    Returns
    -------
    FitResult
        ``extra`` holds the cycle, powertrain, initial temperature and the warm-up time of
        the fitted model.

    Raises
    ------
    IdentificationError
        Too few points, none below theta_op, c_h not identifiable or on its bound
        (0 < c_h <= 1 by the definition of eq. 2).
    """
    t0 = time.perf_counter()
    if data.kind != "thermal":
        raise IdentificationError(f"{data.path}: expected thermal rig data, got {data.kind}")
    where = f"{data.path}"
    th: ThermalParams = params.thermal
    top = th.temp_operating_c
    if temp_initial_c is not None and not th.temp_ambient_c <= temp_initial_c <= top:
        raise IdentificationError(f"--temp-initial-c: must be within theta_amb..theta_op "
                                  f"({th.temp_ambient_c:g}..{top:g} C), got {temp_initial_c!r}")
    t, temp = data.columns["time_s"], data.columns["temp_c"]
    finite = np.isfinite(t) & np.isfinite(temp)
    outside = finite & ((t < cycle.time_s[0]) | (t > cycle.time_s[-1]))
    inside = finite & ~outside
    hot = np.flatnonzero(inside & (temp >= top))
    t_reach = t[hot[0]] if hot.size else math.inf
    late = inside & (t >= t_reach)
    used = inside & ~late
    dropped = {"non_finite": int(np.sum(~finite)), "outside_cycle": int(np.sum(outside)),
               "at_or_after_temp_operating": int(np.sum(late))}
    tm, ym = t[used], temp[used]
    _check_counts(where, int(used.sum()), int(used.sum()), 1, top, dropped)
    name = KEYS["thermal"][0]
    traces: dict[float, np.ndarray] = {}  # c_h -> simulated theta_p(0..n), ~10 kB each

    def trace(c_h: float) -> np.ndarray:
        if c_h not in traces:
            traces[c_h] = warmup_trace(cycle, _with_thermal(params, heating_coefficient=c_h), powertrain,
                                       temp_initial_c).temp_powertrain_c
        return traces[c_h]

    def resid(x: np.ndarray) -> np.ndarray:
        return np.interp(tm, cycle.time_s, trace(float(x[0]))) - ym

    lo, hi = HEATING_BOUNDS
    # A scan first: theta_p is far from linear in c_h (C_p = m_p c_p c_h), and the hybrid's
    # rule-based controller switches on thresholds, so its trace jumps with c_h on a scale
    # of ~0.005 and a local fit from a far start can stall on one of the jumps.
    scan = np.geomspace(0.05, hi, THERMAL_SCAN_POINTS)
    x0 = scan[int(np.argmin([float(np.sum(resid(np.array([c])) ** 2)) for c in scan]))]
    # the finite-difference step (0.01 in c_h, central) spans those jumps: the Jacobian is
    # then the slope of the trend, which is what the CI needs; on the smooth conventional
    # trace it is as exact as a small step (error O(h^2))
    res = least_squares(resid, [min(max(x0, lo), hi)], jac="3-point", bounds=([lo], [hi]),
                        diff_step=THERMAL_DIFF_STEP, x_scale=1.0)
    # ... and a fine scan around it: on the hybrid's jumpy trace the local fit stops within
    # a jump or two of the least-squares minimum; this finds the minimum itself
    fine = np.clip(res.x[0] * (1.0 + np.linspace(-THERMAL_REFINE_REL, THERMAL_REFINE_REL, 21)), lo, hi)
    cost = [float(np.sum(resid(np.array([c])) ** 2)) for c in fine]
    best = int(np.argmin(cost))
    if cost[best] < (1.0 - 1e-9) * float(res.fun @ res.fun) and res.active_mask[0] == 0:
        h = THERMAL_DIFF_STEP
        xb = float(fine[best])
        res.x = np.array([xb])
        res.fun = resid(res.x)
        res.jac = ((resid(np.array([min(xb + h, hi)])) - resid(np.array([max(xb - h, lo)])))
                   / (min(xb + h, hi) - max(xb - h, lo)))[:, None]
        res.message = f"{res.message} Refined by a scan of c_h within {100 * THERMAL_REFINE_REL:g} %."
    n_scan = len(scan) + len(fine) + 2
    _check_bounds(where, res, [name], [lo], [hi],
                  "c_h <= 1 by eq. 2: the trace heats more slowly than the whole powertrain mass would; "
                  "check thermal.mass_kg, specific_heat_j_kgk, the cycle and the powertrain"
                  if res.active_mask[0] > 0 else "the trace heats far faster than the model can")
    st = _statistics(res.jac, res.fun, res.x, [name], where)
    tr = warmup_trace(cycle, _with_thermal(params, heating_coefficient=float(res.x[0])), powertrain, temp_initial_c)
    nfev = int(res.nfev) + n_scan
    extra = {"cycle": cycle.name, "powertrain": powertrain,
             "temp_initial_c": th.temp_ambient_c if temp_initial_c is None else float(temp_initial_c),
             "warmup_s_fitted": tr.warmup_s, "warmup_s_measured": None if math.isinf(t_reach) else float(t_reach),
             "infeasible_steps": len(tr.infeasible_steps)}
    return FitResult(
        fit="thermal", coefficients={name: float(res.x[0])}, params_values={name: float(th.heating_coefficient)},
        residual_unit="K", points_used=int(used.sum()), points_dropped=int((~used).sum()),
        dropped_because=dropped, temp_operating_c=top, data_file=str(data.path), data_sha256=data.sha256,
        params_source=params.source, x=res.x, fun=res.fun, jac=res.jac, nfev=nfev, success=res.success,
        status=res.status, message=res.message, data=data, used=used, model_x=cycle.time_s.astype(float),
        model_y=tr.temp_powertrain_c.copy(), extra=extra, fit_s=time.perf_counter() - t0, **st,
    )
