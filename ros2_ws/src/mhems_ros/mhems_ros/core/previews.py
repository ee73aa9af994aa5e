"""The route preview of a run, without rclpy: the provider's options from the node
parameters (``provider_options``), the previews recorded in a bag (``previews_from_bag``,
what ``emulate --replay`` feeds), and the offline controller that hands a strategy its
preview before each decision (``PreviewedController``, the launcher's ``offline_fuel_g``).

The cycle player publishes one ``RoutePreview`` per step (``mhems.preview``: the predicted
speed at t_{k+1} .. t_{k+H}); the EMS hands the preview of step k to a strategy that reads
one (``needs_preview``: ``mpc``) before it decides step k.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mhems.bag.errors import BagError
from mhems.names import TOPIC_PREVIEW

#: strategies that read a route preview (``needs_preview``), and the factory option that
#: takes their horizon [steps]
PREVIEW_STRATEGIES = {"mpc": "horizon_steps"}
#: the horizon [s] of a run that names none
DEFAULT_HORIZON_S = 15.0


def preview_strategy_options(name: str, horizon_steps: int) -> dict[str, Any]:
    """The ``make_strategy`` options that give strategy ``name`` its preview horizon ({} for
    a strategy that reads no preview)."""
    return {PREVIEW_STRATEGIES[name]: int(horizon_steps)} if name in PREVIEW_STRATEGIES else {}


def provider_options(seed: int | None = None, sigma_kmh: float | None = None, route_file: str = "",
                     strategy_file: str = "") -> dict[str, Any]:
    """The ``mhems.preview.make_provider`` options of what was given (None / empty: not
    given, so the provider's own default or its refusal applies): ``seed`` and
    ``sigma_kmh_at_15s`` (noisy), ``route`` (route), ``strategy_file`` (markov)."""
    out: dict[str, Any] = {}
    if seed is not None:
        out["seed"] = int(seed)
    if sigma_kmh is not None:
        out["sigma_kmh_at_15s"] = float(sigma_kmh)
    if route_file:
        out["route"] = str(route_file)
    if strategy_file:
        out["strategy_file"] = str(strategy_file)
    return out


@dataclass
class RecordedPreviews:
    """The previews recorded on ``/mhems/preview`` of a bag: step -> speeds [m/s]."""

    provider: str
    horizon_steps: int
    step_s: float
    source: str
    by_step: dict[int, np.ndarray] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.provider

    def predict(self, k: int) -> np.ndarray | None:
        """The recorded preview of step ``k``, or None (not recorded: the EMS falls back)."""
        return self.by_step.get(int(k))


def previews_from_bag(path: str | Path) -> RecordedPreviews | None:
    """The previews recorded in a bag; None when the bag has no ``/mhems/preview`` topic.

    Raises
    ------
    BagError
        The bag cannot be read, or its previews mix providers, horizons or step lengths
        (one run has one provider).
    """
    from mhems.bag.reader import read_messages, topics_and_types

    path = Path(path)
    try:
        if TOPIC_PREVIEW not in topics_and_types(path):
            return None
        by_step: dict[int, np.ndarray] = {}
        kinds: set[tuple[str, int, float]] = set()
        for _log, _pub, m in read_messages(path, TOPIC_PREVIEW):
            speeds = np.asarray(m.speed_m_s, dtype=np.float64)
            kinds.add((str(m.provider), int(speeds.shape[0]), float(m.step_s)))
            by_step.setdefault(int(m.step), speeds)
    except BagError as exc:
        raise BagError(f"replay: cannot take the previews from {path}: {exc}") from None
    if not by_step:
        return None
    if len(kinds) > 1:
        raise BagError(f"replay: {path}: {TOPIC_PREVIEW} mixes providers / horizons / step lengths: "
                       + ", ".join(f"{p} H={h} dt={d:g}" for p, h, d in sorted(kinds)))
    provider, horizon, step_s = kinds.pop()
    return RecordedPreviews(provider, horizon, step_s, str(path), by_step)


class PreviewedController:
    """``controller()`` of a preview strategy: before ``command(k, ...)``, hand it
    ``source.predict(k)`` (a provider of ``mhems.preview`` or ``RecordedPreviews``; None:
    no preview for that step, which the strategy then decides as the SDP and counts), as
    the EMS node does in the loop."""

    __slots__ = ("_command", "_set_preview", "_predict")

    def __init__(self, strategy: Any, source: Any) -> None:
        self._command = strategy.command
        self._set_preview: Callable[[int, Any], bool] = strategy.set_preview
        self._predict = source.predict if source is not None else (lambda _k: None)

    def __call__(self, k: int, state: Any, speed_m_s: float, accel_m_s2: float) -> tuple[int, float]:
        p = self._predict(k)
        if p is not None:
            self._set_preview(k, p)
        c = self._command(k, state, speed_m_s, accel_m_s2)
        return c[0], c[1]


__all__ = ["DEFAULT_HORIZON_S", "PREVIEW_STRATEGIES", "PreviewedController", "RecordedPreviews", "preview_strategy_options", "previews_from_bag",
           "provider_options"]
