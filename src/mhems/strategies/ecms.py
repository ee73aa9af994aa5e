"""Adaptive ECMS as a causal strategy (registry name ``ecms``).

Per step, the control of least equivalent cost

    g(x, u, v, a) - s(E_r, theta_p) * (E_r' - E_r)          [g]

over the control table, evaluated with the plant's own ``step_one`` at the actual state and
the CURRENT step's demand (v, a) (g: fuel + switch penalty; infeasible controls are never
chosen). ``s`` [g/J] is the value of rotor energy, the negative slope -dJ/dE_r of the DP's
cost-to-go, trained offline (``mhems_offline.ecms_train``: the median slope along the DP
trajectories of the training cycles, per temperature band), with a feedback on E_r so that
the buffer neither empties nor saturates:

    s = s_band(theta_p) * max(0, 1 + kp * (E_target - E_r) / E_max)

Temperature-aware (``with_theta`` true): g at the actual theta (mu_e, mu_t), s per band.
Without theta: g is the warm model's (theta = theta_op) and s a single band from the warm
DP, while feasibility is the real plant's. The minimum engine-off time is handled causally
(``mhems.strategies.causal.StopReserve``).
"""

from __future__ import annotations

import bisect
import math
import os
from typing import Any

import numpy as np

from mhems.errors import StrategyError
from mhems.model.comfort import decode
from mhems.model.jit import model_kernel, register_dependent
from mhems.model.layout import EMAX, packed
from mhems.model.plant import step_one
from mhems.strategies import Command
from mhems.strategies.causal import FileStrategy, fallback, make_causal
from mhems.strategies.stop_guard import StopGuard
from mhems.strategy_file import StrategyFile

register_dependent(__file__)  # the kernel inlines the model: recompile it when the model changes


@model_kernel
def ecms_best(e0, pre, theta0, theta_cost, v, a, c_mode, c_sig, allow_stop, s_eq, P, tq_w, tq_t, map_w, map_t,
              map_f, pen, s):
    """Index of the control of least ``g - s_eq * (E_r' - E_r)`` (-1, +inf when none is
    feasible). ``allow_stop`` False refuses mode 1 from an engine that runs; ``theta_cost``
    != ``theta0``: the stage cost of the warm model (feasibility stays the real plant's)."""
    best = math.inf
    bj = -1
    warm = theta_cost != theta0
    stop_from_on = decode(int(pre + 0.5))[0] != 1
    for j in range(c_mode.shape[0]):
        m = c_mode[j]
        if m == 1 and stop_from_on and not allow_stop:
            continue
        e1, _t1, g, bad = step_one(e0, pre, theta0, m, c_sig[j], v, a, P, tq_w, tq_t, map_w, map_t, map_f, pen, s)
        if bad:
            continue
        if warm:
            _e1w, _t1w, gw, badw = step_one(e0, pre, theta_cost, m, c_sig[j], v, a, P, tq_w, tq_t, map_w, map_t,
                                            map_f, pen, s)
            if not badw:
                g = gw
        total = g - s_eq * (e1 - e0)
        if total < best:
            best = total
            bj = j
    return bj, best


#: Plausible equivalence factors s [g/J]: 0 (rotor energy free: the min-fuel control) up to
#: 1e-2 g/J, about 100 times the fuel a joule costs through a 40 % engine (2.3e-5 g/J at
#: 42.6 MJ/kg) times the losses of a round trip through the flywheel.
LAMBDA_RANGE_G_PER_J = (0.0, 1e-2)


