"""The predictive EMS's window DP: the deterministic DP over a previewed window, solved only
over the states the actual state can reach.

At step k the window holds the demand of steps k .. k+h (``v``, ``a``) and the terminal
value J_{h+1} (the SDP's gamma * Jexp of the bin of step k+h). The DP of the window is

    J_i(x) = gamma * min_u [ g(x, u, v_i, a_i) + J_{i+1}(f(x, u)) ]     i = h .. 1,

the stage backup of the deterministic solver (``mhems_offline.dp.solver._backward``: the same
``plant.step_controls``, the same classes (``mhems.model.classes``), the same ``locate``
and ``blend``), and the decision at the actual state is the SDP's one-step lookahead on J_1.

**Only the reachable band.** The lookahead at the actual state x0 reads J_1 at the grid
points bracketing the successors of x0; J_1 at a grid point reads J_2 at the points
bracketing its successors; and so on. A forward pass collects, per stage, the index box (E_r
x theta, every class) that holds all of these (``hull``), evaluating the model once per grid
point of the box and control; the backward pass then blends over the stored evaluations.
Every value the decision depends on is computed exactly as on the full grid, so the
decision equals the full-grid window DP's (tests/offline/causal/test_mpc.py), while the box
is a narrow band of theta (the powertrain warms by a fraction of a kelvin per second) and of
E_r near the start of the window.

**Real time** (``solve_window``, the default; docs/PREDICTIVE.md sec. 4). A stage's
evaluations depend on its demand and the grid point only, so they are cached across
decisions in slots keyed on the demand: with a perfect preview, the window of step k + 1
evaluates only its new last stage (and the points its boxes add), and within a window the
stages of a stop share one slot. The backward pass blends each (group, control) row once per
successor class, not once per (class, control). J_1 is the kernel before these
(``solve_window_reference``, ``window_kernel="reference"``) bit for bit.
"""

from __future__ import annotations

import math

import numpy as np

