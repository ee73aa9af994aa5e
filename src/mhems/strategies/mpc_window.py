"""The predictive EMS's window DP: the deterministic DP over a previewed window, solved only
over the states the actual state can reach.

At step k the window holds the demand of steps k .. k+h (``v``, ``a``) and the terminal
value J_{h+1} (the SDP's gamma * Jexp of the bin of step k+h). The DP of the window is

    J_i(x) = gamma * min_u [ g(x, u, v_i, a_i) + J_{i+1}(f(x, u)) ]     i = h .. 1,

the stage backup of the deterministic solver (``mhems_offline.solver._backward``: the same
``plant.step_controls``, the same classes (``mhems.model.classes``), the same ``locate``
and ``blend``), and the decision at the actual state is the SDP's one-step lookahead on J_1.

**Only the reachable band.** The lookahead at the actual state x0 reads J_1 at the grid
points bracketing the successors of x0; J_1 at a grid point reads J_2 at the points
bracketing its successors; and so on. A forward pass collects, per stage, the index box (E_r
x theta, every class) that holds all of these (``hull``), evaluating the model once per grid
point of the box and control; the backward pass then blends over the stored evaluations.
Every value the decision depends on is computed exactly as on the full grid, so the
decision equals the full-grid window DP's (tests/src/strategies/test_mpc.py), while the box
is a narrow band of theta (the powertrain warms by a fraction of a kelvin per second) and of
E_r near the start of the window.
"""

from __future__ import annotations

import math

import numpy as np

from mhems.model.interp import blend, locate, quantise_into
from mhems.model.jit import model_kernel, register_dependent
from mhems.model.plant import stage_terms, step_controls, step_one

register_dependent(__file__)  # the kernel inlines the model: recompile it when the model changes


@model_kernel
def _widen(box, i0, i1, j0, j1):
    """Widen ``box`` (ie_lo, ie_hi, it_lo, it_hi) to hold the index ranges i0..i1, j0..j1."""
    if i0 < box[0]:
        box[0] = i0
    if i1 > box[1]:
        box[1] = i1
    if j0 < box[2]:
        box[2] = j0
    if j1 > box[3]:
        box[3] = j1


@model_kernel
def _open(box, nE, nT):
    """An empty box, to be widened."""
    box[0] = nE
    box[1] = -1
    box[2] = nT
    box[3] = -1


@model_kernel
def _close(box):
    """A box nothing widened (no feasible successor) becomes the grid's corner."""
    if box[1] < 0:
        box[0] = 0
        box[1] = 0
        box[2] = 0
        box[3] = 0