class EcmsStrategy(FileStrategy):
    """A loaded ECMS strategy file bound to the plant it runs on.

    ``lambda_scale`` multiplies every s (and ``lambda_g_per_j`` replaces the bands: 0 gives
    the min-fuel control); the other options override the file's.
    """

    name = "ecms"

    def __init__(self, sf: StrategyFile, params: Any, *, kp: float | None = None, e_target_j: float | None = None,
                 lambda_g_per_j: float | None = None, lambda_scale: float = 1.0,
                 reserve_power_w: float | None = None, drive_efficiency: float | None = None,
                 accel_margin_m_s2: float | None = None):
        self._bind(sf, params, reserve_power_w, drive_efficiency,
                   (sf.arrays["reserve_speed_edges_m_s"], sf.arrays["reserve_accel_edges_m_s2"],
                    sf.arrays["reserve_table_j"]), accel_margin_m_s2)
        md = sf.metadata
        lam = md.get("lambda", {})
        self.kp = float(lam.get("kp", 0.0) if kp is None else kp)
        self.e_target_j = float(lam.get("e_target_j", 0.0) if e_target_j is None else e_target_j)
        self._edges = [float(x) for x in sf.arrays["band_edges_c"]]
        bands = sf.arrays["band_lambda_g_per_j"].astype(np.float64) * float(lambda_scale)
        if lambda_g_per_j is not None:
            bands = np.full_like(bands, float(lambda_g_per_j))
        self._bands = [float(x) for x in bands]
        emax = float(params.flywheel.energy_max_j)
        for key, value, (lo, hi) in (("kp", self.kp, (0.0, 100.0)), ("e_target_j", self.e_target_j, (0.0, emax)),
                                     ("lambda_scale", float(lambda_scale), (0.0, 100.0)),
                                     *((("lambda_g_per_j", b, LAMBDA_RANGE_G_PER_J) for b in self._bands))):
            if not lo <= value <= hi:  # also false for NaN
                raise StrategyError(f"ecms: {key} is {value!r}; it must be a number in {lo:g} .. {hi:g}"
                                    f"{'' if key != 'lambda_g_per_j' else ' g/J (after lambda_scale)'}")
        self._cm = sf.arrays["control_mode"].astype(np.int64)
        self._cs = sf.arrays["control_sigma"].astype(np.float64)
        self._table = [(int(m), float(s)) for m, s in zip(self._cm, self._cs)]
        self._theta_op = float(params.thermal.temp_operating_c)
        self._warm = not sf.with_theta
        self._emax = float(packed(params).scalars[EMAX])
        #: the engine-stop guard (``mhems.strategies.stop_guard``; no chain: the ECMS has none)
        self.stop_guard = StopGuard(self.reserve)

    def equivalence(self, e_r: float, theta_c: float) -> float:
        """s(E_r, theta) [g/J]."""
        band = 0 if self._warm else bisect.bisect_right(self._edges, theta_c)
        return self._bands[band] * max(0.0, 1.0 + self.kp * (self.e_target_j - e_r) / self._emax)

    def command(self, k: int, state: Any, speed_m_s: float, accel_m_s2: float) -> Command:
        # the decision depends on the state and this step's demand (and, through the stop guard,
        # on the variability of the demands of the steps before)
        if not self.hybrid:
            return Command(3, 0.0, True)
        e, pre, th = float(state[0]), int(state[1]), float(state[2])
        v, a = float(speed_m_s), float(accel_m_s2)
        self.stop_guard.observe(k, v, a)
        allow = self.stop_guard.allows_stop((e, pre, th), v, a)
        j, _c = ecms_best(e, float(pre), th, self._theta_op if self._warm else th, v, a, self._cm, self._cs, allow,
                          self.equivalence(e, th), *self._kargs, self._s)
        if j < 0:
            return Command(*fallback((e, pre, th), v, a, self.params, self._kargs, self._s))
        m, sg = self._table[j]
        return Command(m, sg, True)


_OPTIONS = ("kp", "e_target_j", "lambda_g_per_j", "lambda_scale", "reserve_power_w", "drive_efficiency",
            "accel_margin_m_s2")


def make(params: Any, *, policy: StrategyFile | str | os.PathLike | None = None, **options: Any) -> EcmsStrategy:
    """``policy``: a ``StrategyFile`` or the path of an ecms strategy file (required).
    Options (override the file's): ``kp``, ``e_target_j``, ``lambda_g_per_j``, ``lambda_scale``,
    ``reserve_power_w``, ``drive_efficiency``, ``accel_margin_m_s2``."""
    return make_causal(EcmsStrategy, "ecms", params, policy, options, _OPTIONS)
