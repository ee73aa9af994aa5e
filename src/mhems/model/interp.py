"""Linear interpolation of a cost-to-go on the DP's grid, shared by the DP and the lookahead.

The DP (``mhems_offline.dp.solver``) interpolates J_{k+1} at the successor of every (state,
control) pair; the forward simulation and the EMS node choose, at the actual off-grid
state, the control that minimises stage cost + J_{k+1} (``mhems.model.lookahead``). Both
use these functions, so a decision at a grid point is the DP's own.

Two storages of J: float64 ``(n_E, n_class, n_theta)`` per stage (the DP's working array,
one row per phi_pre class) and the quantised uint16 ``(n_E, n_class, n_theta)`` of the
policy file (``value = offset + scale * q``, ``q == Q_INF`` is +inf; see mhems.policy).
"""

from __future__ import annotations

import math

from mhems.model.jit import model_inline, model_kernel

#: uint16 code of +inf (an infeasible state) in a quantised cost-to-go.
Q_INF = 65535
#: Interpolation weights this close to 0 or 1 snap to the grid point, so that an exact
#: landing on a grid point never mixes in a neighbour (which could be +inf).
SNAP = 1e-12


@model_inline
def locate(axis, x, uniform, step):
    """(lo, hi, frac) of ``x`` on ``axis`` for linear interpolation, clamped to the ends.

    ``frac`` within 1e-12 of a grid point snaps to it (lo == hi, frac 0).
    """
    n = axis.shape[0]
    if x <= axis[0]:  # also every x when n == 1
        return 0, 0, 0.0
    if x >= axis[n - 1]:
        return n - 1, n - 1, 0.0
    if uniform:
        # division, not multiplication by 1/step: an exact grid value gives an exact index
        r = (x - axis[0]) / step
        lo = min(int(r), n - 2)
        f = r - lo
    else:
        lo, hi = 0, n - 1
        while hi - lo > 1:
            mid = (lo + hi) >> 1
            if axis[mid] <= x:
                lo = mid
            else:
                hi = mid
        f = (x - axis[lo]) / (axis[lo + 1] - axis[lo])
    if f < SNAP:
        return lo, lo, 0.0
    if f > 1.0 - SNAP:
        return lo + 1, lo + 1, 0.0
    return lo, lo + 1, f


@model_inline
def interp(J, ip, e, t, E, e_uni, de, T, t_uni, dtk):
    """Bilinear interpolation of float64 ``J[:, ip, :]`` at (e, t); zero weights never touch +inf."""
    i0, i1, fe = locate(E, e, e_uni, de)
    j0, j1, ft = locate(T, t, t_uni, dtk)
    return blend(J, ip, i0, i1, fe, j0, j1, ft)


@model_inline
def blend(J, ip, i0, i1, fe, j0, j1, ft):
    """``interp`` from the ``locate`` results of both axes: the DP locates a successor once
    and blends the rows of every phi_pre class that shares it."""
    if fe == 0.0:
        if ft == 0.0:
            return J[i0, ip, j0]
        return (1.0 - ft) * J[i0, ip, j0] + ft * J[i0, ip, j1]
    if ft == 0.0:
        return (1.0 - fe) * J[i0, ip, j0] + fe * J[i1, ip, j0]
    return ((1.0 - fe) * ((1.0 - ft) * J[i0, ip, j0] + ft * J[i0, ip, j1])
            + fe * ((1.0 - ft) * J[i1, ip, j0] + ft * J[i1, ip, j1]))


@model_inline
def _q(Q, i, c, j, off, scale):
    q = Q[i, c, j]
    if q == Q_INF:
        return math.inf
    return off + scale * q


@model_inline
def interp_q(Q, c, e, t, off, scale, E, e_uni, de, T, t_uni, dtk):
    """``interp`` of the quantised ``Q[:, c, :]`` (class axis ``c``) at (e, t)."""
    i0, i1, fe = locate(E, e, e_uni, de)
    j0, j1, ft = locate(T, t, t_uni, dtk)
    if fe == 0.0:
        if ft == 0.0:
            return _q(Q, i0, c, j0, off, scale)
        return (1.0 - ft) * _q(Q, i0, c, j0, off, scale) + ft * _q(Q, i0, c, j1, off, scale)
    if ft == 0.0:
        return (1.0 - fe) * _q(Q, i0, c, j0, off, scale) + fe * _q(Q, i1, c, j0, off, scale)
    return ((1.0 - fe) * ((1.0 - ft) * _q(Q, i0, c, j0, off, scale) + ft * _q(Q, i0, c, j1, off, scale))
            + fe * ((1.0 - ft) * _q(Q, i1, c, j0, off, scale) + ft * _q(Q, i1, c, j1, off, scale)))


@model_kernel
def quantise_into(Jk, Qr):
    """J (float64, one row per phi_pre class) -> ``Qr`` (uint16, the same rows: the policy
    files' layout); returns (offset, scale): ``offset + scale * q`` with the offset the least
    finite cost and 65534 steps up to the largest, +inf -> Q_INF. The step is (max - min) /
    65534 (1.5 mg for a 100 g spread): well below the DP's own interpolation error. The
    solver's stages and the predictive EMS's window both store J this way."""
    nE, nK, nT = Jk.shape[0], Jk.shape[1], Jk.shape[2]
    lo = math.inf
    hi = -math.inf
    for i in range(nE):
        for c in range(nK):
            for t in range(nT):
                x = Jk[i, c, t]
                if x < math.inf:
                    if x < lo:
                        lo = x
                    if x > hi:
                        hi = x
    if lo == math.inf:
        lo = 0.0
        hi = 0.0
    scale = (hi - lo) / (Q_INF - 1)
    if scale <= 0.0:
        scale = 1.0
    inv = 1.0 / scale
    for i in range(nE):
        for c in range(nK):
            for t in range(nT):
                x = Jk[i, c, t]
                if x < math.inf:
                    q = int((x - lo) * inv + 0.5)
                    Qr[i, c, t] = min(q, Q_INF - 1)
                else:
                    Qr[i, c, t] = Q_INF
    return lo, scale
