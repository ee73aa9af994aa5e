"""Stochastic DP: a time-invariant EMS policy over a Markov chain of the driving.

The deterministic DP (``mhems_offline.dp.solver``) knows the whole cycle; a causal EMS knows
only the present demand. Here the driving is a Markov chain over bins of the step demand
(v, a), estimated from training cycles (``estimate_chain``), and the value iteration

    J_i(x) = min_u [ g(x, u, v_i, a_i) + gamma * sum_j P_ij J_j(f(x, u, v_i, a_i)) ]

gives a stationary cost-to-go J_i(x) per bin i over the DP's state x = (E_r, phi_pre
code, theta_p) (or (E_r, phi_pre) on the warm model, ``with_theta=False``).

**No second copy of the physics.** One backup of bin i is ONE ordinary stage of the
deterministic DP with the stage inputs (v_i, a_i) and J_next = gamma * Jexp_i,
Jexp_i = sum_j P_ij J_j: the solver's own compiled stage kernel (``kernel_ref.backward_ref``,
which calls ``plant.step_controls``, bit-identical to ``step_one``) runs it.

**Discounted, not shortest-path.** A drive has no natural end state the EMS can see, and a
terminal condition on E_r would need a value of rotor energy that is itself what we want
the DP to find. A discount gamma (default 0.995: a horizon of ~200 s, a few stops of the
cycle, longer than the time a 150 kJ buffer takes to cycle) makes the Bellman operator a
contraction, so value iteration converges from J = 0 whatever the chain; we stop when the
span of the change J_new - J_old is below ``tol_g`` (the policy depends on differences of
J only), or when the greedy control map has not changed at any state for
``stable_iter`` iterations (policy convergence: measured on the paper's cycles the span
shrinks only at about the rate gamma, 0.5 %/iteration, while the control map settles in
a few hundred iterations; the result says which criterion stopped it).

**Infeasibility is kept as +inf.** Jexp_i(x') is +inf when any bin j the chain can reach
from i makes x' a dead end (e.g. an engine stop under the minimum engine-off time with a
rotor that cannot carry a launch). So the policy refuses such stops wherever the training
data says the demand can turn against it: the causal counterpart of the deterministic
lookahead's ``off_lock_holds``, which follows the known cycle.

Runtime: ``mhems.strategies.sdp`` (the bin of the current (v, a), then the one-step
lookahead ``best_control`` on gamma * Jexp of that bin).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from mhems.cycles import Cycle
from mhems.params import PlantParams
from mhems.settings import Setting
from mhems.model.interp import Q_INF
from mhems.strategies.causal import CRUISE_ACCEL_M_S2
from mhems_offline.errors import ProblemError, SolverError
from mhems_offline.dp.problem import NO_CONTROL, DPGrids, DPProblem

#: Default cell edges of the step-mean speed [m/s] (the first cell is standstill).
SPEED_EDGES_M_S = (0.05, 1.5, 3.5, 6.0, 8.5, 11.0, 13.5, 16.0, 19.0, 22.0, 25.0, 28.0, 32.0)
#: Default cell edges of the step acceleration [m/s2]; the cruise cell is the stop guard's
#: cruise band (``mhems.strategies.causal.CRUISE_ACCEL_M_S2``).
ACCEL_EDGES_M_S2 = (-1.2, -0.8, -0.5, -0.25, -CRUISE_ACCEL_M_S2, CRUISE_ACCEL_M_S2, 0.25, 0.5, 0.8, 1.2)
#: Scales that make speed and acceleration comparable when an unseen cell borrows the nearest
#: occupied bin [m/s, m/s2].
_NEAR_SCALE = (5.0, 0.5)


@dataclass(frozen=True, eq=False)
class MarkovChain:
    """A Markov chain of the driving over (v, a) bins.

    Attributes
    ----------
    speed_edges_m_s, accel_edges_m_s2 : ndarray
        Cell edges: cell (iv, ia) with ``iv = searchsorted(speed_edges, v, "right")``.
    cell_bin : ndarray of int64
        (n_v, n_a): the bin of each cell; a cell no training step fell in borrows the
        nearest occupied bin (the runtime meets demands the training never saw).
    bin_speed_m_s, bin_accel_m_s2 : ndarray
        The representative (mean) demand of each bin: the stage input of its backup.
    transition : ndarray
        (n_bins, n_bins) P_ij, rows sum to 1 (a bin only seen at a cycle's end: P_ii = 1).
    counts : ndarray of int64
        Training steps per bin.
    """

    speed_edges_m_s: np.ndarray
    accel_edges_m_s2: np.ndarray
    cell_bin: np.ndarray
    bin_speed_m_s: np.ndarray
    bin_accel_m_s2: np.ndarray
    transition: np.ndarray
    counts: np.ndarray

    @property
    def n_bins(self) -> int:
        return int(self.bin_speed_m_s.size)

    def bin_of(self, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        iv = np.searchsorted(self.speed_edges_m_s, v, "right")
        ia = np.searchsorted(self.accel_edges_m_s2, a, "right")
        return self.cell_bin[iv, ia]


def estimate_chain(cycles: Sequence[Cycle], speed_edges_m_s: Sequence[float] = SPEED_EDGES_M_S,
                   accel_edges_m_s2: Sequence[float] = ACCEL_EDGES_M_S2) -> MarkovChain:
    """Transition probabilities of the (v, a) bins over the steps of ``cycles`` (maximum
    likelihood: counts of consecutive steps within each cycle, normalised per row).

    Raises
    ------
    ProblemError
        No cycles, or edges that are not strictly increasing.
    """
    ve = np.asarray(speed_edges_m_s, dtype=np.float64)
    ae = np.asarray(accel_edges_m_s2, dtype=np.float64)
    if not cycles:
        raise ProblemError("estimate_chain: no training cycles")
    for name, e in (("speed edges", ve), ("acceleration edges", ae)):
        if e.ndim != 1 or e.size < 1 or np.any(np.diff(e) <= 0) or not np.all(np.isfinite(e)):
            raise ProblemError(f"estimate_chain: {name} must be finite and strictly increasing")
    nv, na = ve.size + 1, ae.size + 1
    seqs = []
    for c in cycles:
        iv = np.searchsorted(ve, c.step_speed_m_s, "right")
        ia = np.searchsorted(ae, c.step_accel_m_s2, "right")
        seqs.append((iv * na + ia, c.step_speed_m_s, c.step_accel_m_s2))
    cells = np.unique(np.concatenate([s[0] for s in seqs]))
    compact = np.full(nv * na, -1, dtype=np.int64)
    compact[cells] = np.arange(cells.size)
    nb = cells.size
    counts = np.zeros((nb, nb), dtype=np.int64)
    n_in = np.zeros(nb, dtype=np.int64)
    sv = np.zeros(nb)
    sa = np.zeros(nb)
    for cell, v, a in seqs:
        b = compact[cell]
        np.add.at(counts, (b[:-1], b[1:]), 1)
        np.add.at(n_in, b, 1)
        np.add.at(sv, b, v)
        np.add.at(sa, b, a)
    P = counts.astype(np.float64)
    rows = P.sum(axis=1)
    for i in np.flatnonzero(rows == 0):  # seen only as the last step of a cycle
        P[i, i] = 1.0
        rows[i] = 1.0
    P /= rows[:, None]
    rep_v, rep_a = sv / n_in, sa / n_in
    # every cell -> its bin, or the nearest occupied bin (by its centre, scaled)
    def centres(e: np.ndarray) -> np.ndarray:
        w = np.diff(e).mean() if e.size > 1 else 1.0
        pts = np.concatenate([[e[0] - 0.5 * w], 0.5 * (e[:-1] + e[1:]), [e[-1] + 0.5 * w]])
        return pts
    cv, ca = centres(ve), centres(ae)
    cell_bin = np.empty((nv, na), dtype=np.int64)
    for iv in range(nv):
        for ia in range(na):
            b = compact[iv * na + ia]
            if b < 0:
                d = ((rep_v - max(cv[iv], 0.0)) / _NEAR_SCALE[0]) ** 2 + ((rep_a - ca[ia]) / _NEAR_SCALE[1]) ** 2
                b = int(np.argmin(d))
            cell_bin[iv, ia] = b
    return MarkovChain(ve, ae, cell_bin, rep_v, rep_a, P, n_in)


def expectation(P: np.ndarray, J: np.ndarray, risk: float = 0.0) -> np.ndarray:
    """Jexp_i = sum_j P_ij J_j over the bin axis (axis 0).

    ``risk`` 0: +inf where any reachable J_j is +inf (almost-sure feasibility under the
    chain). ``risk`` > 0: +inf only where the probability of an infeasible successor exceeds
    ``risk``; below it, the expectation over the feasible successors (renormalised): a
    chance constraint, less conservative than the worst case the training data allows.
    """
    flat = J.reshape(J.shape[0], -1)
    bad = ~np.isfinite(flat)
    out = P @ np.where(bad, 0.0, flat)
    if bad.any():
        if risk > 0.0:
            mass = P @ bad.astype(np.float64)
            keep = mass <= risk
            out = np.where(keep, out / np.where(keep, 1.0 - mass, 1.0), np.inf)
        else:
            reach = (P > 0.0).astype(np.float64) @ bad.astype(np.float64)
            out[reach > 0.0] = np.inf
    return out.reshape(J.shape)


def quantise(J: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(q uint16, offset, scale) of one bin's cost-to-go, as the solver stores a stage
    (``solver._quantise``: offset + scale * q, 65535 = +inf)."""
    fin = np.isfinite(J)
    lo = float(J[fin].min()) if fin.any() else 0.0
    hi = float(J[fin].max()) if fin.any() else 0.0
    scale = (hi - lo) / (Q_INF - 1)
    if scale <= 0.0:
        scale = 1.0
    q = np.full(J.shape, Q_INF, dtype=np.uint16)
    q[fin] = np.minimum(np.floor((J[fin] - lo) / scale + 0.5), Q_INF - 1).astype(np.uint16)
    return q, lo, scale


@dataclass
class SDPResult:
    """Result of ``solve_sdp``.

    ``J`` (n_bins, n_E, n_class, n_theta) the stationary cost-to-go per bin; ``Jnext`` =
    gamma * Jexp, what the runtime lookahead reads; ``U`` the control map per bin; the
    problem (axes, classes, controls); iterations, seconds, the last span, converged.
    """

    problem: DPProblem
    chain: MarkovChain
    gamma: float
    J: np.ndarray
    Jnext: np.ndarray
    U: np.ndarray
    iterations: int
    solve_s: float
    compile_s: float
    span_g: float
    converged: bool
    dead_states: int
    history: list[float] = field(default_factory=list)
    converged_by: str | None = None

    @property
    def states(self) -> int:
        return int(self.problem.states_per_stage * self.chain.n_bins)


def chain_problem(chain: MarkovChain, setting: Setting, params: PlantParams, grids: DPGrids,
                  with_theta: bool) -> DPProblem:
    """A ``DPProblem`` whose 'cycle' has one stage per bin (its axes, classes and controls are
    those of the SDP; the stage inputs are replaced by the bins' representatives)."""
    n = chain.n_bins
    cyc = Cycle("markov-chain", "", np.arange(n + 1, dtype=np.float64), np.zeros(n + 1))
    return DPProblem(cyc, setting, params, grids, with_theta)


class StageKernel:
    """The deterministic DP's compiled stage backup (the solver's kernel, ``solver._sweep``,
    or with ``kernel="ref"`` the one of solver version 3.0.0, ``kernel_ref.backward_ref``: the
    same bits) over the grids of ``problem``, for ``n`` stage inputs set in place (``v``,
    ``a`` [m/s, m/s2]).

    ``backup(i, J_next)`` is one stage: J_i(x) = min_u g(x, u, v_i, a_i) + J_next(f(x, u));
    the control map of stage i lands in ``U[i]``. ``shape`` is (n_E, n_class, n_theta).
    """

    def __init__(self, problem: DPProblem, n: int, kernel: str = "fast"):
        import inspect

        from mhems_offline.dp import kernel_ref
        from mhems_offline.dp import solver as sv

        if kernel not in sv.KERNELS:
            raise SolverError(f"kernel {kernel!r}: not one of {', '.join(sv.KERNELS)}")
        self._backward = kernel_ref.backward_ref if kernel == "ref" else sv._sweep
        ki = sv.kernel_inputs(problem)
        nE, nT = ki["E"].size, ki["T"].size
        ncls = ki["succ"].shape[0]
        self.shape = (nE, ncls, nT)
        self.v = np.zeros(n)
        self.a = np.zeros(n)
        self.ring = np.zeros((2, nE, ncls, nT))
        self.U = np.full((n, nE, ncls, nT), NO_CONTROL, dtype=np.uint8)
        kw = sv.kernel_arguments(ki, self.v, self.a, J=self.ring, full=False, U=self.U,
                                 Q=np.empty((n, nE, ncls, nT), dtype=np.uint16), q_off=np.zeros(n),
                                 q_scale=np.ones(n), dead=np.zeros(n, dtype=np.int64), kernel=kernel)
        # positionally: value iteration calls one stage at a time, hundreds of thousands of
        # times, and numba binds keyword arguments on every call
        names = list(inspect.signature(self._backward.py_func).parameters)[2:]  # after k_lo, k_hi
        self._head = tuple(kw[name] for name in names)

    def load(self) -> None:
        """Compile the kernel, or load it from numba's cache (a backup of no stage)."""
        self._backward(0, 0, *self._head)

    def backup(self, i: int, J_next: np.ndarray) -> np.ndarray:
        """J_i from J_{i+1} = ``J_next`` (a view of the kernel's ring: copy to keep it)."""
        self.ring[(i + 1) & 1] = J_next
        self._backward(i, i + 1, *self._head)
        return self.ring[i & 1]


#: Bytes per (bin, state) that value iteration holds at its peak: J, J_new, the expectation
#: and the final J_next (float64 each), the control map and the previous one (uint8), the
#: kernel's quantised history (uint16), two finiteness masks (bool) and a difference (float64).
SDP_BYTES_PER_STATE = 4 * 8 + 2 + 2 + 2 + 8


def check_sdp_memory(problem: DPProblem, n_bins: int) -> int:
    """Bytes value iteration over ``n_bins`` bins of ``problem``'s grids needs; ProblemError,
    before anything is allocated, when that exceeds ``dp.memory.memory_limit_bytes`` (a grid
    step of 2 J and 0.001 K asked for 402 GiB and died in numpy)."""
    from mhems_offline.dp.memory import memory_limit_bytes

    need = n_bins * problem.states_per_stage * SDP_BYTES_PER_STATE + 64 * 2**20
    limit = memory_limit_bytes()
    if need > limit:
        raise ProblemError(
            f"SDP training: value iteration needs about {need / 2**30:.2f} GiB ({n_bins} bins x "
            f"{problem.states_per_stage} states) but {limit / 2**30:.2f} GiB is available: coarsen the "
            f"grids (energy_step_j, temp_step_k)")
    return need


def solve_sdp(chain: MarkovChain, setting: Setting, params: PlantParams, grids: DPGrids, *, with_theta: bool = True,
              gamma: float = 0.995, tol_g: float = 1e-3, max_iter: int = 3000, min_iter: int = 1,
              stable_iter: int = 0, risk: float = 0.0,
              progress: Callable[[int, float], None] | None = None) -> SDPResult:
    """Value iteration of the SDP (module docstring) with the solver's stage kernel.

    Parameters
    ----------
    gamma
        Discount per step (0 < gamma <= 1; 1 only with ``max_iter`` as the horizon).
    tol_g
        Stop when the span of J_new - J_old (finite entries) is below this [g] and the set of
        infeasible states no longer changes; ``tol_g=0`` runs ``max_iter`` iterations.
    stable_iter
        Also stop when the control map has not changed for this many iterations (0: never).
    risk
        Chance constraint of ``expectation`` (0: a dead end reachable at all is +inf).
    progress
        ``progress(iteration, span)`` after each iteration.

    Raises
    ------
    ProblemError
        A bad gamma or iteration count.
    """
    if not (0.0 < gamma <= 1.0):
        raise ProblemError(f"solve_sdp: gamma must be in (0, 1], got {gamma!r}")
    if max_iter < 1:
        raise ProblemError(f"solve_sdp: max_iter must be >= 1, got {max_iter!r}")
    problem = chain_problem(chain, setting, params, grids, with_theta)
    n = chain.n_bins
    check_sdp_memory(problem, n)
    kern = StageKernel(problem, n)
    kern.v[:] = chain.bin_speed_m_s
    kern.a[:] = chain.bin_accel_m_s2
    nE, ncls, nT = kern.shape
    U = kern.U
    tc = time.perf_counter()
    kern.load()  # compile or load from numba's cache, outside the timing
    compile_s = time.perf_counter() - tc
    P = np.ascontiguousarray(chain.transition)
    J = np.zeros((n, nE, ncls, nT))
    Jnew = np.empty_like(J)
    t0 = time.perf_counter()
    span = math.inf
    it = 0
    converged = False
    history: list[float] = []
    U_old = np.full_like(U, NO_CONTROL)
    stable = 0
    converged_by = None
    while it < max_iter:
        Jx = expectation(P, J, risk)
        for i in range(n):
            Jnew[i] = kern.backup(i, gamma * Jx[i])
        it += 1
        fin_new, fin_old = np.isfinite(Jnew), np.isfinite(J)
        same_set = bool(np.array_equal(fin_new, fin_old))
        both = fin_new & fin_old
        d = (Jnew - np.where(fin_old, J, 0.0))[both]
        span = float(d.max() - d.min()) if d.size else 0.0
        history.append(span)
        J, Jnew = Jnew, J
        if progress is not None:
            progress(it, span)
        stable = stable + 1 if (same_set and np.array_equal(U, U_old)) else 0
        U_old[...] = U
        if tol_g > 0 and it >= min_iter and same_set and span < tol_g:
            converged, converged_by = True, "span"
            break
        if stable_iter > 0 and stable >= stable_iter:
            converged, converged_by = True, "policy"
            break
    solve_s = time.perf_counter() - t0
    Jnext = gamma * expectation(P, J, risk)
    return SDPResult(problem, chain, gamma, J, Jnext, U.copy(), it, solve_s, compile_s, span, converged,
                     int(np.count_nonzero(~np.isfinite(J))), history, converged_by)