from mhems.errors import StrategyError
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
def solve_window_reference(h, v_arr, a_arr, e_x0, code_x0, t_x0, gamma, J_term, theta_band, E, e_uni, de, T, t_uni,
                           dtk, e0g, w_p0g, spin_g, mu_e_g, mu_t_g, p_a_g, ev_rep, ev_lo, ev_hi, succ, ctl_ptr, ctl_j,
                           c_mode, c_sig, has_mode, P, tq_w, tq_t, map_w, map_t, map_f, pen, J, bufs, locs_i, locs_f,
                           boxes, op, s):
    """Today's kernel before the stage cache (kept as the reference of ``solve_window``, which
    gives the same J_1 bit for bit, and for the bench): J_1 of the window (``J[1]``, +inf
    outside ``boxes[1]``) for the actual state (``e_x0``, ``code_x0``, ``t_x0``) before step 0
    of ``v_arr``/``a_arr`` (length >= h + 1).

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


@model_kernel
def _stage_slot(v, a, stamp, slot_key, slot_used, slot_gen, slot_terms, op, mu_t_g, P, tq_w, tq_t, map_w, map_t,
                map_f):
    """The cache slot of the stage demand (v, a): the slot already keyed on it, else the least
    recently used one not taken by this decision (``stamp``), keyed anew (its points all
    invalidated by one generation bump, its ``stage_terms`` computed once)."""
    n = slot_key.shape[0]
    for s in range(n):
        if slot_gen[s] > 0 and slot_key[s, 0] == v and slot_key[s, 1] == a:
            slot_used[s] = stamp
            return s
    pick = -1
    for s in range(n):
        if slot_used[s] != stamp and (pick < 0 or slot_used[s] < slot_used[pick]):
            pick = s
    slot_key[pick, 0] = v
    slot_key[pick, 1] = a
    slot_gen[pick] += 1
    slot_used[pick] = stamp
    p_w, w_out, p_out = stage_terms(v, a, mu_t_g, P, tq_w, tq_t, map_w, map_t, map_f, op[pick])
    slot_terms[pick, 0] = p_w
    slot_terms[pick, 1] = w_out
    slot_terms[pick, 2] = p_out
    return pick


@model_kernel
def _evaluate_point(rp, summ, ie, it, v, a, terms, op_it, E, e_uni, de, T, t_uni, dtk, e0g, w_p0g, spin_g, mu_e_g,
                    mu_t_g, p_a_g, ev_rep, c_mode, c_sig, has_mode, P, tq_w, tq_t, map_w, map_t, map_f, pen):
    """The model at grid point (ie, it) for every (evaluation group, control) row of the stage
    (``step_controls``, the DP's entry), each feasible successor located on the grid (before
    any theta clamp): ``rp[r]`` = (stage cost, frac E, frac theta, i_lo, j_lo) (the upper
    brackets are i_lo + 1 / j_lo + 1 where the fraction is not 0, as ``locate`` gives them),
    ``summ`` = the hull (i_lo, i_hi, j_lo, j_hi) of the successors, i_hi < 0 if none is
    feasible."""
    # step_controls writes (E_r', theta', cost) into columns 0..2; each row is then rewritten
    step_controls(rp, e0g[ie], T[it], mu_e_g[it], mu_t_g[it], p_a_g[it], w_p0g[ie], spin_g[ie], v, a, terms[0],
                  terms[1], terms[2], op_it, ev_rep, c_mode, c_sig, has_mode, P, tq_w, tq_t, map_w, map_t, map_f,
                  pen)
    i_lo = E.shape[0]
    i_hi = -1
    j_lo = T.shape[0]
    j_hi = -1
    for r in range(rp.shape[0]):
        g = rp[r, 2]
        if g < math.inf:
            i0, i1, fe = locate(E, rp[r, 0], e_uni, de)
            j0, j1, ft = locate(T, rp[r, 1], t_uni, dtk)
            rp[r, 1] = fe
            rp[r, 2] = ft
            rp[r, 3] = i0
            rp[r, 4] = j0
            i_lo = min(i_lo, i0)
            i_hi = max(i_hi, i1)
            j_lo = min(j_lo, j0)
            j_hi = max(j_hi, j1)
        rp[r, 0] = g
    summ[0] = i_lo
    summ[1] = i_hi
    summ[2] = j_lo
    summ[3] = j_hi


@model_kernel
def solve_window(h, v_arr, a_arr, e_x0, code_x0, t_x0, gamma, J_term, theta_band, E, e_uni, de, T, t_uni, dtk, e0g,
                 w_p0g, spin_g, mu_e_g, mu_t_g, p_a_g, ev_rep, ev_lo, ev_hi, succ, ctl_ptr, ctl_j, c_mode, c_sig,
                 has_mode, P, tq_w, tq_t, map_w, map_t, map_f, pen, row_n, row_s, cls_ptr, cls_v, J, boxes, s, stamp,
                 stage_slot, slot_key, slot_used, slot_gen, slot_terms, op, pt_gen, rec, summ, vals):
    """J_1 of the window (``J[1]``, +inf outside ``boxes[1]``) for the actual state
    (``e_x0``, ``code_x0``, ``t_x0``) before step 0 of ``v_arr``/``a_arr`` (length >= h + 1):
    the same values as ``solve_window_reference``, bit for bit, at less cost.

    ``J_term`` (n_E, n_class, n_theta) is J_{h+1}. ``theta_band`` as in the reference.

    **The stage cache.** A stage's model evaluations and located successors depend on its
    demand (v, a) and the grid point only, not on the window they sit in, so they are kept in
    slots keyed on (v, a) across decisions (``slot_*``, ``pt_gen``, ``rec``, ``summ``): with a
    preview that holds (the perfect one, or a stop), the window of step k + 1 finds stages
    1 .. h-1 in the slots of stages 2 .. h of step k, and evaluates only the new stage h and
    the points its boxes add; within one window, stages with the same demand (a standstill)
    share one slot. A slot is a grid's worth of points, each valid while its generation
    (``pt_gen``) is the slot's (``slot_gen``): re-keying a slot bumps it, so nothing is
    re-zeroed. The theta clamp is applied to the located successors at use (a successor
    outside the decision's band goes to the band's edge, where the reference's clamp then
    ``locate`` put it), so a slot holds no decision's band.

    **The backward pass** goes row by row ((evaluation group, control): ``rec[slot, point,
    row]`` = (cost, frac E, frac theta, i_lo, j_lo), one contiguous record): each row is blended
    once per successor class some class of its group reaches by it (``row_n``, ``row_s``),
    into ``vals[row * K + k]``; each class then takes the least of its controls' values
    (``cls_v`` by ``cls_ptr``; ``row_tables``). The reference blends once per (class,
    control): classes sharing a successor class blended the same row twice.

    ``stamp`` is this decision's number (> every earlier one); ``stage_slot`` (h + 2,) int64
    gets each stage's slot. Returns the number of model evaluations (grid points x groups)
    the decision made afresh.
    """
    nE = E.shape[0]
    nT = T.shape[0]
    nC = c_mode.shape[0]
    nV = ev_rep.shape[0]
    nK = J.shape[2]
    nR = row_n.shape[0]
    kR = row_s.shape[1]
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
    # the theta band's grid indices: every successor's theta clamped into [T[jb_lo], T[jb_hi]]
    jb_lo = b[2]
    jb_hi = min(max(b[3], b[2] + theta_band - 1), nT - 1)
    evals = 0
    # forward: evaluate stages 1..h over their boxes (what the slots lack), widen the next box
    for i in range(1, h + 1):
        b = boxes[i]
        nb = boxes[i + 1]
        _open(nb, nE, nT)
        clamp = theta_band > 0 and i < h  # J_{h+1} is the whole terminal array
        v = v_arr[i]
        a = a_arr[i]
        sl = _stage_slot(v, a, stamp, slot_key, slot_used, slot_gen, slot_terms, op, mu_t_g, P, tq_w, tq_t, map_w,
                         map_t, map_f)
        stage_slot[i] = sl
        gen = slot_gen[sl]
        for ie in range(b[0], b[1] + 1):
            for it in range(b[2], b[3] + 1):
                pt = ie * nT + it
                sm = summ[sl, pt]
                if pt_gen[sl, pt] != gen:
                    _evaluate_point(rec[sl, pt], sm, ie, it, v, a, slot_terms[sl], op[sl, it], E, e_uni, de, T,
                                    t_uni, dtk, e0g, w_p0g, spin_g, mu_e_g, mu_t_g, p_a_g, ev_rep, c_mode, c_sig,
                                    has_mode, P, tq_w, tq_t, map_w, map_t, map_f, pen)
                    pt_gen[sl, pt] = gen
                    evals += nV
                if sm[1] < 0:
                    continue
                j0 = sm[2]
                j1 = sm[3]
                if clamp:  # the hull of the clamped successors: clamping is monotonic
                    j0 = min(max(j0, jb_lo), jb_hi)
                    j1 = min(max(j1, jb_lo), jb_hi)
                _widen(nb, sm[0], sm[1], j0, j1)
        _close(nb)
    # backward: J_i over box i from J_{i+1} (J_{h+1} = J_term)
    Jk = J[1]
    for ie in range(nE):  # J_1 outside its box is +inf (the lookahead quantises all of it)
        for c in range(nK):
            for it in range(nT):
                Jk[ie, c, it] = math.inf
    for i in range(h, 0, -1):
        b = boxes[i]
        Jn = J_term if i == h else J[i + 1]
        Jk = J[i]
        sl = stage_slot[i]
        clamp = theta_band > 0 and i < h
        for ie in range(b[0], b[1] + 1):
            for it in range(b[2], b[3] + 1):
                pt = ie * nT + it
                rp = rec[sl, pt]
                sm = summ[sl, pt]
                # only a point with a successor outside the band needs the clamp row by row
                clamp_pt = clamp and sm[1] >= 0 and (sm[2] < jb_lo or sm[3] > jb_hi)
                for r in range(nR):
                    g = rp[r, 0]
                    n = row_n[r]
                    if g == math.inf:
                        for k in range(n):
                            vals[r * kR + k] = math.inf
                        continue
                    fe = rp[r, 1]
                    ft = rp[r, 2]
                    i0 = int(rp[r, 3])
                    j0 = int(rp[r, 4])
                    if clamp_pt:
                        if j0 < jb_lo:
                            j0 = jb_lo
                            ft = 0.0
                        elif j0 > jb_hi or (j0 == jb_hi and ft != 0.0):
                            j0 = jb_hi
                            ft = 0.0
                    for k in range(n):
                        vals[r * kR + k] = g + blend(Jn, row_s[r, k], i0, i0 + 1, fe, j0, j0 + 1, ft)
                for c in range(nK):
                    best = math.inf
                    for u in range(cls_ptr[c], cls_ptr[c + 1]):
                        x = vals[cls_v[u]]
                        if x < best:
                            best = x
                    Jk[ie, c, it] = gamma * best
    if h == 0:
        for ie in range(nE):
            for c in range(nK):
                for it in range(nT):
                    J[1, ie, c, it] = J_term[ie, c, it]
    return evals


#: the window kernels (``Window(kernel=...)``, the mpc option ``window_kernel``)
KERNELS = ("cached", "reference")


def row_tables(kernel_arrays: dict, n_controls: int) -> tuple[np.ndarray, ...]:
    """The backward pass's tables of ``solve_window`` for the rows r = ev * n_controls + j
    (evaluation group ev, control j): ``row_n[r]`` successor classes, ``row_s[r, :row_n[r]]``,
    the classes some class of the group reaches by control j; ``cls_v[cls_ptr[c]:cls_ptr[c + 1]]``
    the entries ``r * K + k`` of ``vals`` whose least is class c's (one per control c allows,
    K = row_s.shape[1]). Returns (row_n, row_s, cls_ptr, cls_v), int64."""
    succ, ev_lo, ev_hi = kernel_arrays["succ"], kernel_arrays["ev_lo"], kernel_arrays["ev_hi"]
    n_rows = ev_lo.size * n_controls
    per_row, of_class = [], [[] for _ in range(succ.shape[0])]
    for ev in range(ev_lo.size):
        classes = range(int(ev_lo[ev]), int(ev_hi[ev]))
        for j in range(n_controls):
            per_row.append(sorted({int(succ[c, j]) for c in classes if succ[c, j] >= 0}))
    width = max(1, max(len(x) for x in per_row))
    row_n = np.array([len(x) for x in per_row], dtype=np.int64)
    row_s = np.zeros((n_rows, width), dtype=np.int64)
    for ev in range(ev_lo.size):
        for j in range(n_controls):
            r = ev * n_controls + j
            row_s[r, :row_n[r]] = per_row[r]
            for c in range(int(ev_lo[ev]), int(ev_hi[ev])):
                if succ[c, j] >= 0:
                    of_class[c].append(r * width + per_row[r].index(int(succ[c, j])))
    cls_ptr = np.concatenate([[0], np.cumsum([len(x) for x in of_class])]).astype(np.int64)
    cls_v = np.array([u for x in of_class for u in x], dtype=np.int64)
    return row_n, row_s, cls_ptr, cls_v


class Window:
    """The work arrays and constant inputs of ``solve_window`` for one strategy file and plant,
    for windows of up to ``h_max`` + 1 steps (allocated once: a decision allocates nothing).

    ``kernel``: ``"cached"`` (default, ``solve_window``: the stage cache and the shared
    blends) or ``"reference"`` (``solve_window_reference``, the kernel before them; the same
    J_1 bit for bit, kept for the bench and the tests)."""

    def __init__(self, E: np.ndarray, T: np.ndarray, n_class: int, kernel_arrays: dict, c_mode: np.ndarray,
                 c_sig: np.ndarray, has_mode: np.ndarray, kargs: tuple, h_max: int, kernel: str = "cached"):
        from mhems.model.layout import NSIG
        from mhems.model.plant import grid_terms

        if kernel not in KERNELS:
            raise StrategyError(f"mpc: window_kernel must be one of {', '.join(KERNELS)}, got {kernel!r}")
        self.kernel = kernel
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
        self.boxes_arr = np.zeros((h_max + 2, 4), dtype=np.int64)
        signals = np.zeros(NSIG)
        if kernel == "reference":
            self._work = (self.J, np.zeros((h_max + 1, nE * nT, rows, 3)),
                          np.zeros((h_max + 1, nE * nT, rows, 4), dtype=np.int64),
                          np.zeros((h_max + 1, nE * nT, rows, 2)), self.boxes_arr, np.zeros((h_max + 1, nT, 5)),
                          signals)
        else:
            # h_max + 2 slots: a window's h stages and spares for the LRU pick to take a new demand;
            # at H = 15 about 14 MB (the reference's work arrays: 23 MB)
            n_slots, n_pts = h_max + 2, nE * nT
            self._rows = row_tables(ka, c_mode.size)
            self._stamp = 0
            self._stage_slot = np.zeros(h_max + 2, dtype=np.int64)
            self._cache = (np.zeros((n_slots, 2)), np.zeros(n_slots, dtype=np.int64),
                           np.zeros(n_slots, dtype=np.int64), np.zeros((n_slots, 3)), np.zeros((n_slots, nT, 5)),
                           np.zeros((n_slots, n_pts), dtype=np.int64), np.zeros((n_slots, n_pts, rows, 5)),
                           np.zeros((n_slots, n_pts, 4), dtype=np.int64), np.zeros(rows * self._rows[1].shape[1]))
            self._signals = signals
        self.Q = np.empty((nE, n_class, nT), dtype=np.uint16)
        self._mix = np.empty((nE, n_class, nT))
        self.evaluations = 0

    def cost_to_go_1(self, h: int, v: np.ndarray, a: np.ndarray, state, gamma: float, J_term: np.ndarray,
                     theta_band: int = 2, trust: float = 1.0, J_other: np.ndarray | None = None):
        """J_1 of the window of steps 0..h at ``state`` = (E_r, code, theta), quantised:
        (Q, offset, scale), Q a view of this window's array (copy to keep it). With ``trust``
        < 1, J_1 is blended with ``J_other`` (the SDP's cost-to-go of the present bin):
        trust * J_1 + (1 - trust) * J_other."""
        if self.kernel == "reference":
            self.evaluations = solve_window_reference(h, v, a, float(state[0]), float(state[1]), float(state[2]),
                                                      gamma, J_term, int(theta_band), *self._grid, *self._work)
        else:
            self._stamp += 1
            self.evaluations = solve_window(h, v, a, float(state[0]), float(state[1]), float(state[2]), gamma,
                                            J_term, int(theta_band), *self._grid, *self._rows, self.J,
                                            self.boxes_arr, self._signals, self._stamp, self._stage_slot,
                                            *self._cache)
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
        return self.boxes_arr


def _uniform(axis: np.ndarray) -> tuple[bool, float]:
    if axis.size < 2:
        return True, 1.0
    d = np.diff(axis)
    return bool(np.allclose(d, d[0], rtol=1e-12, atol=0.0)), float(d[0])


__all__ = ["KERNELS", "Window", "row_tables", "solve_window", "solve_window_reference"]
