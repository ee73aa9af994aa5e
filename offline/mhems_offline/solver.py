"""Deterministic DP, backward over the cycle, on the plant model of ``mhems.model.plant``.

Recursion (paper eq. 6, no final-state constraint, J_N = 0):

    J_k(x) = min_u [ g(x, u, w_k) + J_{k+1}(f(x, u, w_k)) ],   x = (E_r, phi_pre, theta_p)

with g = fuel of the step plus any mode-switch penalty [g]. J_{k+1} is interpolated
linearly in E_r and theta_p (bilinear; exact in phi_pre, since phi_pre(k+1) = phi(k)); an
infeasible control costs +inf; a state where no control gives a finite cost gets +inf and is
counted per stage (``DPResult.dead_states_per_stage``).

The whole backward sweep runs in one compiled function (``parallel=True``: the states of a
stage are shared out over the cores with ``prange``); Python only sees blocks of stages
(for the progress bar). The physics is the model's: ``plant.step_controls`` evaluates all
controls of a state with the pieces ``step_one`` is built from, bit for bit the same
results (tests/src/model/test_plant.py); there is no second copy of the model here.

Work saved, none of it changing a result (tests/offline/test_bruteforce.py):
* phi_pre values that behave identically (``DPProblem.mode_prev_classes``: with the default
  switch-penalty table, phi_pre = 2 and 3 give the same step; only leaving mode 1 costs an
  engine start) are evaluated once: 2 evaluations per (E_r, theta, u) instead of 3.
* What the controls of a state share is computed once per state (each mode's power flows
  up to sigma), what the states of a stage share once per stage (the road load, mode 3's
  engine operating point per temperature), what the grid shares once per solve (rotor and
  temperature terms).
* No reference counting in the kernel or the model (``_nrt=False``, mhems.model.jit).
* Interpolation weights snap to 0/1 within 1e-12 of a grid point, so an exact landing on a
  grid point never mixes in a neighbour (which could be +inf).

docs/DP.md has the figures.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import numba
import numpy as np
from numba import get_thread_id, njit, prange

from mhems.model.jit import register_dependent
from mhems.model.plant import control_table, grid_terms, kernel_args, stage_terms, step_controls
from mhems_offline.errors import SolverError
from mhems_offline.problem import NO_CONTROL, DPProblem

register_dependent(__file__)  # the kernel inlines the model: recompile it when the model changes

#: Bumped whenever a change to the solver can change its results (part of cache keys).
SOLVER_VERSION = "1.0.0"

#: Kernel flags (``_backward``'s ``what``): the full recursion, or model evaluation only
#: (no interpolation, no argmin bookkeeping; for the time breakdown of the benchmark).
FULL, MODEL_ONLY = 0, 1

_SNAP = 1e-12


@njit(cache=True, inline="always")
def _locate(axis, x, uniform, step):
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
    if f < _SNAP:
        return lo, lo, 0.0
    if f > 1.0 - _SNAP:
        return lo + 1, lo + 1, 0.0
    return lo, lo + 1, f


@njit(cache=True, inline="always")
def _interp(J, ip, e, t, E, e_uni, de, T, t_uni, dtk):
    """Bilinear interpolation of J[:, ip, :] at (e, t); zero weights never touch +inf."""
    i0, i1, fe = _locate(E, e, e_uni, de)
    j0, j1, ft = _locate(T, t, t_uni, dtk)
    if fe == 0.0:
        if ft == 0.0:
            return J[i0, ip, j0]
        return (1.0 - ft) * J[i0, ip, j0] + ft * J[i0, ip, j1]
    if ft == 0.0:
        return (1.0 - fe) * J[i0, ip, j0] + fe * J[i1, ip, j0]
    return ((1.0 - fe) * ((1.0 - ft) * J[i0, ip, j0] + ft * J[i0, ip, j1])
            + fe * ((1.0 - ft) * J[i1, ip, j0] + ft * J[i1, ip, j1]))


@njit(parallel=True, cache=True, _nrt=False)
def _backward(k_lo, k_hi, v_arr, a_arr, E, e_uni, de, T, t_uni, dtk, e0, w_p0, spin, mu_e, mu_t, p_a,
              cls_rep, cls_of_pre, counts, c_mode, c_sig, c_idx, has_mode, P, tq_w, tq_t, map_w, map_t, map_f,
              pen, J, U, dead, op, bufs, dead_s, what):
    """Stages k_hi-1 down to k_lo: fill J[k], U[k], dead[k] from J[k+1].

    J : (n+1, nE, 3, nT) float64, U : (n, nE, 3, nT) uint8; the phi_pre axis is indexed
    by phi_pre - 1 (rows of phi_pre values that are not states stay +inf / NO_CONTROL).
    ``e0, w_p0, spin`` and ``mu_e, mu_t, p_a`` are ``plant.grid_terms`` of the grids,
    ``c_mode, c_sig, has_mode`` a ``plant.control_table``; ``op`` (nT, 5), ``bufs`` (threads, classes x
    controls, 3) and ``dead_s`` (states) are work arrays.

    Compiled without reference counting (``_nrt=False``, as the model): the kernel
    allocates nothing, and the atomic increments and decrements numba would emit around
    every call that passes an array make the two cores fight over a cache line (measured on
    NEDC: the model evaluation 4 times slower, 5.9 s against 1.4 s).
    """
    nE = E.shape[0]
    nT = T.shape[0]
    nC = c_mode.shape[0]
    nK = cls_rep.shape[0]
    nS = nE * nT
    for k in range(k_hi - 1, k_lo - 1, -1):
        p_w, w_out, p_out = stage_terms(v_arr[k], a_arr[k], mu_t, P, tq_w, tq_t, map_w, map_t, map_f, op)
        Jn = J[k + 1]
        Jk = J[k]
        Uk = U[k]
        for si in prange(nS):
            ie = si // nT
            it = si - ie * nT
            buf = bufs[get_thread_id()]
            step_controls(buf, e0[ie], T[it], mu_e[it], mu_t[it], p_a[it], w_p0[ie], spin[ie], p_w, w_out, p_out,
                          op[it], cls_rep, c_mode, c_sig, has_mode, P, tq_w, tq_t, map_w, map_t, map_f, pen)
            nd = 0
            for c in range(nK):
                best = math.inf
                bu = NO_CONTROL
                for j in range(nC):
                    r = c * nC + j
                    g = buf[r, 2]
                    if g == math.inf:
                        continue
                    if what == 0:
                        cost = g + _interp(Jn, c_idx[j], buf[r, 0], buf[r, 1], E, e_uni, de, T, t_uni, dtk)
                    else:
                        cost = g
                    if cost < best:
                        best = cost
                        bu = j
                if bu == NO_CONTROL:
                    nd += counts[c]
                for p in range(3):
                    if cls_of_pre[p] == c:
                        Jk[ie, p, it] = best
                        Uk[ie, p, it] = bu
            dead_s[si] = nd
        nd = 0
        for si in range(nS):  # a plain loop: dead_s.sum() would become a parallel reduction that allocates
            nd += dead_s[si]
        dead[k] = nd


def _uniform_step(axis: np.ndarray) -> tuple[bool, float]:
    if axis.size < 2:
        return True, 1.0
    d = np.diff(axis)
    return bool(np.allclose(d, d[0], rtol=1e-12, atol=0.0)), float(d[0])


def kernel_inputs(problem: DPProblem) -> dict:
    """Arrays of the problem in the form ``_backward`` takes them."""
    E = np.ascontiguousarray(problem.energy_axis_j, dtype=np.float64)
    T = np.ascontiguousarray(problem.temp_axis_c, dtype=np.float64)
    e_uni, de = _uniform_step(E)
    t_uni, dtk = _uniform_step(T)
    classes = problem.mode_prev_classes
    cls_rep = np.array([c[0] for c in classes], dtype=np.int64)
    cls_of_pre = np.full(3, -1, dtype=np.int64)
    for i, c in enumerate(classes):
        for p in c:
            cls_of_pre[p - 1] = i
    counts = np.array([len(c) for c in classes], dtype=np.int64)
    kargs = kernel_args(problem.plant)  # float64, contiguous, shapes checked (layout.pack)
    rotor, temp = grid_terms(E, T, kargs)
    c_mode, c_sig, has_mode = control_table(problem.controls, problem.hybrid)  # valid by construction (DPProblem)
    return dict(
        v=np.ascontiguousarray(problem.cycle.step_speed_m_s, dtype=np.float64),
        a=np.ascontiguousarray(problem.cycle.step_accel_m_s2, dtype=np.float64),
        E=E, e_uni=e_uni, de=de, T=T, t_uni=t_uni, dtk=dtk, cls_rep=cls_rep, cls_of_pre=cls_of_pre,
        c_mode=c_mode, c_sig=c_sig, c_idx=c_mode - 1, has_mode=has_mode,
        kargs=kargs, rotor=rotor, temp=temp, counts=counts,
    )


def run_backward(problem: DPProblem, *, what: int = FULL, block: int = 64,
                 progress: Callable[[int, int], None] | None = None) -> dict:
    """Backward sweep.

    Returns
    -------
    dict
        ``J``, ``U``, ``dead``, ``solve_s``, ``compile_s`` (kernel compile or cache load,
        not in ``solve_s``), ``evaluations`` ((state, control) pairs evaluated).
    """
    ki = kernel_inputs(problem)
    n = problem.n_steps
    nE, nT = ki["E"].size, ki["T"].size
    J = np.full((n + 1, nE, 3, nT), np.inf)
    J[n] = 0.0
    U = np.full((n, nE, 3, nT), NO_CONTROL, dtype=np.uint8)
    dead = np.zeros(n, dtype=np.int64)
    n_buf = numba.config.NUMBA_NUM_THREADS  # get_thread_id() < NUMBA_NUM_THREADS, whatever set_num_threads says
    # one scratch buffer per thread, 16 rows (384 bytes) longer than needed so that no
    # cache line holds the rows of two threads (false sharing)
    work = (np.zeros((nT, 5)), np.empty((n_buf, ki["cls_rep"].size * ki["c_mode"].size + 16, 3)),
            np.zeros(nE * nT, dtype=np.int64))
    args = (ki["v"], ki["a"], ki["E"], ki["e_uni"], ki["de"], ki["T"], ki["t_uni"], ki["dtk"], *ki["rotor"],
            *ki["temp"], ki["cls_rep"], ki["cls_of_pre"], ki["counts"], ki["c_mode"], ki["c_sig"], ki["c_idx"],
            ki["has_mode"], *ki["kargs"], J, U, dead, *work, what)
    # an empty sweep compiles the kernel (or loads it from numba's cache) outside the timing
    tc = time.perf_counter()
    _backward(n, n, *args)
    compile_s = time.perf_counter() - tc
    t0 = time.perf_counter()
    k_hi = n
    if progress is not None:
        progress(0, n)
    while k_hi > 0:
        k_lo = max(0, k_hi - block)
        _backward(k_lo, k_hi, *args)
        k_hi = k_lo
        if progress is not None:
            progress(n - k_hi, n)
    elapsed = time.perf_counter() - t0
    return {"J": J, "U": U, "dead": dead, "solve_s": elapsed, "compile_s": compile_s,
            "evaluations": n * problem.evaluations_per_stage}


def interpolate_cost_to_go(problem: DPProblem, J0: np.ndarray, x) -> float:
    """J_0 at the state x = (E_r, phi_pre, theta_p) (bilinear in E_r and theta, exact phi_pre)."""
    ki = kernel_inputs(problem)
    theta = float(x[2]) if problem.with_theta else float(ki["T"][0])
    return float(_interp(J0, int(x[1]) - 1, float(x[0]), theta, ki["E"], ki["e_uni"], ki["de"],
                         ki["T"], ki["t_uni"], ki["dtk"]))


def solve(problem: DPProblem, *, progress: Callable[[int, int], None] | None = None,
          simulate_forward: bool = True) -> "DPResult":
    """Solve the DP of ``problem`` backward over its cycle, then simulate its policy forward.

    Parameters
    ----------
    problem : DPProblem
        Cycle, setting, plant parameters, grids, with or without theta.
    progress : callable, optional
        ``progress(stages_done, stages_total)``, called after each block of stages.
    simulate_forward : bool
        Run the policy on the setting's plant from x(0) (``DPResult.trajectory``).

    Returns
    -------
    DPResult
        ``success`` is False (with the reason in ``message``) when J_0(x0) is +inf.

    Raises
    ------
    SolverError
        If the cycle has no steps.
    """
    from mhems_offline.result import DPResult

    if problem.n_steps < 1:
        raise SolverError(f"cycle {problem.cycle.name!r} has no steps")
    out = run_backward(problem, progress=progress)
    return DPResult.from_solution(problem, out["J"], out["U"], out["dead"], out["solve_s"],
                                  simulate_forward=simulate_forward,
                                  stats={k: out[k] for k in ("compile_s", "evaluations")})
