"""Deterministic DP, backward over the cycle, on the plant model of ``mhems.model.plant``.

Recursion (paper eq. 6, no final-state constraint, J_N = 0):

    J_k(x) = min_u [ g(x, u, w_k) + J_{k+1}(f(x, u, w_k)) ],   x = (E_r, phi_pre, theta_p)

with g = fuel of the step plus any mode-switch penalty [g]. J_{k+1} is interpolated
linearly in E_r and theta_p (bilinear; exact in phi_pre, whose successor is the model's
``comfort.next_code`` of the control: the mode, with a dwell lock when minimum engine-on /
engine-off times are set); an infeasible control (including one a comfort rule forbids)
costs +inf; a state where no control gives a finite cost gets +inf and is counted per stage
(``DPResult.dead_states_per_stage``).

The whole backward sweep runs in one compiled function (``parallel=True``: the states of a
stage are shared out over the cores with ``prange``); Python only sees blocks of stages
(for the progress bar). The physics is the model's: ``plant.step_controls`` evaluates all
controls of a state with the pieces ``step_one`` is built from, bit for bit the same
results (tests/src/model/test_plant.py); there is no second copy of the model here.

Work saved, none of it changing a result (tests/offline/dp/test_bruteforce.py):
* phi_pre codes that behave identically are evaluated once (``DPProblem.eval_classes``:
  with the default switch-penalty table, phi_pre = 2 and 3 give the same step; only
  leaving mode 1 costs an engine start): 2 model evaluations per (E_r, theta, u) instead of 3.
* A dwell lock only removes the controls that would start or stop the engine; the other
  controls of a locked code cost what they cost from the free code of its mode. So the
  locked codes (``DPProblem.mode_prev_classes``) reuse their group's evaluations, and
  each successor is located on the grid once for all the classes that reach it; a class
  adds only its blends (a locked engine-off class: one control).
* What the controls of a state share is computed once per state (each mode's power flows
  up to sigma), what the states of a stage share once per stage (the road load, mode 3's
  engine operating point per temperature), what the grid shares once per solve (rotor and
  temperature terms).
* No reference counting in the kernel or the model (``_nrt=False``, mhems.model.jit).
* Interpolation weights snap to 0/1 within 1e-12 of a grid point, so an exact landing on a
  grid point never mixes in a neighbour (which could be +inf).

The kernel (``_sweep``) does the work of the solver version 3.0.0 kernel
(``kernel_ref.backward_ref``, kept for the equality tests and ``make bench``) in another
arrangement with the same bits: the sigma row of mode 2 as one vectorised loop
(``plant.step_controls_soa``), branch-free interpolation at unsigned flat offsets, and a
locked class reusing its free class's cost where their successor rows agree.
``run_backward(..., kernel="ref")`` runs the old one.

docs/DP.md has the figures.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import numba
import numpy as np
from numba import get_thread_id, njit, prange

from mhems.model.interp import SNAP, blend, locate, quantise_into
from mhems.model.jit import register_dependent
from mhems.model.plant import control_table, grid_terms, kernel_args, stage_terms, step_controls_soa
from mhems_offline.dp.kernel_ref import backward_ref
from mhems_offline.dp.memory import check_memory
from mhems_offline.errors import SolverError
from mhems_offline.dp.problem import NO_CONTROL, DPProblem
from mhems_offline.dp.result import DPResult

register_dependent(__file__)  # the kernel inlines the model: recompile it when the model changes

#: Bumped whenever a change to the solver can change its results (part of cache keys).
SOLVER_VERSION = "3.0.0"  # 3: phi_pre codes with dwell locks, one cost-to-go row per class

#: Kernel flags (``what`` of ``_sweep`` and ``backward_ref``): the full recursion, or model evaluation only
#: (no interpolation, no argmin bookkeeping; for the time breakdown of the benchmark).
FULL, MODEL_ONLY = 0, 1

@njit(parallel=True, cache=True, _nrt=False)
def _sweep(k_lo, k_hi, v_arr, a_arr, E, e_uni, de, T, t_uni, dtk, e0, w_p0, spin, mu_e, mu_t, p_a,
           ev_rep, ev_lo, ev_hi, succ, ctl_ptr, ctl_j, counts, c_mode, c_sig, has_mode, P, tq_w, tq_t, map_w,
           map_t, map_f,
           pen, J, full, U, Q, q_off, q_scale, dead, op, outs, locs, fr, dead_s, j2_lo, j2_hi, Jflat, what):
    """Stages k_hi-1 down to k_lo: fill J[k], U[k], dead[k] from J[k+1], and the quantised
    J_k into Q[k-1] (the cost-to-go the lookahead of step k-1 reads).

    The arguments up to ``op`` are those of ``kernel_ref.backward_ref`` (its docstring has
    them); the results are the same bits (tests/offline/dp/test_kernel.py). What differs:

    * the model comes from ``plant.step_controls_soa``, in structure-of-arrays form, with the
      sigma row ``j2_lo .. j2_hi - 1`` (mode 2) in one loop that vectorises;
    * on uniform axes ``locate`` and ``blend`` are branch-free (``locate_uniform``,
      ``blend_flat``) and read ``Jflat`` (``J`` reshaped to (stages, n_E * n_class * n_theta),
      the same memory) at unsigned flat offsets: no wrap-around select per index;
    * a locked class whose successor row for control j is the free class's reuses its cost
      (the same blend of the same row: the same number) instead of blending again.

    ``outs`` (threads, groups, 3, >= controls), ``locs`` (threads, 4, >= controls) uint64 and
    ``fr`` (threads, 3, >= controls) are per-thread scratch (``_work``).
    """
    nE = E.shape[0]
    nT = T.shape[0]
    nC = c_mode.shape[0]
    nV = ev_rep.shape[0]
    nS = nE * nT
    uni = e_uni and t_uni
    e_a0 = E[0]
    e_an = E[nE - 1]
    t_a0 = T[0]
    t_an = T[nT - 1]
    nK = J.shape[2]
    s_e = np.uint64(nK * nT)  # J[i, c, t] is Jflat[i * s_e + c * s_k + t]
    s_k = np.uint64(nT)
    for k in range(k_hi - 1, k_lo - 1, -1):
        v = v_arr[k]
        a = a_arr[k]
        p_w, w_out, p_out = stage_terms(v, a, mu_t, P, tq_w, tq_t, map_w, map_t, map_f, op)
        Jn = J[k + 1] if full else J[(k + 1) & 1]
        Jf = Jflat[k + 1] if full else Jflat[(k + 1) & 1]
        Jk = J[k] if full else J[k & 1]
        Uk = U[k]
        for si in prange(nS):
            ie = si // nT
            it = si - ie * nT
            tid = get_thread_id()
            out = outs[tid]
            L = locs[tid]
            F = fr[tid]
            step_controls_soa(out, e0[ie], T[it], mu_e[it], mu_t[it], p_a[it], w_p0[ie], spin[ie], v, a, p_w,
                              w_out, p_out, op[it], ev_rep, c_mode, c_sig, has_mode, j2_lo, j2_hi, P, tq_w, tq_t,
                              map_w, map_t, map_f, pen)
            nd = 0
            for ev in range(nV):
                lo = ev_lo[ev]
                hi = ev_hi[ev]
                o = out[ev]
                oe = o[0]
                ot = o[1]
                og = o[2]
                cf = F[2]
                if what != 0:
                    for j in range(nC):
                        cf[j] = og[j]
                elif uni:
                    # unsigned indices and flat offsets into J_{k+1}: no wrap-around selects
                    s_lo = succ[lo]
                    f_e = F[0]
                    f_t = F[1]
                    b00 = L[0]
                    b01 = L[1]
                    b10 = L[2]
                    b11 = L[3]
                    for j in range(np.uint64(nC)):
                        g = og[j]
                        x = oe[j]
                        y = ot[j]
                        if g == math.inf:  # an infeasible control: a valid address, its cost stays +inf
                            x = e_a0
                            y = t_a0
                        i0, i1, fe = locate_uniform(x, e_a0, e_an, de, nE)
                        j0, j1, ft = locate_uniform(y, t_a0, t_an, dtk, nT)
                        a00 = np.uint64(i0) * s_e + np.uint64(j0)
                        a01 = np.uint64(i0) * s_e + np.uint64(j1)
                        a10 = np.uint64(i1) * s_e + np.uint64(j0)
                        a11 = np.uint64(i1) * s_e + np.uint64(j1)
                        b00[j] = a00
                        b01[j] = a01
                        b10[j] = a10
                        b11[j] = a11
                        f_e[j] = fe
                        f_t[j] = ft
                        r = np.uint64(s_lo[j]) * s_k
                        cf[j] = g + blend_flat(Jf, a00 + r, a01 + r, a10 + r, a11 + r, fe, ft)
                else:
                    for j in range(nC):
                        g = og[j]
                        if g == math.inf:
                            cf[j] = g
                            continue
                        i0, i1, fe = locate(E, oe[j], e_uni, de)
                        j0, j1, ft = locate(T, ot[j], t_uni, dtk)
                        L[0, j] = np.uint64(i0) * s_e + np.uint64(j0)
                        L[1, j] = np.uint64(i0) * s_e + np.uint64(j1)
                        L[2, j] = np.uint64(i1) * s_e + np.uint64(j0)
                        L[3, j] = np.uint64(i1) * s_e + np.uint64(j1)
                        F[0, j] = fe
                        F[1, j] = ft
                        cf[j] = g + blend(Jn, succ[lo, j], i0, i1, fe, j0, j1, ft)
                best = math.inf
                bu = NO_CONTROL
                for j in range(nC):
                    cost = cf[j]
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
                    s_c = succ[c]
                    s_lo = succ[lo]
                    for q in range(ctl_ptr[c], ctl_ptr[c + 1]):
                        j = ctl_j[q]
                        sc = s_c[j]
                        if sc == s_lo[j] or what != 0:
                            cost = cf[j]  # the same successor row as the free class: the same cost
                        else:
                            g = og[j]
                            if g == math.inf:
                                continue
                            r = np.uint64(sc) * s_k
                            cost = g + blend_flat(Jf, L[0, j] + r, L[1, j] + r, L[2, j] + r, L[3, j] + r, F[0, j],
                                                  F[1, j])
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


@njit(inline="always", cache=True, _nrt=False)
def locate_uniform(x, a0, an, step, n):
    """``interp.locate`` on a uniform axis (a0, step, n points, an its last), branch-free."""
    if not (x >= a0):
        x = a0
    if not (x <= an):
        x = an
    r = (x - a0) / step
    lo = min(int(r), n - 2)
    f = r - lo
    i0 = lo
    i1 = lo + 1
    if f < SNAP:
        i1 = lo
        f = 0.0
    if f > 1.0 - SNAP:
        i0 = lo + 1
        i1 = lo + 1
        f = 0.0
    if x <= a0:
        i0 = 0
        i1 = 0
        f = 0.0
    if x >= an:
        i0 = n - 1
        i1 = n - 1
        f = 0.0
    return i0, i1, f


@njit(inline="always", cache=True, _nrt=False)
def blend_flat(Jf, a00, a01, a10, a11, fe, ft):
    """``interp.blend`` of the flat ``Jf`` at the offsets of its four corners, without its
    branches and with the same bits: where ``locate`` snapped a weight to 0 the corner
    repeats a neighbour, so ``1 * x + 0 * x`` is x, and the NaN of ``0 * inf`` is an
    infinite corner of positive weight: +inf, as ``blend`` gives."""
    v = (1.0 - fe) * ((1.0 - ft) * Jf[a00] + ft * Jf[a01]) + fe * ((1.0 - ft) * Jf[a10] + ft * Jf[a11])
    return v if v == v else math.inf


@njit(cache=True, _nrt=False)
def _quantise(Jk, Qr, q_off, q_scale, r):
    """J_k (float64, one row per phi_pre class) -> Qr (uint16, the same rows), its offset and
    scale into row ``r`` of ``q_off``/``q_scale`` (``mhems.model.interp.quantise_into``)."""
    lo, scale = quantise_into(Jk, Qr)
    q_off[r] = lo
    q_scale[r] = scale



def _uniform_step(axis: np.ndarray) -> tuple[bool, float]:
    if axis.size < 2:
        return True, 1.0
    d = np.diff(axis)
    return bool(np.allclose(d, d[0], rtol=1e-12, atol=0.0)), float(d[0])


def _writable(x: np.ndarray) -> np.ndarray:
    """A C-contiguous float64 copy of ``x`` that may be written (``kernel_inputs``)."""
    return np.array(x, dtype=np.float64, order="C", copy=True)


def kernel_inputs(problem: DPProblem) -> dict:
    """Arrays of the problem in the form the kernels (``_sweep``, ``backward_ref``) take them.

    The cycle's and the grid's arrays are passed as fresh writable copies: numba compiles one
    version of a kernel per argument type, and a read-only array (a cached cycle's, an axis
    of the problem) is another type than a writable one. Passed as they come, the callers
    needed 8 compiled versions of the sweep (4 of the reference kernel), about a minute each
    on a fresh clone; now one."""
    E = _writable(problem.energy_axis_j)
    T = _writable(problem.temp_axis_c)
    e_uni, de = _uniform_step(E)
    t_uni, dtk = _uniform_step(T)
    ka = problem._classes.kernel_arrays()
    kargs = kernel_args(problem.plant)  # float64, contiguous, shapes checked (layout.pack)
    rotor, temp = grid_terms(E, T, kargs)
    c_mode, c_sig, has_mode = control_table(problem.controls, problem.hybrid)  # valid by construction (DPProblem)
    return dict(
        v=_writable(problem.cycle.step_speed_m_s),
        a=_writable(problem.cycle.step_accel_m_s2),
        E=E, e_uni=e_uni, de=de, T=T, t_uni=t_uni, dtk=dtk, **ka, c_mode=c_mode, c_sig=c_sig, has_mode=has_mode,
        kargs=kargs, rotor=rotor, temp=temp,
    )


def run_backward(problem: DPProblem, *, what: int = FULL, block: int = 64, keep_cost_to_go: bool = False,
                 progress: Callable[[int, int], None] | None = None, kernel: str = "fast") -> dict:
    """Backward sweep.

    Parameters
    ----------
    keep_cost_to_go
        Keep J of every stage in float64 (``J`` of shape (n+1, nE, n_class, nT)); else only
        J_0 and the quantised history ``Q`` (a solve of a long cycle then fits in memory).
    kernel
        "fast" (``_sweep``, the default) or "ref" (``kernel_ref.backward_ref``, the kernel
        of solver version 3.0.0, for the equality tests and the side-by-side benchmark).

    Returns
    -------
    dict
        ``J0`` (float64 J of stage 0), ``J`` (every stage, or None), ``U``, ``Q``, ``q_off``,
        ``q_scale``, ``dead``, ``solve_s``, ``compile_s`` (kernel compile or cache load, not
        in ``solve_s``), ``evaluations`` ((state, control) pairs evaluated), ``memory_bytes``
        (the estimate checked before the solve).

    Raises
    ------
    SolverError
        If ``kernel`` is neither "fast" nor "ref".
    """
    if kernel not in KERNELS:
        raise SolverError(f"kernel {kernel!r}: not one of {', '.join(KERNELS)}")
    need = check_memory(problem, keep_cost_to_go=keep_cost_to_go)
    ki = kernel_inputs(problem)
    n = problem.n_steps
    nE, nT = ki["E"].size, ki["T"].size
    ncls = ki["succ"].shape[0]
    J = np.full(((n + 1) if keep_cost_to_go else 2, nE, ncls, nT), np.inf)
    J[n if keep_cost_to_go else n & 1] = 0.0
    U = np.full((n, nE, ncls, nT), NO_CONTROL, dtype=np.uint8)
    Q = np.empty((n, nE, ncls, nT), dtype=np.uint16)
    q_off = np.zeros(n)
    q_scale = np.ones(n)
    Q[n - 1] = 0  # J_n = 0 (no final-state cost)
    dead = np.zeros(n, dtype=np.int64)
    kw = kernel_arguments(ki, ki["v"], ki["a"], J=J, full=keep_cost_to_go, U=U, Q=Q, q_off=q_off,
                          q_scale=q_scale, dead=dead, kernel=kernel, what=what)
    fn = backward_ref if kernel == "ref" else _sweep
    # an empty sweep compiles the kernel (or loads it from numba's cache) outside the timing
    tc = time.perf_counter()
    fn(n, n, **kw)
    compile_s = time.perf_counter() - tc
    t0 = time.perf_counter()
    k_hi = n
    if progress is not None:
        progress(0, n)
    while k_hi > 0:
        k_lo = max(0, k_hi - block)
        fn(k_lo, k_hi, **kw)
        k_hi = k_lo
        if progress is not None:
            progress(n - k_hi, n)
    elapsed = time.perf_counter() - t0
    J0 = J[0].copy() if not keep_cost_to_go else J[0]
    return {"J0": J0, "J": J if keep_cost_to_go else None, "U": U, "Q": Q, "q_off": q_off, "q_scale": q_scale,
            "dead": dead, "solve_s": elapsed, "compile_s": compile_s,
            "evaluations": n * problem.evaluations_per_stage,
            "model_evaluations": n * problem.model_evaluations_per_stage, "memory_bytes": need}


#: The kernels ``run_backward`` can run.
KERNELS = ("fast", "ref")


def _work_ref(ki: dict) -> dict:
    """Scratch arrays of ``kernel_ref.backward_ref``."""
    n_buf = numba.config.NUMBA_NUM_THREADS  # get_thread_id() < NUMBA_NUM_THREADS, whatever set_num_threads says
    # one scratch buffer per thread, 16 rows (384 bytes) longer than needed so that no
    # cache line holds the rows of two threads (false sharing)
    rows = ki["ev_rep"].size * ki["c_mode"].size + 16
    return dict(bufs=np.empty((n_buf, rows, 3)), locs_i=np.zeros((n_buf, rows, 4), dtype=np.int64),
                locs_f=np.zeros((n_buf, rows, 2)))


def _work(ki: dict) -> dict:
    """Scratch arrays of ``_sweep``, and its sigma row (``j2_lo, j2_hi``: the mode-2 controls,
    when they are one run; else none and every control takes ``step_controls``' path)."""
    n_buf = numba.config.NUMBA_NUM_THREADS
    nC = ki["c_mode"].size
    width = nC + 16  # 128 bytes of slack between two threads' rows (no false sharing)
    two = np.flatnonzero(ki["c_mode"] == 2)
    j2_lo, j2_hi = (int(two[0]), int(two[-1]) + 1) if two.size else (0, 0)
    if two.size and two.size != j2_hi - j2_lo:  # not one run of controls: no sigma row
        j2_lo = j2_hi = 0
    return dict(outs=np.zeros((n_buf, ki["ev_rep"].size, 3, width)), locs=np.zeros((n_buf, 4, width), dtype=np.uint64),
                fr=np.zeros((n_buf, 3, width)), j2_lo=j2_lo, j2_hi=j2_hi)


def kernel_arguments(ki: dict, v_arr: np.ndarray, a_arr: np.ndarray, *, J: np.ndarray, full: bool,
                     U: np.ndarray, Q: np.ndarray, q_off: np.ndarray, q_scale: np.ndarray, dead: np.ndarray,
                     kernel: str = "fast", what: int = FULL) -> dict:
    """The keyword arguments of ``kernel`` ("fast": ``_sweep``, "ref": ``backward_ref``) over the
    arrays of :func:`kernel_inputs` ``ki``, for the stage demands ``v_arr``, ``a_arr`` [m/s,
    m/s2] and the output arrays (``J``: every stage when ``full``, else a ring of two stages;
    ``U``, ``Q``, ``q_off``, ``q_scale``, ``dead``: one entry per stage). By name: the kernels'
    46 arguments cannot be passed out of order (numba binds keywords once per call). Shared by
    :func:`run_backward` and the SDP's stage backup (``mhems_offline.causal.sdp.StageKernel``)."""
    e0, w_p0, spin = ki["rotor"]
    mu_e, mu_t, p_a = ki["temp"]
    P, tq_w, tq_t, map_w, map_t, map_f, pen = ki["kargs"]
    kw = dict(v_arr=v_arr, a_arr=a_arr, E=ki["E"], e_uni=ki["e_uni"], de=ki["de"], T=ki["T"],
              t_uni=ki["t_uni"], dtk=ki["dtk"], e0=e0, w_p0=w_p0, spin=spin, mu_e=mu_e, mu_t=mu_t, p_a=p_a,
              ev_rep=ki["ev_rep"], ev_lo=ki["ev_lo"], ev_hi=ki["ev_hi"], succ=ki["succ"], ctl_ptr=ki["ctl_ptr"],
              ctl_j=ki["ctl_j"], counts=ki["counts"], c_mode=ki["c_mode"], c_sig=ki["c_sig"],
              has_mode=ki["has_mode"], P=P, tq_w=tq_w, tq_t=tq_t, map_w=map_w, map_t=map_t, map_f=map_f, pen=pen,
              J=J, full=full, U=U, Q=Q, q_off=q_off, q_scale=q_scale, dead=dead,
              op=np.zeros((ki["T"].size, 5)), dead_s=np.zeros(ki["E"].size * ki["T"].size, dtype=np.int64),
              what=what)
    kw.update(_work_ref(ki) if kernel == "ref" else _work(ki))
    if kernel != "ref":
        kw["Jflat"] = J.reshape(J.shape[0], -1)  # a view: the kernel reads J_{k+1} at flat offsets
    return kw


def solve(problem: DPProblem, *, progress: Callable[[int, int], None] | None = None,
          simulate_forward: bool = True, lookup: str = "lookahead",
          keep_cost_to_go: bool = False, kernel: str = "fast") -> "DPResult":
    """Solve the DP of ``problem`` backward over its cycle, then simulate its policy forward.

    Parameters
    ----------
    problem : DPProblem
        Cycle, setting, plant parameters, grids, with or without theta.
    progress : callable, optional
        ``progress(stages_done, stages_total)``, called after each block of stages.
    simulate_forward : bool
        Run the policy on the setting's plant from x(0) (``DPResult.trajectory``).
    lookup : str
        How the forward simulation chooses controls: "lookahead" (the feasible control of
        least stage cost + J_{k+1} at the actual state) or "nearest" (the control map).
    keep_cost_to_go : bool
        Keep J of every stage in float64 (``DPResult.cost_to_go``; 8 bytes per state and
        stage): for tests and small problems.
    kernel : str
        "fast" (the default) or "ref" (the kernel of solver version 3.0.0, ``kernel_ref``):
        the same results (tests/offline/dp/test_kernel.py), for the side-by-side checks.

    Returns
    -------
    DPResult
        ``success`` is False (with the reason in ``message``) when J_0(x0) is +inf.

    Raises
    ------
    SolverError
        If the cycle has no steps.
    ProblemError
        If the solve would not fit in memory (``check_memory``), before anything is allocated.
    """
    if problem.n_steps < 1:
        raise SolverError(f"cycle {problem.cycle.name!r} has no steps")
    out = run_backward(problem, progress=progress, keep_cost_to_go=keep_cost_to_go, kernel=kernel)
    return DPResult.from_solution(problem, out, solver_version=SOLVER_VERSION,
                                  simulate_forward=simulate_forward, lookup=lookup)
