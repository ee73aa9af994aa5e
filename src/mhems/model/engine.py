"""Engine: Willans line or tabulated nominal fuel map, torque limit, best operating point."""

import math

from mhems.model import cvt
from mhems.model.jit import model_inline, model_kernel
from mhems.model.layout import NCAND, RMIN, TFRIC, USEMAP, WILLANS_EFF, WMAX, WMIN


@model_kernel
def max_torque_nm(w_rad_s: float, tq_w, tq_t) -> float:
    """Full-load torque [N m], linear between the table's points."""
    n = tq_w.shape[0]
    if w_rad_s <= tq_w[0]:
        return tq_t[0]
    for j in range(1, n):
        if w_rad_s <= tq_w[j]:
            f = (w_rad_s - tq_w[j - 1]) / (tq_w[j] - tq_w[j - 1])
            return tq_t[j - 1] + f * (tq_t[j] - tq_t[j - 1])
    return tq_t[n - 1]


@model_kernel
def _interp_index(axis, x):
    n = axis.shape[0]
    if x <= axis[0]:
        return 0, 0.0
    if x >= axis[n - 1]:
        return n - 2, 1.0
    lo, hi = 0, n - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if axis[mid] <= x:
            lo = mid
        else:
            hi = mid
    return lo, (x - axis[lo]) / (axis[lo + 1] - axis[lo])


@model_inline
def fuel_power_nominal_w(p_e_w: float, w_rad_s: float, P, map_w, map_t, map_f) -> float:
    """Fuel power at operating temperature [W] for engine power ``p_e_w`` at speed ``w_rad_s``.

    Willans line P_f = (P_e + p_me0 V_d w / (4 pi)) / e, or bilinear interpolation of the
    tabulated map (speed x torque, clamped at its edges).
    """
    if P[USEMAP] > 0.5:
        torque = p_e_w / w_rad_s
        i, fi = _interp_index(map_w, w_rad_s)
        j, fj = _interp_index(map_t, torque)
        f00 = map_f[i, j]
        f01 = map_f[i, j + 1]
        f10 = map_f[i + 1, j]
        f11 = map_f[i + 1, j + 1]
        return (1 - fi) * ((1 - fj) * f00 + fj * f01) + fi * ((1 - fj) * f10 + fj * f11)
    return (p_e_w + P[TFRIC] * w_rad_s) / P[WILLANS_EFF]


@model_kernel
def _drive_cost(w, w_out, p_out, mu_t, P, tq_w, tq_t, map_w, map_t, map_f):
    ok, p_in, p_t, p_c, ratio = cvt.drive(w, w_out, p_out, mu_t, P)
    if not ok:
        return math.inf, 0.0, 0.0, 0.0, 0.0, -math.inf
    margin = max_torque_nm(w, tq_w, tq_t) - p_in / w
    if margin < 0.0:
        return math.inf, p_in, p_t, p_c, ratio, margin
    return fuel_power_nominal_w(p_in, w, P, map_w, map_t, map_f), p_in, p_t, p_c, ratio, margin


@model_kernel
def best_operating_point(w_out, p_out, mu_t, P, tq_w, tq_t, map_w, map_t, map_f):
    """Engine speed that drives the car at least fuel (static optimisation, engine mode).

    The CVT ratio (and Ct slip below the ratio range) follows from the speed. With the
    Willans line fuel rises with speed at a given output power (friction and CVT drag grow
    faster than the ratio term falls), so the optimum is the lowest speed at which the
    torque limit holds; it is found by a scan and a bisection. With a tabulated map the
    scan is followed by a golden-section refinement around the best candidate.

    Returns
    -------
    feasible, w_e, p_e, p_t, p_c, ratio
        When no speed is feasible the point of the largest torque margin is returned with
        ``feasible`` False.
    """
    lo = max(P[WMIN], P[RMIN] * w_out)
    hi = P[WMAX]
    if lo > hi:
        return False, hi, 0.0, 0.0, 0.0, 0.0
    n = int(P[NCAND])
    best_f = math.inf
    best_w = lo
    prev_w = lo
    found = -1
    least_bad_w = lo
    least_bad_margin = -math.inf
    for j in range(n):
        w = lo * (hi / lo) ** (j / (n - 1.0))
        f, p_in, p_t, p_c, ratio, margin = _drive_cost(w, w_out, p_out, mu_t, P, tq_w, tq_t, map_w, map_t, map_f)
        if margin > least_bad_margin:
            least_bad_margin = margin
            least_bad_w = w
        if f < best_f:
            best_f = f
            best_w = w
            if found < 0:
                found = j
            if P[USEMAP] < 0.5:
                break  # Willans: the first feasible speed is the best grid speed
        if found < 0:
            prev_w = w
    if found < 0:
        f, p_in, p_t, p_c, ratio, margin = _drive_cost(least_bad_w, w_out, p_out, mu_t, P, tq_w, tq_t, map_w, map_t, map_f)
        return False, least_bad_w, p_in, p_t, p_c, ratio
    if P[USEMAP] < 0.5:
        if found > 0:  # bisection of the torque-limit boundary between prev_w and best_w
            a, b = prev_w, best_w
            for _ in range(30):
                m = 0.5 * (a + b)
                f, p_in, p_t, p_c, ratio, margin = _drive_cost(m, w_out, p_out, mu_t, P, tq_w, tq_t, map_w, map_t, map_f)
                if margin >= 0.0:
                    b = m
                else:
                    a = m
                if b - a < 1e-6 * b:
                    break
            best_w = b
    else:  # golden section around the best grid speed
        step = (hi / lo) ** (1.0 / (n - 1.0))
        a = max(lo, best_w / step)
        b = min(hi, best_w * step)
        gr = 0.6180339887498949
        c = b - gr * (b - a)
        d = a + gr * (b - a)
        fc = _drive_cost(c, w_out, p_out, mu_t, P, tq_w, tq_t, map_w, map_t, map_f)[0]
        fd = _drive_cost(d, w_out, p_out, mu_t, P, tq_w, tq_t, map_w, map_t, map_f)[0]
        for _ in range(20):
            if fc < fd:
                b, d, fd = d, c, fc
                c = b - gr * (b - a)
                fc = _drive_cost(c, w_out, p_out, mu_t, P, tq_w, tq_t, map_w, map_t, map_f)[0]
            else:
                a, c, fc = c, d, fd
                d = a + gr * (b - a)
                fd = _drive_cost(d, w_out, p_out, mu_t, P, tq_w, tq_t, map_w, map_t, map_f)[0]
        cand = c if fc < fd else d
        if min(fc, fd) < best_f:
            best_w = cand
    f, p_in, p_t, p_c, ratio, margin = _drive_cost(best_w, w_out, p_out, mu_t, P, tq_w, tq_t, map_w, map_t, map_f)
    return True, best_w, p_in, p_t, p_c, ratio
