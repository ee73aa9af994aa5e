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
cannot identify it. ``synthesize`` writes rig data from a parameter file in the three
formats; ``write_overlay`` a parameter overlay of the fitted keys (docs/IDENTIFY.md).
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import yaml
from scipy import stats
from scipy.optimize import OptimizeResult, least_squares

from mhems import strict_json
from mhems.cycles import Cycle
from mhems.model.layout import CE1, CE2, CT1, CT2, packed
from mhems.model.plant import State
from mhems.model.thermal import multiplier
from mhems.params import PROVENANCE_KEY, PlantParams, ThermalParams, load_plant_params
from mhems_offline.errors import IdentificationError

#: Columns of each CSV format: (required, optional). Units are in the names.
FORMATS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "engine": (("temp_c", "mu_e"), ("speed_rpm", "torque_nm")),
    "transmission": (("temp_c", "mu_t"), ("speed_kmh",)),
    "thermal": (("time_s", "temp_c"), ()),
}
#: Fitted keys of the ``thermal`` section per fit, and the paper's symbol of each.
KEYS: dict[str, tuple[str, ...]] = {
    "engine": ("fuel_coeff1_per_kk", "fuel_coeff2_per_kk"),
    "transmission": ("cvt_coeff1_per_kk", "cvt_coeff2_per_kk"),
    "thermal": ("heating_coefficient",),
}
SYMBOLS = {"fuel_coeff1_per_kk": "c_e1", "fuel_coeff2_per_kk": "c_e2", "cvt_coeff1_per_kk": "c_t1",
           "cvt_coeff2_per_kk": "c_t2", "heating_coefficient": "c_h"}
UNITS = {"fuel_coeff1_per_kk": "1/kK", "fuel_coeff2_per_kk": "1/kK", "cvt_coeff1_per_kk": "1/kK",
         "cvt_coeff2_per_kk": "1/kK", "heating_coefficient": "-"}
#: Bounds of the fits: c_1 >= 0 and 0 < c_h <= 1 as the parameter loader demands; |c_2| is
#: kept where exp(c_2 d) stays finite over any sensible temperature range.
COEFF2_BOUND_PER_KK = 500.0
HEATING_BOUNDS = (1e-3, 1.0)
#: Thermal fit: scan points (log-spaced over 0.05..1), finite-difference step in c_h, and the
#: half-width of the fine scan around the local fit (relative).
THERMAL_SCAN_POINTS = 25
THERMAL_DIFF_STEP = 0.01
THERMAL_REFINE_REL = 0.04
#: cond(J D^-1) (J with unit columns) above this: the coefficients cannot be told apart.
CONDITION_MAX = 1e6
#: Synthetic CVT rig speeds of the paper's Sec. II.D [km/h].
RIG_SPEEDS_KMH = (30.0, 50.0, 80.0, 120.0)
#: Synthetic engine rig operating points (speed [rpm], torque [N m]): plot labels only.
RIG_OPERATING_POINTS = ((1500.0, 40.0), (2000.0, 60.0), (2500.0, 80.0))


# --- rig data ---------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class RigData:
    """One rig CSV, parsed: every column as floats (NaN for an empty cell).

    Attributes
    ----------
    kind
        ``engine``, ``transmission`` or ``thermal`` (the format, ``FORMATS``).
    path
        The file.
    sha256
        SHA-256 of the file's bytes (recorded in the overlay's provenance).
    columns
        Column name -> values, one per data row.
    lines
        File line (1-based) of each data row, for messages.
    """

    kind: str
    path: Path
    sha256: str
    columns: dict[str, np.ndarray]
    lines: np.ndarray

    def __len__(self) -> int:
        return int(self.lines.size)


