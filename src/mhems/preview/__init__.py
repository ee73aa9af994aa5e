"""Route preview providers: what an EMS may know of the next H seconds of the drive.

A provider is made for one drive (the trace the driver follows) and a horizon of H steps,
and answers each step k with the predicted speed [m/s] at the sample times
t_{k+1}, ..., t_{k+H} (``predict(k)``, float64 of length H)::

    from mhems.preview import make_provider
    p = make_provider("perfect", cycle, horizon_steps=15)
    p.predict(k)          # ndarray (15,): v(t_{k+1}) .. v(t_{k+15}) [m/s]

Together with the present step's demand (the reference of step k, which every EMS has) a
preview of H samples fixes the demand of steps k .. k+H-1: H seconds of look-ahead. Beyond
the end of the drive a provider predicts standstill (0 m/s). A provider sees the drive up
to t_k (the car's own past: speed and distance travelled) and, by its kind, more:

* ``perfect``: the trace itself (a test bench, a bus line, a daily commute);
* ``noisy``: the trace plus a seeded error that grows with the look-ahead time;
* ``route``: a navigation map: the stops and each segment's cruise speed (``mhems route``);
* ``markov``: a forecast from the present demand and the Markov chain of an SDP file.

Registered in ``PROVIDERS`` (name -> "module:factory"); an unknown name is an error listing
them. Adding one: a module here with ``make(cycle, horizon_steps, **options) -> Provider``.
"""

from __future__ import annotations

import importlib
import math
from typing import Any, Protocol

import numpy as np

from mhems.errors import StrategyError

#: name -> "module:factory"; the factory is ``make(cycle, horizon_steps, **options)``.
PROVIDERS: dict[str, str] = {
    "perfect": "mhems.preview.perfect:make",
    "noisy": "mhems.preview.noisy:make",
    "route": "mhems.preview.route:make",
    "markov": "mhems.preview.markov:make",
}

#: The longest preview horizon accepted [steps]: a window DP per step beyond this is not
#: real time, and a message of this many float64 stays small.
MAX_HORIZON_STEPS = 120

#: Look-ahead times [s] at which the forecast error is reported (``preview_rmse_kmh``).
RMSE_LOOKAHEADS_S = (1, 5, 10, 15, 20)


class Provider(Protocol):
    """What every preview provider offers."""

    #: the registry name
    name: str
    #: H: the number of predicted samples per step
    horizon_steps: int

    def predict(self, k: int) -> np.ndarray:
        """float64 (H,): the predicted speed [m/s] at t_{k+1} .. t_{k+H}."""


def provider_names() -> tuple[str, ...]:
    return tuple(PROVIDERS)


def check_provider_name(name: str) -> str:
    """``name`` if it is registered; else StrategyError listing the known names."""
    if name not in PROVIDERS:
        raise StrategyError(f"unknown preview {name!r}; known: {', '.join(PROVIDERS)}")
    return name


def horizon_steps_of(horizon_s: Any, time_step_s: float) -> int:
    """The horizon ``horizon_s`` [s] as a whole number of steps in 1 .. MAX_HORIZON_STEPS.

    Raises
    ------
    StrategyError
        Not a finite number, not a whole number of steps, or out of range.
    """
    try:
        h = float(horizon_s)
    except (TypeError, ValueError):
        raise StrategyError(f"--horizon: {horizon_s!r} is not a number of seconds") from None
    n = h / float(time_step_s)
    if not math.isfinite(n) or abs(n - round(n)) > 1e-9 or not 1 <= round(n) <= MAX_HORIZON_STEPS:
        raise StrategyError(f"--horizon: {horizon_s!r} s must be a whole number of {time_step_s:g} s steps "
                            f"in 1 .. {MAX_HORIZON_STEPS}")
    return int(round(n))


def make_provider(name: str, cycle: Any, horizon_steps: int, **options: Any) -> Provider:
    """The provider ``name`` for the drive ``cycle`` with ``horizon_steps`` samples per step.

    Raises
    ------
    StrategyError
        An unknown name or option, a horizon out of range, or missing inputs.
    """
    module, factory = PROVIDERS[check_provider_name(name)].split(":")
    if isinstance(horizon_steps, bool) or not isinstance(horizon_steps, (int, np.integer)) \
            or not 1 <= int(horizon_steps) <= MAX_HORIZON_STEPS:
        raise StrategyError(f"preview horizon must be 1 .. {MAX_HORIZON_STEPS} steps, got {horizon_steps!r}")
    return getattr(importlib.import_module(module), factory)(cycle, int(horizon_steps), **options)


def check_preview(speeds_m_s: Any, horizon_steps: int) -> np.ndarray | None:
    """The preview as float64 (H,) if it is one: the right length, finite, >= 0 and below
    100 m/s; else None (the EMS then decides without it and counts the step)."""
    try:
        arr = np.asarray(speeds_m_s, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if arr.ndim != 1 or arr.shape[0] != horizon_steps or not np.all(np.isfinite(arr)):
        return None
    if np.any(arr < 0.0) or np.any(arr > 100.0):
        return None
    return arr


def trace_window(cycle: Any, k: int, horizon_steps: int) -> np.ndarray:
    """The trace's own speed [m/s] at t_{k+1} .. t_{k+H}, 0 beyond the drive's end."""
    v = cycle.speed_m_s
    out = np.zeros(horizon_steps)
    lo, hi = k + 1, min(k + 1 + horizon_steps, v.shape[0])
    if hi > lo:
        out[:hi - lo] = v[lo:hi]
    return out


__all__ = ["MAX_HORIZON_STEPS", "PROVIDERS", "Provider", "RMSE_LOOKAHEADS_S", "check_preview",
           "check_provider_name", "horizon_steps_of", "make_provider", "provider_names", "trace_window"]
