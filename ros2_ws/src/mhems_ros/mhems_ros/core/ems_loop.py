"""The EMS's decision path without ROS: the active strategy, swaps, previews, decision times.

:class:`EmsLoop` holds what ``EmsNode`` does per answered state that is not ROS. Given the
plant's state x(k), the demand (v, a) of step k from the reference, and (for a strategy that
reads one) the route preview of step k, it asks the active strategy for the command. A
strategy -- every one, ``dp-policy`` included -- is built by ``mhems.strategies.make_strategy``
and wrapped in :class:`ActiveStrategy`. A new strategy is scheduled (:meth:`EmsLoop.schedule`,
from the service / parameter thread) and takes effect at the next step boundary
(:meth:`EmsLoop.begin_step`). The loop never waits for a preview, except, in lockstep, up to
``preview_wait_s`` for one that may still come; without a valid one the strategy decides the
step as the SDP and counts it (``preview_fallbacks``, summed here over swaps).

Waiting, decoding and publishing stay in the node: :meth:`EmsLoop.inputs` only says whether
step k can be answered now (:class:`Ready`) or should wait (:class:`Waiting`).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

from mhems_ros.core.timing import percentile

#: previews kept at most (the player publishes ~64 steps ahead; older ones are dropped as
#: the loop passes them)
PREVIEW_BUFFER_STEPS = 4096
#: demands kept at most before those of skipped states are dropped (a slow EMS in real time
#: answers only the newest state)
DEMAND_BUFFER_STEPS = 100_000
#: how often [s] a state waiting for its step's demand is logged
DEMAND_WAIT_LOG_S = 1.0


class ActiveStrategy:
    """A strategy the EMS runs (``mhems.strategies`` protocol) and the file it came from.

    Parameters
    ----------
    strategy : Strategy
        Made by ``make_strategy`` for the run.
    path : str
        Its file, resolved ("" for a strategy on its defaults).
    """

    __slots__ = ("name", "path", "sha256", "strategy", "command", "needs_demand", "set_preview", "policy")

    def __init__(self, strategy: Any, path: str) -> None:
        self.strategy = strategy
        self.name: str = strategy.name
        self.path = path
        self.sha256: str = strategy.sha256
        self.command = strategy.command
        self.needs_demand = bool(strategy.needs_demand)
        self.set_preview = strategy.set_preview if getattr(strategy, "needs_preview", False) else None
        #: the DP policy of ``dp-policy`` (checked against the run's cycle), else None
        self.policy = getattr(strategy, "policy", None)

    @property
    def preview_fallbacks(self) -> int:
        """Steps this strategy decided without a valid preview."""
        return int(getattr(self.strategy, "preview_fallbacks", 0))


def warm_up(active: ActiveStrategy) -> None:
    """Run a DP policy's decision once, so its compiled kernel is loaded before the loop."""
    pol = active.policy
    if pol is not None:
        active.command(0, (0.0, int(pol.mode_prev_axis[-1]), float(pol.temp_axis_c[0])), 0.0, 0.0)


class Ready(NamedTuple):
    """Step k can be answered now, on these inputs."""

    speed_m_s: float
    accel_m_s2: float
    #: the preview speeds of step k to hand over, or None (none, malformed, not read)
    speeds: Any
    #: True when a lockstep wait for the preview ran out (the node logs it)
    preview_timed_out: bool = False


class Waiting(NamedTuple):
    """Step k cannot be answered yet: ``reason`` "demand" or "preview"; ``warn``: log it now."""

    reason: str
    warn: bool = False


class Decision(NamedTuple):
    """The active strategy's answer to step k."""

    mode: int
    sigma: float
    feasible: bool
    compute_ms: float
    #: sha256 of the strategy that decided (the command carries it)
    sha256: str


@dataclass
class EmsStats:
    """The EMS's own fields of ``EmulationStats`` (``/mhems/ems_stats``)."""

    steps: int
    policy_swaps: int
    preview_fallbacks: int
    ems_decision_ms_p50: float
    ems_decision_ms_p99: float