def read_rig_csv(path: str | os.PathLike, kind: str) -> RigData:
    """Read and check a rig CSV of format ``kind`` (``FORMATS``).

    The first line that is neither blank nor a ``#`` comment is the header: the required
    columns of the format, optionally its optional ones, in any order, nothing else.
    Every other non-blank, non-comment line is one row of numbers; an empty cell (or
    ``nan``) is a missing value, which the fit drops and reports as non-finite.

    Parameters
    ----------
    path
        The CSV file.
    kind
        ``engine``, ``transmission`` or ``thermal``.

    Returns
    -------
    RigData

    Raises
    ------
    IdentificationError
        Naming the file and the line: unreadable file, wrong or duplicate header columns,
        a row with the wrong number of fields or a cell that is not a number, no data rows,
        a multiplier <= 0, and (thermal) ``time_s`` not strictly increasing.
    """
    if kind not in FORMATS:
        raise IdentificationError(f"unknown rig data format {kind!r}; expected one of {tuple(FORMATS)}")
    path = Path(path)
    required, optional = FORMATS[kind]
    want = ",".join(required) + "".join(f"[,{c}]" for c in optional)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise IdentificationError(f"{path}: cannot read rig data: {exc}") from exc
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise IdentificationError(f"{path}: not UTF-8 text: {exc}") from None
    header: list[str] | None = None
    rows: list[list[float]] = []
    lines: list[int] = []
    for n, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = [p.strip() for p in s.split(",")]
        if header is None:
            header = parts
            dup = sorted({c for c in header if header.count(c) > 1})
            unknown = [c for c in header if c not in required + optional]
            missing = [c for c in required if c not in header]
            if dup or unknown or missing:
                why = (f"duplicate column {dup[0]!r}" if dup else f"unknown column {unknown[0]!r}" if unknown
                       else f"missing column {missing[0]!r}")
                raise IdentificationError(f"{path}:{n}: header must be '{want}' ({kind} rig data): {why}, "
                                          f"got {s!r}")
            continue
        if len(parts) != len(header):
            raise IdentificationError(f"{path}:{n}: expected {len(header)} fields ({','.join(header)}), "
                                      f"got {len(parts)}: {s!r}")
        vals = []
        for name, p in zip(header, parts):
            try:
                vals.append(float(p) if p else math.nan)
            except ValueError:
                raise IdentificationError(f"{path}:{n}: {name}: not a number: {p!r}") from None
        rows.append(vals)
        lines.append(n)
    if header is None:
        raise IdentificationError(f"{path}:1: empty file; header must be '{want}' ({kind} rig data)")
    if not rows:
        raise IdentificationError(f"{path}: no data rows after the header")
    table = np.array(rows, dtype=np.float64).reshape(len(rows), len(header))
    data = RigData(kind, path, hashlib.sha256(raw).hexdigest(),
                   {c: table[:, i].copy() for i, c in enumerate(header)}, np.array(lines))
    if kind in ("engine", "transmission"):
        col = required[1]
        mu = data.columns[col]
        bad = np.flatnonzero(np.isfinite(mu) & (mu <= 0.0))
        if bad.size:
            raise IdentificationError(f"{path}:{data.lines[bad[0]]}: {col}: a multiplier must be > 0, "
                                      f"got {mu[bad[0]]:g}")
    if kind == "thermal":
        t = data.columns["time_s"]
        ok = np.flatnonzero(np.isfinite(t))
        bad = np.flatnonzero(np.diff(t[ok]) <= 0.0)
        if bad.size:
            i = ok[bad[0] + 1]
            raise IdentificationError(f"{path}:{data.lines[i]}: time_s must be strictly increasing, "
                                      f"got {t[i]:g} after {t[ok[bad[0]]]:g}")
    return data


# --- results ----------------------------------------------------------------------------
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


