"""What the causal strategies (``sdp``, ``ecms``) share: the engine-stop reserve and the fallback.

**The minimum engine-off time, causally.** Once the engine stops (mode 1 entered from mode 2
or 3), the dwell lock (``mhems.model.comfort``) keeps it off for ``engine_off_min_s``: the
rotor alone must carry the car meanwhile. The DP's lookahead follows the known cycle to
check that (``lookahead.off_lock_holds``); a causal strategy cannot. It stops the engine only
when the rotor holds a reserve for the rest of the lock at the larger of the present wheel
power and ``reserve_power_w`` (the car may accelerate meanwhile), at ``drive_efficiency``
from rotor to wheel, on top of the restart energy the model requires anyway. This is
the rule of ``rule_based.py``; the SDP adds its own, statistical guard (its expected
cost-to-go is +inf where a demand the chain can reach makes the stop a dead end).

**Fallback.** When no control passes, the first feasible of: the previous mode (staying is
never a switch), engine driving, hybrid driving with sigma 0, flywheel driving; (3, 0.0)
flagged infeasible when none is.
"""

from __future__ import annotations

from mhems.model.comfort import dwell_steps, mode_of
from mhems.model.layout import DT, RESTART_MIN, packed
from mhems.model.plant import kernel_args, step_one
from mhems.model.vehicle import wheel_power_w


class StopReserve:
    """``allows_stop(e_r, v, a)``: whether the rotor may carry an engine stop (see module)."""

    __slots__ = ("n_rest", "p_floor", "eta", "e_min", "dt", "P")

    def __init__(self, params, reserve_power_w: float, drive_efficiency: float):
        md, dt = params.modes, params.simulation.time_step_s
        self.n_rest = dwell_steps(md.engine_off_min_s, dt) - 1
        self.p_floor = float(reserve_power_w)
        self.eta = float(drive_efficiency)
        self.P = packed(params).scalars
        self.e_min = float(self.P[RESTART_MIN])
        self.dt = float(self.P[DT])

    def reserve_j(self, v: float, a: float) -> float:
        if self.n_rest <= 0:
            return self.e_min
        p_w = max(float(wheel_power_w(v, a, self.P)), self.p_floor, 0.0)
        return self.e_min + self.n_rest * p_w * self.dt / self.eta

    def allows_stop(self, e_r: float, v: float, a: float) -> bool:
        return e_r >= self.reserve_j(v, a)


def fallback(state, v: float, a: float, params, kargs=None, scratch=None) -> tuple[int, float, bool]:
    """The first feasible of (previous mode, 3, (2, 0.0), 1), else (3, 0.0, False)."""
    import numpy as np

    from mhems.model.layout import NSIG

    kargs = kargs if kargs is not None else kernel_args(params)
    s = scratch if scratch is not None else np.empty(NSIG)
    e, pre, th = float(state[0]), int(state[1]), float(state[2])
    m_pre = mode_of(pre)
    for m, sg in ((m_pre, 0.0), (3, 0.0), (2, 0.0), (1, 0.0)):
        _e1, _t1, _g, bad = step_one(e, float(pre), th, float(m), sg, v, a, *kargs, s)
        if not bad:
            return m, sg, True
    return 3, 0.0, False


__all__ = ["StopReserve", "fallback"]