@model_kernel
def solve_window(h, v_arr, a_arr, e_x0, code_x0, t_x0, gamma, J_term, theta_band, E, e_uni, de, T, t_uni, dtk, e0g,
                 w_p0g, spin_g, mu_e_g, mu_t_g, p_a_g, ev_rep, ev_lo, ev_hi, succ, ctl_ptr, ctl_j, c_mode, c_sig,
                 has_mode, P, tq_w, tq_t, map_w, map_t, map_f, pen, J, bufs, locs_i, locs_f, boxes, op, s):
    """J_1 of the window (``J[1]``, +inf outside ``boxes[1]``) for the actual state
    (``e_x0``, ``code_x0``, ``t_x0``) before step 0 of ``v_arr``/``a_arr`` (length >= h + 1).

    ``J_term`` (n_E, n_class, n_theta) is J_{h+1}. ``theta_band`` > 0: keep every stage's theta
    range to that many grid temperatures from the one at or below the actual temperature's
    successors (at least stage 1's), successors' temperatures clamped into it (module
    docstring: "The theta band"); 0: the exact dependency cone. Work arrays: ``J`` (h + 2, n_E, n_class, n_theta), ``bufs`` (h + 1,
    n_E * n_theta, groups * controls, 3), ``locs_i``/``locs_f`` (the same, 4 / 2: the
    successors located on the grid), ``boxes`` (h + 2, 4) int64, ``op`` (h + 1, n_theta, 5),
    ``s`` a signal vector. Returns the number of model evaluations (grid points x groups) of
    the forward pass. With h = 0, J_1 is ``J_term`` itself.
    """
    nE = E.shape[0]
    nT = T.shape[0]
    nC = c_mode.shape[0]
    nV = ev_rep.shape[0]
    nK = J.shape[2]
    # stage 1's box: the brackets of the actual state's successors under step 0
    b = boxes[1]
    _open(b, nE, nT)
    for j in range(nC):
        e1, t1, _g, bad = step_one(e_x0, code_x0, t_x0, c_mode[j], c_sig[j], v_arr[0], a_arr[0], P, tq_w, tq_t,
                                   map_w, map_t, map_f, pen, s)
        if not bad:
            i0, i1, _fe = locate(E, e1, e_uni, de)
            j0, j1, _ft = locate(T, t1, t_uni, dtk)
            _widen(b, i0, i1, j0, j1)
    _close(b)  # no feasible control: the lookahead will say so
    t_lo = T[b[2]]
    t_hi = T[min(max(b[3], b[2] + theta_band - 1), nT - 1)]
    evals = 0
    # forward: evaluate stages 1..h over their boxes, locate every successor, widen the next box
    for i in range(1, h + 1):
        b = boxes[i]
        nb = boxes[i + 1]
        _open(nb, nE, nT)
        clamp = theta_band > 0 and i < h  # J_{h+1} is the whole terminal array
        v = v_arr[i]
        a = a_arr[i]
        p_w, w_out, p_out = stage_terms(v, a, mu_t_g, P, tq_w, tq_t, map_w, map_t, map_f, op[i])
        for ie in range(b[0], b[1] + 1):
            for it in range(b[2], b[3] + 1):
                pt = ie * nT + it
                buf = bufs[i, pt]
                li = locs_i[i, pt]
                lf = locs_f[i, pt]
                step_controls(buf, e0g[ie], T[it], mu_e_g[it], mu_t_g[it], p_a_g[it], w_p0g[ie], spin_g[ie], v, a,
                              p_w, w_out, p_out, op[i, it], ev_rep, c_mode, c_sig, has_mode, P, tq_w, tq_t, map_w,
                              map_t, map_f, pen)
                evals += nV
                for r in range(nV * nC):
                    if buf[r, 2] < math.inf:
                        t1 = buf[r, 1]
                        if clamp:
                            t1 = min(max(t1, t_lo), t_hi)
                        i0, i1, fe = locate(E, buf[r, 0], e_uni, de)
                        j0, j1, ft = locate(T, t1, t_uni, dtk)
                        li[r, 0] = i0
                        li[r, 1] = i1
                        li[r, 2] = j0
                        li[r, 3] = j1
                        lf[r, 0] = fe
                        lf[r, 1] = ft
                        _widen(nb, i0, i1, j0, j1)
        _close(nb)
    # backward: J_i over box i from J_{i+1} (J_{h+1} = J_term)
    for i in range(h, 0, -1):
        b = boxes[i]
        Jn = J_term if i == h else J[i + 1]
        Jk = J[i]
        for ie in range(nE):
            for c in range(nK):
                for it in range(nT):
                    Jk[ie, c, it] = math.inf
        for ie in range(b[0], b[1] + 1):
            for it in range(b[2], b[3] + 1):
                pt = ie * nT + it
                buf = bufs[i, pt]
                li = locs_i[i, pt]
                lf = locs_f[i, pt]
                for ev in range(nV):
                    for c in range(ev_lo[ev], ev_hi[ev]):
                        best = math.inf
                        for q in range(ctl_ptr[c], ctl_ptr[c + 1]):
                            j = ctl_j[q]
                            r = ev * nC + j
                            g = buf[r, 2]
                            if g == math.inf:
                                continue
                            cost = g + blend(Jn, succ[c, j], li[r, 0], li[r, 1], lf[r, 0], li[r, 2], li[r, 3],
                                             lf[r, 1])
                            if cost < best:
                                best = cost
                        Jk[ie, c, it] = gamma * best
    if h == 0:
        for ie in range(nE):
            for c in range(nK):
                for it in range(nT):
                    J[1, ie, c, it] = J_term[ie, c, it]
    return evals