class EmsLoop:
    """The EMS's decision path over one run.

    Parameters
    ----------
    active : ActiveStrategy
        The strategy at the start.
    dt_s : float
        The plant's time step [s]: a preview of another step length is malformed.
    preview_wait_s : float, optional
        Lockstep: how long a state may wait for a preview that may still come; 0 (real
        time): never.
    clock : callable, optional
        Clock of the decision times [s].
    monotonic : callable, optional
        Clock of the waits [s].
    """

    def __init__(self, active: ActiveStrategy, dt_s: float, preview_wait_s: float = 0.0,
                 clock: Callable[[], float] = time.perf_counter,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        self.active = active
        self.dt_s = float(dt_s)
        self.preview_wait_s = float(preview_wait_s)
        self.clock = clock
        self.monotonic = monotonic
        self.lock = threading.Lock()  # the swap's thread and the loop
        self._pending: ActiveStrategy | None = None
        self._last_step = -1  # the step answered last (or being answered)
        self.swaps = 0
        self.commands = 0
        self.infeasible_decisions = 0
        self.decision_ms: list[float] = []
        self._fallbacks_before = 0  # preview_fallbacks of the strategies swapped out
        self.demand: dict[int, tuple[float, float]] = {}  # step -> (v, a)
        self.previews: dict[int, Any] = {}  # step -> speeds float64 (H,), or None (malformed)
        self.preview_last_step = -1  # the newest step a preview arrived for
        self._waiting_since = 0.0  # when a state started waiting for its step's demand
        self._preview_deadline = 0.0  # lockstep: until when a state may wait for its preview

    # --- inputs ---------------------------------------------------------------------------
    def add_demand(self, k: int, speed_m_s: float, accel_m_s2: float) -> None:
        """The demand (v, a) of step ``k`` (from its reference)."""
        self.demand[int(k)] = (speed_m_s, accel_m_s2)

    def add_preview(self, k: int, step_s: float, speeds: Any) -> None:
        """The preview of step ``k``; one of another step length is kept as malformed (None)."""
        k = int(k)
        self.previews[k] = speeds if abs(float(step_s) - self.dt_s) <= 1e-9 else None
        if k > self.preview_last_step:
            self.preview_last_step = k

    # --- swaps ----------------------------------------------------------------------------
    def next_step(self) -> int:
        """The step a strategy scheduled now takes effect at (any thread)."""
        with self.lock:
            return self._last_step + 1

    def schedule(self, new: ActiveStrategy) -> tuple[int, ActiveStrategy | None]:
        """Make ``new`` take effect at the next step boundary (any thread).

        Returns (that step, the strategy it supersedes: scheduled before and not yet in effect,
        or None).
        """
        with self.lock:
            old, self._pending = self._pending, new
            return self._last_step + 1, old

    def begin_step(self, k: int) -> ActiveStrategy | None:
        """The loop starts answering step ``k``: a scheduled strategy takes effect now.

        Returns the strategy swapped in, or None.
        """
        with self.lock:
            pending, self._pending = self._pending, None
            self._last_step = k
        if pending is None:
            return None
        self._fallbacks_before += self.active.preview_fallbacks
        self.active = pending
        self.swaps += 1
        return pending

    @property
    def preview_fallbacks(self) -> int:
        """Steps decided without a valid preview, over every strategy the run has had."""
        return self._fallbacks_before + self.active.preview_fallbacks

    # --- the decision -----------------------------------------------------------------------
    def inputs(self, k: int) -> Ready | Waiting:
        """What step ``k`` is answered on, or why it waits.

        A strategy that uses the demand waits for the step's reference (the player publishes
        ahead, so this is rare); another one gets (0, 0). A preview strategy gets the preview
        of step k if there is one; it waits for it only in lockstep (``preview_wait_s`` > 0),
        while none of a later step has come (previews arrive in step order), and at most
        ``preview_wait_s``.
        """
        active = self.active
        va = self.demand.get(k)
        if va is None:
            if active.needs_demand:
                now = self.monotonic()
                if self._waiting_since == 0.0:
                    self._waiting_since = now
                elif now - self._waiting_since > DEMAND_WAIT_LOG_S:
                    self._waiting_since = now
                    return Waiting("demand", True)
                return Waiting("demand")
            va = (0.0, 0.0)
        self._waiting_since = 0.0
        speeds = None
        timed_out = False
        if active.set_preview is not None:
            speeds = self.previews.pop(k, None)
            if speeds is None and self.preview_wait_s > 0.0 and self.preview_last_step < k:
                now = self.monotonic()
                if self._preview_deadline == 0.0:
                    self._preview_deadline = now + self.preview_wait_s
                if now < self._preview_deadline:
                    return Waiting("preview")
                timed_out = True
        self._preview_deadline = 0.0
        self.demand.pop(k, None)
        self._prune(k)
        return Ready(va[0], va[1], speeds, timed_out)

    def _prune(self, k: int) -> None:
        demand, previews = self.demand, self.previews
        if len(demand) > DEMAND_BUFFER_STEPS:  # states skipped (a slow EMS in real time) left theirs behind
            for old in [s for s in demand if s < k]:
                del demand[old]
        if len(previews) > PREVIEW_BUFFER_STEPS:
            for old in sorted(previews)[:len(previews) - PREVIEW_BUFFER_STEPS // 2]:
                del previews[old]

    def decide(self, k: int, rotor_energy_j: float, mode_prev: int, temp_c: float, ready: Ready) -> Decision:
        """The active strategy's command for step ``k`` at x(k) = (E_r [J], phi_pre, theta_p
        [degC]) on ``ready``; the time it took (preview hand-over + strategy) is kept.

        Raises
        ------
        MhemsError
            From the strategy (e.g. a step beyond a DP policy's map): no command for this step.
        """
        active = self.active
        t0 = self.clock()
        if ready.speeds is not None:
            active.set_preview(k, ready.speeds)  # a bad one is refused there: the step is counted
        mode, sigma, feasible = active.command(k, (rotor_energy_j, mode_prev, temp_c), ready.speed_m_s,
                                               ready.accel_m_s2)
        compute_ms = (self.clock() - t0) * 1e3
        self.decision_ms.append(compute_ms)
        if not feasible:
            self.infeasible_decisions += 1
        return Decision(mode, sigma, feasible, compute_ms, active.sha256)

    def sent(self) -> None:
        """A command went out."""
        self.commands += 1

    def stats(self) -> EmsStats:
        """The EMS's statistics so far."""
        t = sorted(self.decision_ms)
        return EmsStats(self.commands, self.swaps, self.preview_fallbacks, percentile(t, 50.0), percentile(t, 99.0))


__all__ = ["ActiveStrategy", "DEMAND_BUFFER_STEPS", "Decision", "EmsLoop", "EmsStats", "PREVIEW_BUFFER_STEPS", "Ready",
           "Waiting", "warm_up"]
