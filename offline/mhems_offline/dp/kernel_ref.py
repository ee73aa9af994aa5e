"""Today's DP kernel (solver version 3.0.0), kept verbatim as the reference of the new one.

``backward_ref`` is the backward sweep ``mhems_offline.dp.solver._backward`` was before the
issue "A 4x faster DP kernel": the same arguments, the same results. It stays so that the
equality tests (tests/offline/dp/test_kernel.py) and ``make bench`` (tests/offline/dp/test_bench_dp.py)
can run both kernels side by side in one process: ``solver.run_backward(..., kernel="ref")``.
Nothing else uses it.
"""

from __future__ import annotations

import math

from numba import get_thread_id, njit, prange

from mhems.model.interp import blend, locate, quantise_into
from mhems.model.jit import register_dependent
from mhems.model.plant import stage_terms, step_controls
from mhems_offline.dp.problem import NO_CONTROL

register_dependent(__file__)  # the kernel inlines the model: recompile it when the model changes


@njit(parallel=True, cache=True, _nrt=False)
def backward_ref(k_lo, k_hi, v_arr, a_arr, E, e_uni, de, T, t_uni, dtk, e0, w_p0, spin, mu_e, mu_t, p_a,
              ev_rep, ev_lo, ev_hi, succ, ctl_ptr, ctl_j, counts, c_mode, c_sig, has_mode, P, tq_w, tq_t, map_w,
              map_t, map_f,
              pen, J, full, U, Q, q_off, q_scale, dead, op, bufs, locs_i, locs_f, dead_s, what):
    """Stages k_hi-1 down to k_lo: fill J[k], U[k], dead[k] from J[k+1], and the quantised
    J_k into Q[k-1] (the cost-to-go the lookahead of step k-1 reads).

    J : float64 (n+1, nE, nK, nT) when ``full``, else (2, nE, nK, nT) used as a ring (stage k
    in J[k & 1]); U : (n, nE, nK, nT) uint8; the third axis is the phi_pre class
    (``DPProblem.mode_prev_classes``). Q : (n, nE, nK, nT) uint16 with ``q_off``/``q_scale``
    per row (``_quantise``).
    The model is evaluated once per evaluation group (``ev_rep``: its phi_pre code, lock 0);
    classes ``ev_lo[v]..ev_hi[v]-1`` share group v's evaluations, and ``succ[c, j]`` is the
    successor class of control j from class c (-1: the dwell lock forbids it); the controls a
    class allows are ``ctl_j[ctl_ptr[c]:ctl_ptr[c + 1]]`` (ascending). A successor
    is located on the grid once and blended from the rows of every class that reaches it.
    ``e0, w_p0, spin`` and ``mu_e, mu_t, p_a`` are ``plant.grid_terms`` of the grids,
    ``c_mode, c_sig, has_mode`` a ``plant.control_table``; ``op`` (nT, 5), ``bufs`` (threads,
    groups x controls, 3), ``bests`` (threads, 2, classes) and ``dead_s`` (states) are work arrays.

    Compiled without reference counting (``_nrt=False``, as the model): the kernel
    allocates nothing, and the atomic increments and decrements numba would emit around
    every call that passes an array make the two cores fight over a cache line (measured on
    NEDC: the model evaluation 4 times slower, 5.9 s against 1.4 s).
    """
    nE = E.shape[0]
    nT = T.shape[0]
    nC = c_mode.shape[0]
    nV = ev_rep.shape[0]
    nS = nE * nT
    for k in range(k_hi - 1, k_lo - 1, -1):
        v = v_arr[k]
        a = a_arr[k]
        p_w, w_out, p_out = stage_terms(v, a, mu_t, P, tq_w, tq_t, map_w, map_t, map_f, op)
        Jn = J[k + 1] if full else J[(k + 1) & 1]
        Jk = J[k] if full else J[k & 1]
        Uk = U[k]
        for si in prange(nS):
            ie = si // nT
            it = si - ie * nT
            tid = get_thread_id()
            buf = bufs[tid]
            li = locs_i[tid]
            lf = locs_f[tid]
            step_controls(buf, e0[ie], T[it], mu_e[it], mu_t[it], p_a[it], w_p0[ie], spin[ie], v, a, p_w, w_out,
                          p_out, op[it], ev_rep, c_mode, c_sig, has_mode, P, tq_w, tq_t, map_w, map_t, map_f, pen)
            nd = 0
            for ev in range(nV):
                lo = ev_lo[ev]
                hi = ev_hi[ev]
                share = hi - lo > 1
                # the group's free class (lock 0) allows every control: it locates each successor
                # on the grid, and keeps the result for the group's locked classes
                best = math.inf
                bu = NO_CONTROL
                for j in range(nC):
                    r = ev * nC + j
                    g = buf[r, 2]
                    if g == math.inf:
                        continue
                    if what == 0:
                        i0, i1, fe = locate(E, buf[r, 0], e_uni, de)
                        j0, j1, ft = locate(T, buf[r, 1], t_uni, dtk)
                        if share:
                            li[r, 0] = i0
                            li[r, 1] = i1
                            li[r, 2] = j0
                            li[r, 3] = j1
                            lf[r, 0] = fe
                            lf[r, 1] = ft
                        cost = g + blend(Jn, succ[lo, j], i0, i1, fe, j0, j1, ft)
                    else:
                        cost = g
                    if cost < best:
                        best = cost
                        bu = j
                Jk[ie, lo, it] = best
                Uk[ie, lo, it] = bu
                if bu == NO_CONTROL:
                    nd += counts[lo]
                for c in range(lo + 1, hi):  # a locked class visits only the controls it allows
                    best = math.inf
                    bu = NO_CONTROL
                    for q in range(ctl_ptr[c], ctl_ptr[c + 1]):
                        j = ctl_j[q]
                        r = ev * nC + j
                        g = buf[r, 2]
                        if g == math.inf:
                            continue
                        if what == 0:
                            cost = g + blend(Jn, succ[c, j], li[r, 0], li[r, 1], lf[r, 0], li[r, 2], li[r, 3],
                                             lf[r, 1])
                        else:
                            cost = g
                        if cost < best:
                            best = cost
                            bu = j
                    Jk[ie, c, it] = best
                    Uk[ie, c, it] = bu
                    if bu == NO_CONTROL:
                        nd += counts[c]
            dead_s[si] = nd
        nd = 0
        for si in range(nS):  # a plain loop: dead_s.sum() would become a parallel reduction that allocates
            nd += dead_s[si]
        dead[k] = nd
        if k >= 1:
            _quantise(Jk, Q[k - 1], q_off, q_scale, k - 1)


@njit(cache=True, _nrt=False)
def _quantise(Jk, Qr, q_off, q_scale, r):
    """J_k (float64, one row per phi_pre class) -> Qr (uint16, the same rows), its offset and
    scale into row ``r`` of ``q_off``/``q_scale`` (``mhems.model.interp.quantise_into``)."""
    lo, scale = quantise_into(Jk, Qr)
    q_off[r] = lo
    q_scale[r] = scale
