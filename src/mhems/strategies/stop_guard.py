"""The causal strategies' own guard of an engine stop (issue 27: no override of ``sdp``, ``mpc``).

Once the engine stops, the dwell lock keeps it off for ``modes.engine_off_min_s``: the rotor
alone must carry the car meanwhile and still hold the restart energy at the end of every
step. When it cannot, no control is feasible while the lock runs, and the plant's guard
starts the engine by the starter motor (``mhems.model.override``, a ``starter`` override).
The strategy can only prevent that by not stopping: ``StopGuard.allows_stop`` says whether
an engine stop (mode 1 from an engine that runs) may be commanded at the actual state and
the present demand (v, a). It asks, in this order:

1. **the present demand, held** (``causal.StopReserve.holds``, the SDP's and ECMS's rules
   1 and 2, docs/CAUSAL.md sec. 3): the lock holds with the plant's own ``step_one`` on the
   present demand extrapolated at the present acceleration plus the margin, and the rotor
   holds what it must keep (the restart energy, or, at speed, the energy below which it
   cannot drive the car at the lock's last speed: 12.5 kJ at 78 km/h, the HWFET override)
   plus the energy of the rest of the lock at the present speed and acceleration plus the
   margin;
2. **the SDP's chain** (``chain_bin`` given, the predictive EMS): the SDP's stationary
   expected cost-to-go of the present demand's bin is finite at the stop's successor, i.e.
   no demand that the (v, a) Markov chain of the training cycles reaches from this bin
   (above the file's ``risk``) turns the lock into a dead end. The SDP itself has this in
   its cost-to-go (it chooses on it); the ``mpc`` chooses on the window DP's J_1 over the
   previewed demand instead, which sees only the forecast: a forecast of a cruise where
   the driver accelerated let the rotor run dry (mpc markov, NEDC: 6 overrides; route,
   FTP-75: 3).

**The driver's own variability.** Rule 1 follows the present demand at the present
acceleration plus a fixed margin (0.1 m/s2): enough for the paper's cycles, not for a driver
whose acceleration jumps by up to 1 m/s2 from one second to the next (``mhems evaluate
--speed-noise 0.5``: a stop at -0.1 m/s2 followed by +0.97 m/s2 ran the rotor dry on NEDC).
The guard watches the demands it is given (``observe``, once per step) and raises the
margin by ``VARIABILITY_FACTOR`` x the median of the last ``VARIABILITY_STEPS`` changes of
the acceleration between consecutive moving steps: a median, so that the single jump of a
clean cycle's phase change (cruise to acceleration) does not count, while a driver who keeps
wavering does. Its value is 0 until the guard has seen three such changes (a fresh start, a
gap in the step index). **Off by default** (``VARIABILITY_FACTOR`` 0): what it costs on the
clean real-world cycles is below.

**The predictive EMS** (``mpc``) asks rules 1 and 2 unless its preview has lately been right
at the lock's length ahead (``PreviewTrust``: a perfect preview, after its first steps); a
trusted preview decides by the window's own check of the lock on the previewed demand, as
before. So a forecast that has been wrong never makes a stop allowed that the causal SDP
refuses, and one that has been right is not second-guessed (the rules cost the perfect
preview 0.9-1.8 points of gap on FTP-75 and JC08). Everything per step works on arrays
allocated once; the checks are the model's compiled kernels (``stop_holds``,
``best_control``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mhems.model.comfort import mode_of
from mhems.model.lookahead import best_control
from mhems.strategies.causal import StopReserve

#: Changes of the step acceleration [m/s2] the guard keeps (the last moving steps').
VARIABILITY_STEPS = 5
#: The margin added to the file's: this times the median of those changes. 0 (off): measured,
#: 3 gave 0 overrides under the noisy drivers but cost the SDP 3 points of gap on clean JC08
#: (4.61 -> 7.65 %; 1.5: 7.06 %), whose own accelerations waver as much as that driver's.
VARIABILITY_FACTOR = 0.0
#: Largest error [m/s] of the preview's speed at the lock's length ahead, over its last
#: ``TRUST_STEPS`` steps, with which the predictive EMS skips the chain check (a preview
#: that has been right lately checks the lock itself, on the demand it will be).
TRUST_ERROR_M_S = 0.05
TRUST_STEPS = 10


class StopGuard:
    """``allows_stop(state, v, a, chain_bin=None)``: whether an engine stop may be commanded.

    Parameters
    ----------
    reserve
        The strategy's ``StopReserve`` (rules 1 and 2 of docs/CAUSAL.md sec. 3).
    chain
        The SDP strategy whose cost-to-go the chain check reads (``SdpStrategy``: ``_q``,
        ``_off``, ``_scale``, ``_cls``, the grids, ``_kargs``, ``_s``, ``_theta_fixed``);
        None: no chain check (ECMS).
    """

    __slots__ = ("reserve", "chain", "_v1", "_a1", "_cm", "_cs", "_d", "_w", "_n", "_i", "_k", "_a", "_v")

    def __init__(self, reserve: StopReserve, chain: Any = None) -> None:
        self.reserve = reserve
        self.chain = chain
        # one step of demand (the lookahead's lock check sees nothing ahead) and the stop alone
        self._v1 = np.zeros(1)
        self._a1 = np.zeros(1)
        self._cm = np.ones(1, dtype=np.int64)
        self._cs = np.zeros(1)
        self._d = [0.0] * VARIABILITY_STEPS  # ring of |a_k - a_{k-1}| [m/s2]
        self._w = [0.0] * VARIABILITY_STEPS  # its sorted copy (the median), reused
        self.reset()

    def reset(self) -> None:
        """Forget the demands seen (a new run; the strategy's warm-up)."""
        self._n = 0
        self._i = 0
        self._k = -2
        self._a = 0.0
        self._v = 0.0

    def observe(self, k: int, speed_m_s: float, accel_m_s2: float) -> None:
        """Record step ``k``'s demand (a second call for the same step is ignored; a step that
        does not follow the last one forgets the history)."""
        k = int(k)
        if k == self._k:
            return
        v, a = float(speed_m_s), float(accel_m_s2)
        if k != self._k + 1:
            self._n = 0
        elif v > 0.0 and self._v > 0.0:  # a standstill's a = 0 says nothing of the driver
            self._d[self._i] = abs(a - self._a)
            self._i = (self._i + 1) % VARIABILITY_STEPS
            self._n = min(self._n + 1, VARIABILITY_STEPS)
        self._k, self._a, self._v = k, a, v

    def extra_margin_m_s2(self) -> float:
        """``VARIABILITY_FACTOR`` x the median of the recorded changes (0 below three)."""
        n = self._n
        if n < 3:
            return 0.0
        w = self._w
        for i in range(n):  # insertion sort of n <= VARIABILITY_STEPS values, in place
            x = self._d[i]
            j = i - 1
            while j >= 0 and w[j] > x:
                w[j + 1] = w[j]
                j -= 1
            w[j + 1] = x
        med = w[n // 2] if n % 2 else 0.5 * (w[n // 2 - 1] + w[n // 2])
        return VARIABILITY_FACTOR * med

    def chain_allows(self, state: Any, speed_m_s: float, accel_m_s2: float, chain_bin: int) -> bool:
        """Rule 2 of the module: the SDP's gamma * Jexp of ``chain_bin`` is finite at the
        successor of an engine stop from ``state`` at the demand (v, a) (the stop itself
        feasible there)."""
        c = self.chain
        e, pre, th = float(state[0]), float(state[1]), float(state[2])
        self._v1[0] = speed_m_s
        self._a1[0] = accel_m_s2
        j, _cost = best_control(e, pre, th, th if c._theta_fixed is None else c._theta_fixed, 0, self._v1, self._a1,
                                self._cm, self._cs, c._q[chain_bin], c._off[chain_bin], c._scale[chain_bin], c._cls,
                                c._E, c._e_uni, c._de, c._T, c._t_uni, c._dtk, *c._kargs, c._s)
        return j >= 0

    def allows_stop(self, state: Any, speed_m_s: float, accel_m_s2: float, chain_bin: int | None = None) -> bool:
        """True when mode 1 may be commanded at ``state`` for the demand (v, a): always from
        an engine that is off (no new lock starts); from one that runs, rule 1 (the present
        demand held) and, with ``chain_bin``, rule 2 (the SDP's chain) of the module."""
        if mode_of(int(state[1])) == 1:
            return True
        v, a = float(speed_m_s), float(accel_m_s2)
        if not self.reserve.holds((float(state[0]), int(state[1]), float(state[2])), v, a, self.extra_margin_m_s2()):
            return False
        return chain_bin is None or self.chain is None or self.chain_allows(state, v, a, chain_bin)


class PreviewTrust:
    """Whether the predictive EMS's preview has lately been right at the engine-off lock's
    length ahead: ``record(k, preview, v, a)`` once per step with a preview, ``trusted()``.

    The error of step k is |p_{k-L}[L-1] - v(t_k)|, the speed the preview of step k - L gave
    for t_k (L = the lock's steps) against the car's actual speed at t_k (from the present
    demand, v(t_k) = v_k - a_k dt / 2). Trusted: ``TRUST_STEPS`` such errors in a row, none
    above ``TRUST_ERROR_M_S`` (a perfect preview: always after the first steps; a map's or a
    forecaster's: rarely). A step without a preview, or a gap in the step index, starts over.
    Arrays allocated once.
    """

    __slots__ = ("lock", "dt", "_p", "_k", "_n", "_ok")

    def __init__(self, lock_steps: int, horizon_steps: int, dt_s: float) -> None:
        self.lock = max(int(lock_steps), 1)
        self.dt = float(dt_s)
        self._p = np.zeros((self.lock, self.lock))  # the last L previews' first L samples (a ring)
        self.reset()

    def reset(self) -> None:
        """Forget the previews seen."""
        self._k = -2
        self._n = 0
        self._ok = 0

    def record(self, k: int, preview_m_s: np.ndarray, speed_m_s: float, accel_m_s2: float) -> None:
        """Step ``k``'s preview (H speeds at t_{k+1} ..) and present demand (a second call for
        the same step is ignored)."""
        k = int(k)
        if k == self._k:
            return
        if k != self._k + 1:
            self._n = 0
            self._ok = 0
        L = self.lock
        row = self._p[k % L]  # holds the preview of step k - L until it is overwritten below
        if self._n >= L:
            v_now = float(speed_m_s) - 0.5 * float(accel_m_s2) * self.dt
            err = abs(row[L - 1] - v_now)
            self._ok = self._ok + 1 if err <= TRUST_ERROR_M_S else 0  # NaN (a short preview): not ok
        m = min(preview_m_s.shape[0], L)
        row[:m] = preview_m_s[:m]
        row[m:] = np.nan
        self._n += 1
        self._k = k

    def trusted(self) -> bool:
        """True when the last ``TRUST_STEPS`` errors were all within ``TRUST_ERROR_M_S``."""
        return self._ok >= TRUST_STEPS


__all__ = ["PreviewTrust", "StopGuard", "TRUST_ERROR_M_S", "TRUST_STEPS", "VARIABILITY_FACTOR",
           "VARIABILITY_STEPS"]
