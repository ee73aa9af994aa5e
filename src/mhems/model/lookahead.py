"""The one-step lookahead: the control the DP would choose at an actual (off-grid) state.

At step k and state x, every control u of the policy's table is evaluated with the plant's
own ``step_one``; the choice is the feasible u with the least ``g(x, u) + J_{k+1}(f(x, u))``,
J_{k+1} interpolated on the stored (quantised) cost-to-go (``mhems.model.interp``). A
control that ``step_one`` flags infeasible at x is never chosen, so the applied control is
feasible whenever any control is: the nearest-grid lookup of the control map cannot promise
that, since the map's control was feasible at the grid point, not at x.

Without theta as a state (the warm model's policy), the stage cost is the warm model's
(theta = ``theta_cost``, the operating temperature) and J_{k+1} is the warm model's, read at
the successor rotor energy of the real plant; feasibility is the real plant's. Reading J at the
warm model's successor instead let the EMS stop the engine under a minimum engine-off time
on a rotor that the cold CVT drains faster than the warm model says, into a state with no
feasible control (JC08 hybrid-cold, step 65).
"""

from __future__ import annotations

import math

from mhems.model.comfort import next_code
from mhems.model.interp import interp_q
from mhems.model.jit import model_kernel
from mhems.model.plant import step_one


@model_kernel
def best_control(e0, pre, theta0, theta_cost, v, a, c_mode, c_sig, Q, off, scale, cls_of_code,
                 E, e_uni, de, T, t_uni, dtk, P, tq_w, tq_t, map_w, map_t, map_f, pen, s):
    """Index of the best feasible control and its cost (-1, +inf when none is feasible).

    ``Q`` is J_{k+1} quantised, ``(n_E, n_class, n_theta)``, with ``off``/``scale``; the
    successor's phi_pre code is ``comfort.next_code(pre, m)`` (the control's mode, with its
    dwell lock), whose class row is ``cls_of_code[code]`` (-1: not a state of the policy).
    ``pre`` is the actual state's code: ``step_one`` refuses what its dwell lock forbids.
    ``s`` is a scratch signal vector (length NSIG).
    """
    best = math.inf
    bj = -1
    warm = theta_cost != theta0
    for j in range(c_mode.shape[0]):
        m = c_mode[j]
        e1, t1, g, bad = step_one(e0, pre, theta0, m, c_sig[j], v, a, P, tq_w, tq_t, map_w, map_t, map_f, pen, s)
        if bad:
            continue
        if warm:
            e1w, t1w, gw, badw = step_one(e0, pre, theta_cost, m, c_sig[j], v, a, P, tq_w, tq_t, map_w, map_t,
                                          map_f, pen, s)
            if not badw:  # else: feasible on the real plant only; its real cost stands in
                g = gw
            t1 = theta_cost
        nxt = int(next_code(pre, float(m), P))
        c = cls_of_code[nxt] if 0 <= nxt < cls_of_code.shape[0] else -1
        if c < 0:
            continue
        total = g + interp_q(Q, c, e1, t1, off, scale, E, e_uni, de, T, t_uni, dtk)
        if total < best:
            best = total
            bj = j
    return bj, best
