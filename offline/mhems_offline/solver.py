"""Deterministic DP, backward over the cycle, on the plant kernel ``mhems.model.plant.step_one``.

Recursion (paper eq. 6, no final-state constraint, J_N = 0):

    J_k(x) = min_u [ g(x, u, w_k) + J_{k+1}(f(x, u, w_k)) ],   x = (E_r, phi_pre, theta_p)

with g = fuel of the step plus any mode-switch penalty [g]. J_{k+1} is interpolated
linearly in E_r and theta_p (bilinear; exact in phi_pre, since phi_pre(k+1) = phi(k)); an
infeasible control costs +inf; a state where no control gives a finite cost gets +inf and is
counted per stage (``DPResult.dead_states_per_stage``).

The whole backward sweep runs in one compiled function (``parallel=True``: the states of a
stage are shared out over the cores with ``prange``); Python only sees blocks of stages
(for the progress bar). The physics is ``step_one`` itself, called per (state, control):
there is no second copy of the model here.

Work saved:
* phi_pre values that behave identically (``DPProblem.mode_prev_classes``: with the default
  switch-penalty table, phi_pre = 2 and 3 give the same step; only leaving mode 1 costs an
  engine start) are evaluated once: 2 evaluations per (E_r, theta, u) instead of 3.
* Stages with the same (v, a) share their transitions: a bounded memo stores them the first
  time (``memo_slots``; NEDC: 179 distinct (v, a) in 1180 stages).
* ``step_one`` gets the parameter arrays as views without a reference count (``_f64_ptr``):
  numba's atomic reference counting around the kernel's inner calls otherwise dominates.
* Interpolation weights snap to 0/1 within 1e-12 of a grid point, so an exact landing on a
  grid point never mixes in a neighbour (which could be +inf).

None of these changes a result (tests/offline/test_bruteforce.py). docs/DP.md has the
figures.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np
from numba import carray, njit, prange
from numba.core import types as nbtypes
from numba.extending import intrinsic

from mhems.model.layout import NSIG
from mhems.model.plant import kernel_args, step_one
from mhems_offline.errors import SolverError
from mhems_offline.problem import NO_CONTROL, DPProblem

#: Bumped whenever a change to the solver can change its results (part of cache keys).
SOLVER_VERSION = "1.0.0"

#: Kernel flags (``_backward``'s ``what``): the full recursion, or model evaluation only
#: (no interpolation, no argmin bookkeeping; for the time breakdown of the benchmark).
FULL, MODEL_ONLY = 0, 1

_SNAP = 1e-12


@intrinsic
def _f64_ptr(typingctx, addr):
    """An integer address as a float64 pointer (for ``carray`` views without a refcount)."""
    sig = nbtypes.CPointer(nbtypes.float64)(addr)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(nbtypes.CPointer(nbtypes.float64)))

    return sig, codegen


@njit(cache=True, inline="always")
def _locate(axis, x, uniform, step):
    """(lo, hi, frac) of ``x`` on ``axis`` for linear interpolation, clamped to the ends."""
    n = axis.shape[0]
    if n == 1 or x <= axis[0]:
        return 0, 0, 0.0
    if x >= axis[n - 1]:
        return n - 1, n - 1, 0.0
    if uniform:
        # division, not multiplication by 1/step: an exact grid value gives an exact index
        r = (x - axis[0]) / step
        lo = int(r)
        if lo > n - 2:
            lo = n - 2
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


@njit(parallel=True, cache=True)
def _backward(k_lo, k_hi, v_arr, a_arr, E, e_uni, de, T, t_uni, dtk,
              cls_rep, cls_of_pre, c_phi, c_sig, c_idx, J, U, dead, scratch, raw,
              slot_of_k, memo, filled, what):
    """Stages k_hi-1 down to k_lo: fill J[k], U[k], dead[k] from J[k+1].

    J : (n+1, nE, 3, nT) float64, U : (n, nE, 3, nT) uint8; the phi_pre axis is indexed
    by phi_pre - 1 (rows of phi_pre values that are not states stay +inf / NO_CONTROL).

    ``raw`` holds the addresses and sizes of the packed parameter arrays (``_raw_params``):
    ``step_one`` gets views of them without a reference count, because the atomic
    increments and decrements numba emits around its inner calls cost more than the
    physics on this machine and make the cores fight over one cache line.

    Transition memo: stages with the same (v, a) have the same transitions (``step_one`` is
    a pure function of its inputs), so for the stages with ``slot_of_k[k] >= 0`` the
    (E_r', theta', cost) of every (state, phi_pre class, control) is stored in
    ``memo[slot]`` the first time and read back the next times (+inf cost = infeasible).
    """
    nE = E.shape[0]
    nT = T.shape[0]
    nC = c_phi.shape[0]
    nK = cls_rep.shape[0]
    nS = nE * nT
    P = carray(_f64_ptr(raw[0]), (raw[1],))
    tq_w = carray(_f64_ptr(raw[2]), (raw[3],))
    tq_t = carray(_f64_ptr(raw[4]), (raw[3],))
    map_w = carray(_f64_ptr(raw[5]), (raw[6],))
    map_t = carray(_f64_ptr(raw[7]), (raw[8],))
    map_f = carray(_f64_ptr(raw[9]), (raw[6], raw[8]))
    pen = carray(_f64_ptr(raw[10]), (3, 3))
    S = carray(_f64_ptr(scratch), (nS, NSIG))
    counts = np.zeros(nK, dtype=np.int64)
    for p in range(3):
        if cls_of_pre[p] >= 0:
            counts[cls_of_pre[p]] += 1
    dead_s = np.zeros(nS, dtype=np.int64)
    for k in range(k_hi - 1, k_lo - 1, -1):
        v = v_arr[k]
        a = a_arr[k]
        Jn = J[k + 1]
        Jk = J[k]
        Uk = U[k]
        slot = slot_of_k[k]
        use = slot >= 0 and filled[slot] != 0  # read the memo
        keep = slot >= 0 and filled[slot] == 0  # evaluate and write the memo
        ms = max(slot, 0)
        for si in prange(nS):
            s = S[si]
            ie = si // nT
            it = si - ie * nT
            e = E[ie]
            th = T[it]
            nd = 0
            for c in range(nK):
                best = math.inf
                bu = NO_CONTROL
                for j in range(nC):
                    if use:
                        e1 = memo[ms, si, c, j, 0]
                        t1 = memo[ms, si, c, j, 1]
                        g = memo[ms, si, c, j, 2]
                        bad = g == math.inf
                    else:
                        e1, t1, g, bad = step_one(e, cls_rep[c], th, c_phi[j], c_sig[j], v, a,
                                                  P, tq_w, tq_t, map_w, map_t, map_f, pen, s)
                        if keep:
                            memo[ms, si, c, j, 0] = e1
                            memo[ms, si, c, j, 1] = t1
                            memo[ms, si, c, j, 2] = math.inf if bad else g
                    if bad:
                        continue
                    if what == 0:
                        cost = g + _interp(Jn, c_idx[j], e1, t1, E, e_uni, de, T, t_uni, dtk)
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
        dead[k] = dead_s.sum()
        if keep:
            filled[slot] = 1


def memo_slots(problem: DPProblem, memo_mb: float) -> tuple[np.ndarray, int, int]:
    """Stage -> memo slot (-1: none) for the (v, a) that repeat, most frequent first.

    Returns (slot_of_k, n_slots, model evaluations saved). ``memo_mb`` bounds the memo.
    """
    v = problem.cycle.step_speed_m_s
    a = problem.cycle.step_accel_m_s2
    n = v.size
    slot_of_k = np.full(n, -1, dtype=np.int64)
    per_slot = problem.evaluations_per_stage * 3 * 8
    cap = int(memo_mb * 2**20 // per_slot) if per_slot else 0
    if cap <= 0 or n < 2:
        return slot_of_k, 0, 0
    # exact equality of the inputs: identical inputs give identical outputs
    _, inv, cnt = np.unique(np.stack([v, a], axis=1), axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    rep = [int(u) for u in np.argsort(-cnt, kind="stable") if cnt[u] > 1][:cap]
    saved = 0
    for i, u in enumerate(rep):
        slot_of_k[inv == u] = i
        saved += int(cnt[u]) - 1
    return slot_of_k, len(rep), saved


def _raw_params(kargs: tuple) -> tuple[np.ndarray, tuple]:
    """(int64 array of addresses and sizes, the contiguous arrays to keep alive)."""
    P, tq_w, tq_t, map_w, map_t, map_f, pen = (np.ascontiguousarray(x, dtype=np.float64) for x in kargs)
    if tq_t.shape != tq_w.shape or map_f.shape != (map_w.size, map_t.size) or pen.shape != (3, 3):
        raise SolverError("packed parameter arrays have inconsistent shapes")
    raw = np.array([P.ctypes.data, P.size, tq_w.ctypes.data, tq_w.size, tq_t.ctypes.data,
                    map_w.ctypes.data, map_w.size, map_t.ctypes.data, map_t.size, map_f.ctypes.data,
                    pen.ctypes.data], dtype=np.int64)
    return raw, (P, tq_w, tq_t, map_w, map_t, map_f, pen)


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
    cls_rep = np.array([float(c[0]) for c in classes])
    cls_of_pre = np.full(3, -1, dtype=np.int64)
    for i, c in enumerate(classes):
        for p in c:
            cls_of_pre[p - 1] = i
    ctrl = problem.controls
    return dict(
        v=np.ascontiguousarray(problem.cycle.step_speed_m_s, dtype=np.float64),
        a=np.ascontiguousarray(problem.cycle.step_accel_m_s2, dtype=np.float64),
        E=E, e_uni=e_uni, de=de, T=T, t_uni=t_uni, dtk=dtk, cls_rep=cls_rep, cls_of_pre=cls_of_pre,
        c_phi=np.array([float(m) for m, _ in ctrl]), c_sig=np.array([s for _, s in ctrl]),
        c_idx=np.array([m - 1 for m, _ in ctrl], dtype=np.int64),
        kargs=kernel_args(problem.plant),
    )


#: Default bound of the transition memo [MiB] (``solve(memo_mb=...)``).
DEFAULT_MEMO_MB = 1024.0


def run_backward(problem: DPProblem, *, what: int = FULL, block: int = 64, memo_mb: float = DEFAULT_MEMO_MB,
                 progress: Callable[[int, int], None] | None = None) -> dict:
    """Backward sweep.

    Returns
    -------
    dict
        ``J``, ``U``, ``dead``, ``solve_s``, ``compile_s`` (kernel compile or cache load,
        not in ``solve_s``), ``memo_slots``, ``evaluations`` (model calls actually made).
    """
    ki = kernel_inputs(problem)
    n = problem.n_steps
    nE, nT = ki["E"].size, ki["T"].size
    J = np.full((n + 1, nE, 3, nT), np.inf)
    J[n] = 0.0
    U = np.full((n, nE, 3, nT), NO_CONTROL, dtype=np.uint8)
    dead = np.zeros(n, dtype=np.int64)
    raw, keep = _raw_params(ki["kargs"])
    scratch = np.empty((nE * nT, NSIG))
    slot_of_k, n_slots, saved = memo_slots(problem, memo_mb)
    nK, nC = ki["cls_rep"].size, ki["c_phi"].size
    memo = np.empty((max(n_slots, 1), nE * nT if n_slots else 1, nK, nC, 3))
    filled = np.zeros(max(n_slots, 1), dtype=np.uint8)
    args = (ki["v"], ki["a"], ki["E"], ki["e_uni"], ki["de"], ki["T"], ki["t_uni"], ki["dtk"], ki["cls_rep"],
            ki["cls_of_pre"], ki["c_phi"], ki["c_sig"], ki["c_idx"], J, U, dead, scratch.ctypes.data, raw,
            slot_of_k, memo, filled, what)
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
    del keep, scratch  # alive until here: the kernel reads them through raw addresses
    return {"J": J, "U": U, "dead": dead, "solve_s": elapsed, "compile_s": compile_s, "memo_slots": n_slots,
            "memo_bytes": memo.nbytes if n_slots else 0,
            "evaluations": (n - saved) * problem.evaluations_per_stage}


def interpolate_cost_to_go(problem: DPProblem, J0: np.ndarray, x) -> float:
    """J_0 at the state x = (E_r, phi_pre, theta_p) (bilinear in E_r and theta, exact phi_pre)."""
    ki = kernel_inputs(problem)
    theta = float(x[2]) if problem.with_theta else float(ki["T"][0])
    return float(_interp(J0, int(x[1]) - 1, float(x[0]), theta, ki["E"], ki["e_uni"], ki["de"],
                         ki["T"], ki["t_uni"], ki["dtk"]))


def solve(problem: DPProblem, *, progress: Callable[[int, int], None] | None = None,
          simulate_forward: bool = True, memo_mb: float = DEFAULT_MEMO_MB) -> "DPResult":
    """Solve the DP of ``problem`` backward over its cycle, then simulate its policy forward.

    Parameters
    ----------
    problem : DPProblem
        Cycle, setting, plant parameters, grids, with or without theta.
    progress : callable, optional
        ``progress(stages_done, stages_total)``, called after each block of stages.
    simulate_forward : bool
        Run the policy on the setting's plant from x(0) (``DPResult.trajectory``).
    memo_mb : float
        Memory bound of the transition memo for repeated (v, a) [MiB]; 0 disables it.
        The memo changes the run time only, never a result.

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
    out = run_backward(problem, progress=progress, memo_mb=memo_mb)
    return DPResult.from_solution(problem, out["J"], out["U"], out["dead"], out["solve_s"],
                                  simulate_forward=simulate_forward,
                                  stats={k: out[k] for k in ("compile_s", "memo_slots", "memo_bytes", "evaluations")})
