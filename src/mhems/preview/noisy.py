"""The ``noisy`` preview: the trace plus a seeded error that grows with the look-ahead time.

A forecast is good for the next second and poor a quarter of a minute ahead, and its
error is smooth along the look-ahead (a forecast that is too fast at 10 s is also too
fast at 11 s). The model, per step k and look-ahead index i = 1 .. H (time i dt ahead)::

    e_k(1) = z_k(1)
    e_k(i) = rho e_k(i-1) + sqrt(1 - rho^2) z_k(i)          (i >= 2)
    sigma(i) = sigma_15 sqrt(i dt / 15 s)                    [km/h]
    preview_k(i) = max(v(t_{k+i}) + sigma(i) e_k(i) / 3.6, 0)   [m/s]

with z_k(i) independent standard normals: e_k is an AR(1) sequence over the look-ahead of
stationary unit variance (its correlation over j look-ahead steps is rho^j), so the error
at i dt ahead has the standard deviation sigma(i): sigma_15 (``sigma_kmh_at_15s``) at
15 s, growing like a random walk's sqrt(t) (before the clip at 0, which shrinks it where
the car stands). Errors of different steps are independent: each step's forecast is a new
one. 0 beyond the drive's end, as every provider.

z_k(i) is the k-th draw of a generator seeded with (seed, i): the preview of step k is the
same whatever order the steps are asked in, whatever the cycle's length, and the first H
samples of a longer horizon's preview are this horizon's. ``sigma_kmh_at_15s = 0`` is the
``perfect`` preview exactly. All of it is drawn at construction; ``predict`` is a row copy.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mhems.errors import StrategyError, short_repr

#: Default correlation of consecutive look-ahead errors: exp(-1 s / 10 s), a forecast
#: error that drifts over ~10 s, like the seeded drivers of ``mhems.cycles.perturb_speed``.
RHO = math.exp(-0.1)
#: The look-ahead time at which ``sigma_kmh_at_15s`` is the error's standard deviation [s].
REFERENCE_LOOKAHEAD_S = 15.0
#: Largest sigma accepted [km/h] (a forecast worse than this is no forecast).
MAX_SIGMA_KMH = 100.0


class NoisyPreview:
    """The trace with the seeded look-ahead error of the module docstring."""

    name = "noisy"

    def __init__(self, cycle: Any, horizon_steps: int, *, seed: int, sigma_kmh_at_15s: float, rho: float):
        self.cycle = cycle
        self.horizon_steps = h = int(horizon_steps)
        self.seed = int(seed)
        self.sigma_kmh_at_15s = float(sigma_kmh_at_15s)
        self.rho = float(rho)
        v = np.asarray(cycle.speed_m_s, dtype=np.float64)
        n = v.size  # steps k = 0 .. n-1 have a preview row (k = n-1: all beyond the end)
        dt = np.diff(np.asarray(cycle.time_s, dtype=np.float64))
        self.time_step_s = float(np.median(dt)) if dt.size else 1.0
        rows = np.zeros((n, h))
        for k in range(n):  # the trace's windows (the same as `perfect`)
            lo, hi = k + 1, min(k + 1 + h, n)
            if hi > lo:
                rows[k, :hi - lo] = v[lo:hi]
        if self.sigma_kmh_at_15s > 0.0:
            w = math.sqrt(max(1.0 - self.rho * self.rho, 0.0))
            e = np.empty(n)
            inside = np.arange(n)[:, None] + np.arange(1, h + 1)[None, :] <= n - 1
            for i in range(h):
                z = np.random.default_rng([self.seed, i + 1]).standard_normal(n)
                e = z if i == 0 else self.rho * e + w * z
                sigma_m_s = self.sigma_kmh_at_15s * math.sqrt((i + 1) * self.time_step_s / REFERENCE_LOOKAHEAD_S) / 3.6
                col = rows[:, i] + sigma_m_s * e
                rows[:, i] = np.where(inside[:, i], np.maximum(col, 0.0), 0.0)
        self._rows = rows

    def predict(self, k: int) -> np.ndarray:
        """float64 (H,): the noisy preview [m/s] of step ``k`` (0 beyond the drive's end)."""
        if k < 0:
            raise StrategyError(f"noisy preview: step {k} < 0")
        if k >= self._rows.shape[0]:
            return np.zeros(self.horizon_steps)
        return self._rows[k].copy()


def make(cycle: Any, horizon_steps: int, *, seed: int = 0, sigma_kmh_at_15s: float = 4.0, rho: float = RHO,
         **options: Any) -> NoisyPreview:
    """The noisy preview of ``cycle`` (module docstring).

    Parameters
    ----------
    cycle : mhems.cycles.Cycle
    horizon_steps : int
        H.
    seed : int
        Seeds the error; the same seed gives the same previews.
    sigma_kmh_at_15s : float
        Standard deviation of the error 15 s ahead [km/h], >= 0 (0: the perfect preview).
    rho : float
        Correlation of consecutive look-ahead errors, in [0, 1).

    Raises
    ------
    StrategyError
        An unknown option or a value out of range, naming it.
    """
    if options:
        raise StrategyError(f"noisy preview: unknown option {sorted(options)[0]!r} "
                            f"(it takes: seed, sigma_kmh_at_15s, rho)")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise StrategyError(f"noisy preview: seed must be an integer >= 0, got {short_repr(seed)}")
    try:
        sig, r = float(sigma_kmh_at_15s), float(rho)
    except (TypeError, ValueError):
        raise StrategyError(f"noisy preview: sigma_kmh_at_15s and rho must be numbers, got "
                            f"{short_repr(sigma_kmh_at_15s)}, {short_repr(rho)}") from None
    if not (math.isfinite(sig) and 0.0 <= sig <= MAX_SIGMA_KMH):
        raise StrategyError(f"noisy preview: sigma_kmh_at_15s must be in [0, {MAX_SIGMA_KMH:g}] km/h, "
                            f"got {short_repr(sigma_kmh_at_15s)}")
    if not (math.isfinite(r) and 0.0 <= r < 1.0):
        raise StrategyError(f"noisy preview: rho must be in [0, 1), got {short_repr(rho)}")
    return NoisyPreview(cycle, horizon_steps, seed=int(seed), sigma_kmh_at_15s=sig, rho=r)


__all__ = ["NoisyPreview", "RHO", "make"]