# --- overlay ------------------------------------------------------------------------------
def replace_atomically(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` for a temporary name beside ``path``, then rename it to ``path``.

    A reader never sees a half-written file; on any error the temporary file is removed.

    Raises
    ------
    IdentificationError
        If the file cannot be written (naming it); errors of ``write`` itself pass through.
    """
    from mhems.atomic import atomic_path

    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path, fsync=False) as tmp:
            write(tmp)
    except OSError as exc:
        raise IdentificationError(f"{path}: cannot write: {exc}") from None
    return path


def overlay_document(fit: FitResult, *, tool: str, params_files: Sequence[str] | None = None,
                     now: datetime.datetime | None = None) -> dict[str, Any]:
    """The overlay mapping: the fitted keys plus a ``provenance`` block (not a parameter)."""
    now = now or datetime.datetime.now(datetime.timezone.utc)
    fit_stats = {k: v for k, v in fit.to_json().items()
                 if k in ("coefficients", "ci95", "std_error", "rms_residual", "residual_unit", "points_used",
                          "points_dropped", "dropped_because", "temp_operating_c", "condition_number",
                          "cycle", "powertrain", "temp_initial_c")}
    return {**fit.overlay(), PROVENANCE_KEY: {
        "tool": tool, "data_file": str(Path(fit.data_file).resolve()), "data_sha256": fit.data_sha256,
        "params": [str(Path(p).resolve()) for p in (params_files or _default_files())],
        "fit": json.loads(strict_json.dumps(fit_stats)),
        "created_utc": now.strftime("%Y-%m-%dT%H:%M:%SZ"),
    }}


def write_overlay(path: str | os.PathLike, fit: FitResult, *, tool: str,
                  params_files: Sequence[str] | None = None) -> Path:
    """Write the parameter overlay of ``fit`` (atomically), checked by loading it.

    Parameters
    ----------
    path
        The overlay YAML to write.
    fit
        A fit of this module.
    tool
        The command that made it (``mhems identify engine``), for the provenance.
    params_files
        The parameter files of the fit; the overlay is loaded on top of them (or of
        ``params/plant.yaml``) before it replaces ``path``.

    Returns
    -------
    Path

    Raises
    ------
    ParameterError
        If the merged parameters would not load (the file is then not written).
    """
    doc = overlay_document(fit, tool=tool, params_files=params_files)
    head = (f"# mhems parameter overlay: {', '.join(SYMBOLS[k] for k in fit.coefficients)} identified from "
            f"{Path(fit.data_file).name} by `{tool}`.\n# Use it on top of a complete file: "
            f"--params plant.yaml --params {Path(path).name} (later wins).\n")

    def write(tmp: Path) -> None:
        body = yaml.safe_dump({k: doc[k] for k in doc if k != PROVENANCE_KEY}, sort_keys=False)
        prov = yaml.safe_dump({PROVENANCE_KEY: doc[PROVENANCE_KEY]}, sort_keys=False)
        tmp.write_text(head + body + prov)
        load_plant_params([*(params_files or _default_files()), tmp])

    return replace_atomically(path, write)


def _default_files() -> list[Path]:
    from mhems.params import DEFAULT_PLANT_FILE

    return [DEFAULT_PLANT_FILE]


# --- synthetic rig data -------------------------------------------------------------------
def synthesize(out_dir: str | os.PathLike, params: PlantParams, *, noise_rel: float = 0.01, seed: int = 0,
               cycle: Cycle | None = None, powertrain: str = "conventional", engine_points: int = 2500,
               transmission_points_per_speed: int = 6000) -> dict[str, Path]:
    """Write synthetic rig data generated from ``params`` in the three CSV formats.

    * ``engine.csv``: ``engine_points`` temperatures evenly from theta_amb to theta_op and
      a twentieth as many above it (up to theta_op + 10 K; the fitter drops them), mu_e of
      eq. 3 times (1 + noise_rel N(0, 1)); ``speed_rpm,torque_nm`` cycle through
      ``RIG_OPERATING_POINTS`` (plot labels only).
    * ``transmission.csv``: for each of ``RIG_SPEEDS_KMH``, ``transmission_points_per_speed``
      temperatures evenly from 30 C (or theta_amb, if higher) to theta_op, mu_t of eq. 4
      times (1 + noise_rel N(0, 1)).
    * ``thermal.csv``: theta_p of a cold-start simulation of ``cycle`` (NEDC by default)
      for ``powertrain``, at 1 Hz over the whole cycle, plus noise_rel (theta_op -
      theta_amb) N(0, 1), i.e. an absolute noise in K (0.6 K at 1 % of 20..80 C). After the
      warm-up the model holds theta_op, so about half of those rows are at or above it.
    * ``synth.json``: the generator's inputs (parameter source and hash, noise, seed, the
      true coefficients).

    The defaults make each coefficient's standard error at 1 % noise about 0.6 % or
    less (c_t2, the least determined, needs the most points), so that a fit is within
    2 % of the truth at 3 standard errors.

    Parameters
    ----------
    out_dir
        Directory (created).
    params
        The truth.
    noise_rel
        Relative noise (>= 0), see above.
    seed
        Seed of the ``numpy.random.Generator``.
    cycle, powertrain
        The cycle and powertrain of the thermal trace.
    engine_points, transmission_points_per_speed
        Sizes (>= 4).

    Returns
    -------
    dict of str to Path
        ``engine``, ``transmission``, ``thermal``, ``meta`` -> the written files.

    Raises
    ------
    IdentificationError
        For a negative noise or too few points.
    """
    from mhems.cycles import load_cycle

    if not (math.isfinite(noise_rel) and noise_rel >= 0.0):
        raise IdentificationError(f"--noise: must be finite and >= 0, got {noise_rel!r}")
    if engine_points < 4 or transmission_points_per_speed < 4:
        raise IdentificationError(f"synthetic data: need at least 4 points, got {engine_points}, "
                                  f"{transmission_points_per_speed}")
    cycle = cycle if cycle is not None else load_cycle("nedc")
    rng = np.random.default_rng(seed)
    th = params.thermal
    amb, top = th.temp_ambient_c, th.temp_operating_c
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}

    temp_e = np.concatenate([np.linspace(amb, top, engine_points),
                             np.linspace(top + 10.0 / max(1, engine_points // 20), top + 10.0,
                                         max(1, engine_points // 20))])
    mu_e = multiplier_values(temp_e, params, "engine") * (1.0 + noise_rel * rng.standard_normal(temp_e.size))
    ops = np.array(RIG_OPERATING_POINTS)[np.arange(temp_e.size) % len(RIG_OPERATING_POINTS)]
    files["engine"] = _write_csv(out / "engine.csv", "temp_c,mu_e,speed_rpm,torque_nm",
                                 (f"{a:.4f},{b:.6f},{c:g},{d:g}" for a, b, (c, d) in zip(temp_e, mu_e, ops)))

    temp_t = np.linspace(max(30.0, amb), top, transmission_points_per_speed)
    rows = []
    for v in RIG_SPEEDS_KMH:
        mu_t = multiplier_values(temp_t, params, "transmission") * (1.0 + noise_rel * rng.standard_normal(temp_t.size))
        rows += [f"{a:.4f},{b:.6f},{v:g}" for a, b in zip(temp_t, mu_t)]
    files["transmission"] = _write_csv(out / "transmission.csv", "temp_c,mu_t,speed_kmh", rows)

    tr = warmup_trace(cycle, params, powertrain)
    temp_p = tr.temp_powertrain_c + noise_rel * (top - amb) * rng.standard_normal(tr.temp_powertrain_c.size)
    files["thermal"] = _write_csv(out / "thermal.csv", "time_s,temp_c",
                                  (f"{a:g},{b:.4f}" for a, b in zip(cycle.time_s, temp_p)))

    meta = {"tool": "mhems identify synth", "params_source": params.source, "params_sha256": params.sha256,
            "noise_rel": noise_rel, "seed": seed, "cycle": cycle.name, "powertrain": powertrain,
            "warmup_s": tr.warmup_s, "truth": {k: float(getattr(th, k)) for ks in KEYS.values() for k in ks},
            "temp_operating_c": top, "temp_ambient_c": amb,
            "noise": {"engine": "mu_e (1 + noise_rel N)", "transmission": "mu_t (1 + noise_rel N)",
                      "thermal": "temp_c + noise_rel (temp_operating_c - temp_ambient_c) N [K]"}}
    files["meta"] = replace_atomically(out / "synth.json", lambda p: p.write_text(strict_json.dumps(meta, indent=2) + "\n"))
    return files


def _write_csv(path: Path, header: str, rows) -> Path:
    text = header + "\n" + "\n".join(rows) + "\n"
    return replace_atomically(path, lambda p: p.write_text(text))


__all__ = ["FORMATS", "KEYS", "SYMBOLS", "FitResult", "IdentificationError", "RigData",
           "fit_engine", "fit_thermal", "fit_transmission", "multiplier_values", "overlay_document",
           "read_rig_csv", "replace_atomically", "synthesize", "warmup_trace", "write_overlay"]