class Window:
    """The work arrays and constant inputs of ``solve_window`` for one strategy file and plant,
    for windows of up to ``h_max`` + 1 steps (allocated once: a decision allocates nothing)."""

    def __init__(self, E: np.ndarray, T: np.ndarray, n_class: int, kernel_arrays: dict, c_mode: np.ndarray,
                 c_sig: np.ndarray, has_mode: np.ndarray, kargs: tuple, h_max: int):
        from mhems.model.layout import NSIG
        from mhems.model.plant import grid_terms

        self.E = np.ascontiguousarray(E, dtype=np.float64)
        self.T = np.ascontiguousarray(T, dtype=np.float64)
        self.e_uni, self.de = _uniform(self.E)
        self.t_uni, self.dtk = _uniform(self.T)
        nE, nT = self.E.size, self.T.size
        rotor, temp = grid_terms(self.E, self.T, kargs)
        ka = kernel_arrays
        self._grid = (self.E, self.e_uni, self.de, self.T, self.t_uni, self.dtk, *rotor, *temp, ka["ev_rep"],
                      ka["ev_lo"], ka["ev_hi"], ka["succ"], ka["ctl_ptr"], ka["ctl_j"], c_mode, c_sig, has_mode,
                      *kargs)
        rows = ka["ev_rep"].size * c_mode.size
        self.h_max = int(h_max)
        self.J = np.full((h_max + 2, nE, n_class, nT), np.inf)
        self._work = (self.J, np.zeros((h_max + 1, nE * nT, rows, 3)),
                      np.zeros((h_max + 1, nE * nT, rows, 4), dtype=np.int64), np.zeros((h_max + 1, nE * nT, rows, 2)),
                      np.zeros((h_max + 2, 4), dtype=np.int64), np.zeros((h_max + 1, nT, 5)), np.zeros(NSIG))
        self.Q = np.empty((nE, n_class, nT), dtype=np.uint16)
        self._mix = np.empty((nE, n_class, nT))
        self.evaluations = 0

    def cost_to_go_1(self, h: int, v: np.ndarray, a: np.ndarray, state, gamma: float, J_term: np.ndarray,
                     theta_band: int = 2, trust: float = 1.0, J_other: np.ndarray | None = None):
        """J_1 of the window of steps 0..h at ``state`` = (E_r, code, theta), quantised:
        (Q, offset, scale), Q a view of this window's array (copy to keep it). With ``trust``
        < 1, J_1 is blended with ``J_other`` (the SDP's cost-to-go of the present bin):
        trust * J_1 + (1 - trust) * J_other."""
        self.evaluations = solve_window(h, v, a, float(state[0]), float(state[1]), float(state[2]), gamma, J_term,
                                        int(theta_band), *self._grid, *self._work)
        J1 = self.J[1]
        if trust < 1.0:
            J1 = self._mix
            np.multiply(self.J[1], trust, out=J1)
            J1 += (1.0 - trust) * J_other
        off, scale = quantise_into(J1, self.Q)
        return self.Q, off, scale

    @property
    def boxes(self) -> np.ndarray:
        """The last window's index boxes (ie_lo, ie_hi, it_lo, it_hi) per stage 1..h."""
        return self._work[4]


def _uniform(axis: np.ndarray) -> tuple[bool, float]:
    if axis.size < 2:
        return True, 1.0
    d = np.diff(axis)
    return bool(np.allclose(d, d[0], rtol=1e-12, atol=0.0)), float(d[0])


__all__ = ["Window", "solve_window"]
