"""The stochastic-DP policy as a causal strategy (registry name ``sdp``).

Runs a strategy file of ``mhems train --strategy sdp`` (``mhems_offline.sdp``) on any cycle.
Per step, from the state x = (E_r, phi_pre, theta_p) and the CURRENT step's demand (v, a)
only (the step index only orders the demands for the stop guard's record of the driver,
off by default; nothing of the cycle ahead is read):

1. the bin of (v, a) in the file's Markov chain (a cell the training never saw borrows the
   nearest occupied bin, precomputed in ``cell_bin``);
2. the one-step lookahead of the deterministic DP (``mhems.model.lookahead.best_control``,
   with the plant's own ``step_one`` at the actual (v, a)) on that bin's stored gamma * Jexp_i,
   the discounted expected cost-to-go of the next step. ``best_control`` is handed a cycle
   of one step (this one), so its look along the cycle's engine-off lock sees nothing ahead:
   the lock is handled causally instead (``mhems.strategies.stop_guard.StopGuard``: the
   present demand held, and the +inf of Jexp where the chain can reach a dead end);
3. without theta (the warm model's policy) the stage cost is the warm model's and
   feasibility the real plant's, as for the DP's no-theta policy.
"""

from __future__ import annotations

import bisect
import os
from typing import Any

import numpy as np

from mhems.model.comfort import mode_of
from mhems.model.lookahead import best_control
from mhems.strategies import Command
from mhems.strategies.causal import FileStrategy, fallback, make_causal
from mhems.strategies.stop_guard import StopGuard
from mhems.strategy_file import StrategyFile


def _uniform(axis: np.ndarray) -> tuple[bool, float]:
    if axis.size < 2:
        return True, 1.0
    d = np.diff(axis)
    return bool(np.allclose(d, d[0], rtol=1e-12, atol=0.0)), float(d[0])


class SdpStrategy(FileStrategy):
    """A loaded SDP strategy file bound to the plant it runs on."""

    name = "sdp"

    def __init__(self, sf: StrategyFile, params: Any, *, reserve_power_w: float | None = None,
                 drive_efficiency: float | None = None, accel_margin_m_s2: float | None = None):
        self._bind(sf, params, reserve_power_w, drive_efficiency, None, accel_margin_m_s2)
        a = sf.arrays
        self._ve = [float(x) for x in a["speed_edges_m_s"]]
        self._ae = [float(x) for x in a["accel_edges_m_s2"]]
        self._cell = a["cell_bin"].astype(np.int64)
        self._q = np.ascontiguousarray(a["cost_q"])
        self._off = a["cost_offset_g"].astype(np.float64)
        self._scale = a["cost_scale_g"].astype(np.float64)
        self._E = np.ascontiguousarray(a["energy_axis_j"], dtype=np.float64)
        self._T = np.ascontiguousarray(a["temp_axis_c"], dtype=np.float64)
        self._e_uni, self._de = _uniform(self._E)
        self._t_uni, self._dtk = _uniform(self._T)
        cls = np.full(256, -1, dtype=np.int64)
        for p, c in zip(a["mode_prev_axis"], a["mode_prev_class"]):
            cls[int(p)] = int(c)
        self._cls = cls
        cm = a["control_mode"].astype(np.int64)
        cs = a["control_sigma"].astype(np.float64)
        self._table = [(int(m), float(s)) for m, s in zip(cm, cs)]
        self._full = (cm, cs, np.arange(cm.size))
        keep = np.flatnonzero(cm != 1)
        self._no_stop = (np.ascontiguousarray(cm[keep]), np.ascontiguousarray(cs[keep]), keep)
        self._theta_fixed = None if sf.with_theta else float(self._T[0])
        self._v1 = np.zeros(1)
        self._a1 = np.zeros(1)
        #: the engine-stop guard (``mhems.strategies.stop_guard``); its chain check reads this file
        self.stop_guard = StopGuard(self.reserve, self)

    def bin_of(self, speed_m_s: float, accel_m_s2: float) -> int:
        """The Markov-chain bin of the demand (v, a)."""
        iv = bisect.bisect_right(self._ve, speed_m_s)
        ia = bisect.bisect_right(self._ae, accel_m_s2)
        return int(self._cell[iv, ia])

    def command(self, k: int, state: Any, speed_m_s: float, accel_m_s2: float) -> Command:
        v, a = float(speed_m_s), float(accel_m_s2)
        self.stop_guard.observe(k, v, a)  # the driver's variability (the step index only orders the demands)
        b = self.bin_of(v, a)
        self._v1[0] = v
        self._a1[0] = a
        return self.choose(state, self._v1, self._a1, self._q[b], self._off[b], self._scale[b], True)

    def choose(self, state: Any, speed_m_s: np.ndarray, accel_m_s2: np.ndarray, cost_q: np.ndarray, offset_g: float,
               scale_g: float, guard: bool, chain_bin: int | None = None) -> Command:
        """The one-step lookahead from ``state`` at the demand ``speed_m_s[0]``, ``accel_m_s2[0]`` on
        the quantised cost-to-go of the next step (``cost_q``, ``offset_g``, ``scale_g``; the file's
        layout). The lookahead's check of the engine-off lock follows the demand arrays (the
        runtime hands it this step only); ``guard`` adds the causal stop guard
        (``StopGuard.allows_stop``), ``chain_bin`` its check on the SDP's own cost-to-go of that
        bin (for a cost-to-go that is not the SDP's: the predictive EMS's window)."""
        if not self.hybrid:
            return Command(3, 0.0, True)
        e, pre, th = float(state[0]), int(state[1]), float(state[2])
        v, a = float(speed_m_s[0]), float(accel_m_s2[0])
        cm, cs, idx = self._full
        if guard and mode_of(pre) != 1 and not self.stop_guard.allows_stop((e, pre, th), v, a, chain_bin):
            cm, cs, idx = self._no_stop
        j, _cost = best_control(e, float(pre), th, th if self._theta_fixed is None else self._theta_fixed, 0,
                                speed_m_s, accel_m_s2, cm, cs, cost_q, offset_g, scale_g, self._cls,
                                self._E, self._e_uni, self._de, self._T, self._t_uni, self._dtk, *self._kargs,
                                self._s)
        if j < 0:
            return Command(*fallback((e, pre, th), v, a, self.params, self._kargs, self._s))
        m, sg = self._table[int(idx[j])]
        return Command(m, sg, True)

    def cost_to_go(self, b: int) -> np.ndarray:
        """gamma * Jexp of bin ``b`` [g] over (E_r, phi_pre class, theta_p), +inf where infeasible."""
        from mhems.model.interp import Q_INF

        q = self._q[b]
        return np.where(q == Q_INF, np.inf, self._off[b] + self._scale[b] * q.astype(np.float64))


def make(params: Any, *, policy: StrategyFile | str | os.PathLike | None = None, **options: Any) -> SdpStrategy:
    """``policy``: a ``StrategyFile`` or the path of an sdp strategy file (required).
    Options: ``reserve_power_w``, ``drive_efficiency``, ``accel_margin_m_s2`` (default: the file's)."""
    return make_causal(SdpStrategy, "sdp", params, policy, options,
                       ("drive_efficiency", "reserve_power_w", "accel_margin_m_s2"))
