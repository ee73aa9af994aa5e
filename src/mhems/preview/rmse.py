"""The forecast error of a preview provider: RMSE [km/h] per look-ahead time.

For a look-ahead of i steps (i dt seconds), over every step k of the drive whose sample
t_{k+i} exists (k + i <= n, n the last sample)::

    RMSE(i) = sqrt( mean_k (predict(k)[i-1] - v(t_{k+i}))^2 )      x 3.6 -> km/h

so the standstill at the end of a drive, which every provider predicts as 0, is not
counted. Reported as ``{"1": x, "5": ..., "20": ...}`` (keys: the look-ahead in seconds),
the ``preview_rmse_kmh`` of the evaluate JSON; a look-ahead longer than the drive gives
None.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import numpy as np

from mhems.errors import StrategyError, short_repr
from mhems.preview import RMSE_LOOKAHEADS_S


def preview_rmse_kmh(provider: Any, cycle: Any,
                     lookaheads_s: Sequence[float] = RMSE_LOOKAHEADS_S) -> dict[str, float | None]:
    """RMS error [km/h] of ``provider``'s previews of ``cycle`` at each look-ahead time.

    Parameters
    ----------
    provider : Provider or callable
        A provider made for ``cycle`` (with ``horizon_steps`` >= the longest look-ahead in
        steps), or a factory ``f(cycle, horizon_steps) -> Provider``, called with that
        longest look-ahead.
    cycle : mhems.cycles.Cycle
        The drive the previews are of (its samples are the truth).
    lookaheads_s : sequence of float
        Look-ahead times [s], each a whole number >= 1 of the cycle's time step.

    Returns
    -------
    dict
        ``{"<seconds>": rmse_kmh or None}`` in the order given (the key as ``%g``).

    Raises
    ------
    StrategyError
        A look-ahead that is not a whole number of steps >= 1, or a provider whose horizon
        is shorter than the longest look-ahead.
    """
    t = np.asarray(cycle.time_s, dtype=np.float64)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    steps = []
    for la in lookaheads_s:
        try:
            n = float(la) / dt
        except (TypeError, ValueError):
            n = math.nan
        if not math.isfinite(n) or abs(n - round(n)) > 1e-9 or round(n) < 1:
            raise StrategyError(f"preview RMSE: look-ahead {short_repr(la)} s is not a whole number >= 1 of "
                                f"{dt:g} s steps")
        steps.append(int(round(n)))
    if not steps:
        return {}
    h_max = max(steps)
    if not hasattr(provider, "predict"):
        provider = _call(provider, cycle, h_max)
    if int(provider.horizon_steps) < h_max:
        raise StrategyError(f"preview RMSE: provider {getattr(provider, 'name', '?')!r} has a horizon of "
                            f"{provider.horizon_steps} steps, the look-ahead needs {h_max}")
    v = np.asarray(cycle.speed_m_s, dtype=np.float64)
    last = v.size - 1
    n_k = max(last, 0)  # steps k = 0 .. last-1 have at least t_{k+1}
    pred = np.empty((n_k, h_max))
    for k in range(n_k):
        pred[k] = provider.predict(k)[:h_max]
    out: dict[str, float | None] = {}
    for la, i in zip(lookaheads_s, steps):
        m = last - i + 1  # k = 0 .. last - i
        key = f"{float(la):g}"
        if m <= 0:
            out[key] = None
            continue
        err = pred[:m, i - 1] - v[i:i + m]
        out[key] = float(math.sqrt(float(np.mean(err * err)))) * 3.6
    return out


def _call(factory: Callable[..., Any], cycle: Any, horizon_steps: int) -> Any:
    if not callable(factory):
        raise StrategyError(f"preview RMSE: {type(factory).__name__} is neither a provider nor a factory")
    return factory(cycle, horizon_steps)


__all__ = ["preview_rmse_kmh"]
