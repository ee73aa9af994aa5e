"""The plant's loop without ROS: fallback rule, deadline accounting, the guarded step, counters.

:class:`PlantLoop` holds what ``PlantNode`` does per step that is not ROS: the references and
commands received (by step), the rule that says which command the plant applies (the EMS's,
or the fallback when it is missing, late, stale or malformed), the step through the plant's
guard (``mhems.model.override.GuardedPlant``, the offline simulation's object), and the
counters and latency statistics that go into ``EmulationStats`` (:class:`PlantStats`, plain
values: the node converts them to the message). :class:`RealtimeSchedule` is the wall-clock
schedule of the real-time clock mode. The waiting (for a command, a reference, a tick) and
every message stay in the node.

Times are seconds of one monotonic clock (``clock``, ``time.perf_counter`` by default): the
node stamps arrivals and publications with it, the statistics read it.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

from mhems.drivability import DrivabilityCounter
from mhems.model import SIGNALS
from mhems.model.override import GuardedPlant, GuardedStep, Override
from mhems_ros.core.node_config import ENGINE_COMMAND, FallbackRule
from mhems_ros.core.timing import percentile

_FUEL_SLOT = SIGNALS.index("fuel_g")
#: published-time entries kept behind the current step (a late command's latency needs its own)
_PUB_TIME_KEEP_STEPS = 8


class Reference:
    """The reference (driver demand) of one step, as the player sends it."""

    __slots__ = ("step", "n_steps", "time_s", "speed_m_s", "accel_m_s2", "last")

    def __init__(self, step: int, n_steps: int, time_s: float, speed_m_s: float, accel_m_s2: float,
                 last: bool = False) -> None:
        self.step = int(step)
        self.n_steps = int(n_steps)
        self.time_s = float(time_s)
        self.speed_m_s = float(speed_m_s)
        self.accel_m_s2 = float(accel_m_s2)
        self.last = bool(last)


class StepTaken(NamedTuple):
    """What :meth:`PlantLoop.advance` did with step ``step`` (for the node's state and logs)."""

    #: the step taken (k; the plant is now at k + 1)
    step: int
    #: the command given to the guard (the EMS's, or the fallback's)
    command: tuple[int, float]
    #: the guard's result (applied mode / sigma, override, x_next, ...)
    result: GuardedStep
    #: the model signals of the step (``mhems.model.SIGNALS`` order)
    signals: list[float]
    #: True when the fallback was applied
    fallback: bool
    #: fuel of the step [g]
    fuel_step_g: float
    #: the EMS command refused as malformed (mode outside 1..3, sigma outside [0, 1] or NaN), else None
    invalid: tuple[int, float] | None


@dataclass
class PlantStats:
    """The plant's fields of ``EmulationStats`` (the EMS's fields stay 0 in the plant's)."""

    time_s: float  # sim time of the plant's step, for the header stamp [s]
    steps: int
    n_steps: int
    rtf: float
    latency_ms_p50: float
    latency_ms_p99: float
    latency_ms_max: float
    deadline_misses: int
    fallback_steps: int
    infeasible_steps: int
    policy_swaps: int
    fuel_g: float
    engine_starts: int
    engine_starts_per_km: float
    mode_switches: int
    min_engine_on_s: float
    min_engine_off_s: float
    overrides_sigma: int
    overrides_engine: int
    overrides_starter: int
    overrides_trace_miss: int
    trace_miss_s: float
    trace_miss_max_deficit_kmh: float
    trace_miss_distance_short_m: float
    finished: bool


def valid_command(mode: int, sigma: float) -> bool:
    """True for a command the plant may apply: mode 1..3, sigma in [0, 1] (NaN is not)."""
    return mode in (1, 2, 3) and 0.0 <= sigma <= 1.0


def miss_worth_logging(count: int) -> bool:
    """Log the first five deadline misses, then every hundredth (a slow EMS must not flood)."""
    return count <= 5 or count % 100 == 0


class PlantLoop:
    """The plant's run: state, received references and commands, fallback, counters.

    Parameters
    ----------
    params : PlantParams
        The plant parameters with the run's powertrain.
    x0 : State
        The initial state x(0).
    fallback : FallbackRule
        The fallback rule (may be changed while running: :attr:`fallback`).
    clock : callable, optional
        The monotonic clock [s] of arrivals, publications and the achieved rtf.
    """

    def __init__(self, params: Any, x0: Any, fallback: FallbackRule,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        # the plant with its guard; compiled and loaded here, not in the loop
        self.plant = GuardedPlant(params)
        self.dt_s = float(params.simulation.time_step_s)
        self.fallback = FallbackRule(fallback)
        self.clock = clock
        self.x0 = x0
        self.refs: dict[int, Reference] = {}
        self.cycle: tuple[str, str] | None = None  # (name, sha256) of the reference
        self.n_steps = 0
        self.cmds: dict[int, tuple[int, float, float]] = {}  # step -> (mode, sigma, arrival)
        self.pub_time: dict[int, float] = {}  # step -> when x(k) was published
        self.latency_ms: list[float] = []
        self.last_cmd: tuple[int, float] | None = None
        self.k = 0
        self.x = x0
        self.fuel_g = 0.0
        self.drivability = DrivabilityCounter(x0.mode_prev, self.dt_s)  # engine starts, mode switches
        self.speed_actual_m_s = 0.0  # the car's speed at t_k (set from the reference of step 0)
        self.deadline_misses = 0
        self.fallback_steps = 0
        self.infeasible_steps = 0  # commanded controls infeasible at the state (each overridden)
        self.invalid_commands = 0  # commands with a mode outside 1..3 or sigma outside [0, 1] / NaN
        self.stale_commands = 0  # for a step already taken, or a second one for a step
        self.reference_stalls = 0  # steps whose reference was not there when needed
        self.overruns = 0  # real time: fell more than a period behind the schedule
        self.publish_failures = 0  # real time: samples that found the writer history full
        self.t_start = 0.0
        self.t0_sim = 0.0
        self.t_end: float | None = None
        self._swaps = 0
        self._swap_lock = threading.Lock()  # counted by the node's event thread

    # --- inputs ---------------------------------------------------------------------------
    def on_reference(self, cycle_name: str, cycle_sha256: str, ref: Reference) -> bool:
        """Keep the reference of a step; the first one fixes the run's cycle and n_steps.

        Returns False (ignored) for a reference of another cycle than the first one's.
        """
        if self.cycle is None:
            self.cycle = (cycle_name, cycle_sha256)
            self.n_steps = ref.n_steps
        elif cycle_sha256 != self.cycle[1]:
            return False
        if ref.step >= self.k:
            self.refs[ref.step] = ref
        return True

    def on_command(self, k: int, mode: int, sigma: float, arrival: float) -> None:
        """Keep the EMS's command of step ``k`` that arrived at ``arrival`` (clock s).

        A command for a step already taken, or a second one for a step, is stale: counted and
        dropped (its latency still counts if it is the first answer to that state). The
        command of step 0 ends the start handshake: its latency is not counted.
        """
        if k < self.k or k in self.cmds:
            self.stale_commands += 1
            if k in self.pub_time and k not in self.cmds:
                self.latency_ms.append((arrival - self.pub_time[k]) * 1e3)
            return
        self.cmds[k] = (mode, sigma, arrival)
        t_pub = self.pub_time.get(k)
        if t_pub is not None and k > 0:
            self.latency_ms.append((arrival - t_pub) * 1e3)

    def count_swap(self) -> None:
        """An accepted policy swap (``PolicyEvent``; any thread)."""
        with self._swap_lock:
            self._swaps += 1

    @property
    def policy_swaps(self) -> int:
        with self._swap_lock:
            return self._swaps

    # --- start ----------------------------------------------------------------------------
    def start(self) -> Reference:
        """Set up the run on the reference of step 0 (which must be there); returns it."""
        ref0 = self.refs[0]
        self.t0_sim = ref0.time_s
        self.plant.reset()
        self.speed_actual_m_s = self.plant.demand(ref0.speed_m_s, ref0.accel_m_s2)[2]  # the trace's at t_0
        return ref0

    def start_clock(self) -> float:
        """The run's wall time starts now (after the start handshake); returns that time."""
        self.t_start = self.clock()
        return self.t_start

    def mark_published(self, k: int) -> None:
        """x(k) goes out now: the EMS's latency and real-time deadline count from here."""
        self.pub_time[k] = self.clock()

    def time_of(self, k: int) -> float:
        """Sim time t_k [s]."""
        return self.t0_sim + k * self.dt_s

    # --- which command: the fallback rule and the deadline accounting -------------------------
    def fallback_command(self, ref: Reference) -> tuple[int, float]:
        """The fallback for the current state: ``hold-last`` the last applied command if the
        plant finds it feasible now, else (and for ``engine``) engine driving."""
        if self.fallback is FallbackRule.HOLD_LAST and self.last_cmd is not None:
            if self.plant.feasible(self.x, self.last_cmd, ref.speed_m_s, ref.accel_m_s2):
                return self.last_cmd
        return ENGINE_COMMAND  # if infeasible too, the guard overrides it like any command

    def has_command(self, k: int) -> bool:
        return k in self.cmds

    def lockstep_command(self, k: int) -> tuple[int, float] | None:
        """Lockstep: the command of step ``k``, or None -- a deadline miss, counted (the
        node waited ``command_timeout_s`` or the EMS is gone)."""
        c = self.cmds.get(k)
        if c is None:
            self.deadline_misses += 1
            return None
        return c[0], c[1]

    def realtime_command(self, k: int, deadline: float) -> tuple[tuple[int, float] | None, str]:
        """Real time: (the command of step ``k``, "") if it arrived by ``deadline`` (clock s);
        else (None, "late" or "missing") -- a deadline miss, counted."""
        c = self.cmds.get(k)
        if c is not None and c[2] <= deadline:
            return (c[0], c[1]), ""
        self.deadline_misses += 1
        return None, "late" if c is not None else "missing"

    # --- the step -----------------------------------------------------------------------------
    def advance(self, cmd: tuple[int, float] | None, ref: Reference) -> StepTaken:
        """Take step k with ``cmd`` (None or malformed: the fallback) on ``ref``; k becomes k + 1."""
        invalid = None
        if cmd is not None and not valid_command(cmd[0], cmd[1]):
            self.invalid_commands += 1
            invalid, cmd = cmd, None
        fb = cmd is None
        if fb:
            cmd = self.fallback_command(ref)
            self.fallback_steps += 1
        r = self.plant.step(self.x, cmd, ref.speed_m_s, ref.accel_m_s2)
        if r.infeasible:
            self.infeasible_steps += 1
        self.drivability.update(r.mode, ref.speed_m_s)  # the reference's distance, as offline
        sig = self.plant.signals.tolist()
        fuel = sig[_FUEL_SLOT]
        self.fuel_g += fuel
        self.x = r.x_next
        self.speed_actual_m_s = r.speed_end_m_s
        self.last_cmd = cmd
        k = self.k
        self.cmds.pop(k, None)
        self.pub_time.pop(k - _PUB_TIME_KEEP_STEPS, None)
        self.refs.pop(k, None)
        self.k = k + 1
        if self.k >= self.n_steps:
            self.t_end = self.clock()
        return StepTaken(k, cmd, r, sig, fb, fuel, invalid)

    # --- statistics ---------------------------------------------------------------------------
    def stats(self, finished: bool) -> PlantStats:
        """The statistics so far (``finished``: the final ones)."""
        end = self.t_end if self.t_end is not None else self.clock()
        wall = end - self.t_start
        lat = sorted(self.latency_ms)
        d = self.drivability.summary()
        counts = self.plant.counts
        miss = self.plant.trace_miss()
        return PlantStats(
            time_s=self.time_of(self.k), steps=self.k, n_steps=self.n_steps,
            rtf=self.k * self.dt_s / wall if wall > 0 and self.k else 0.0,
            latency_ms_p50=percentile(lat, 50), latency_ms_p99=percentile(lat, 99),
            latency_ms_max=lat[-1] if lat else 0.0,
            deadline_misses=self.deadline_misses, fallback_steps=self.fallback_steps,
            infeasible_steps=self.infeasible_steps, policy_swaps=self.policy_swaps, fuel_g=self.fuel_g,
            engine_starts=d["engine_starts"], engine_starts_per_km=d["engine_starts_per_km"] or 0.0,
            mode_switches=d["mode_switches"],
            min_engine_on_s=math.nan if d["min_engine_on_s"] is None else d["min_engine_on_s"],
            min_engine_off_s=math.nan if d["min_engine_off_s"] is None else d["min_engine_off_s"],
            overrides_sigma=counts[Override.sigma], overrides_engine=counts[Override.engine],
            overrides_starter=counts[Override.starter], overrides_trace_miss=counts[Override.trace_miss],
            trace_miss_s=miss["seconds"], trace_miss_max_deficit_kmh=miss["max_speed_deficit_kmh"],
            trace_miss_distance_short_m=miss["distance_short_m"], finished=finished)


class RealtimeSchedule:
    """The real-time clock mode's schedule: the step k -> k+1 is taken at tick k+1, tick k at
    ``base_t + (k - base_k) * period`` with period = dt / rtf (clock s).

    Parameters
    ----------
    dt_s : float
        The plant's time step [s].
    rtf : float
        Real-time factor (cycle s per wall s).
    t_start : float
        Tick 0 (the end of the start handshake) [clock s].
    """

    __slots__ = ("dt_s", "period", "base_t", "base_k")

    def __init__(self, dt_s: float, rtf: float, t_start: float) -> None:
        self.dt_s = float(dt_s)
        self.period = self.dt_s / rtf
        self.base_t, self.base_k = t_start, 0

    def set_rtf(self, rtf: float, k: int, t_pub: float) -> None:
        """A new rtf from step ``k`` on, whose state went out at ``t_pub``."""
        self.period = self.dt_s / rtf
        self.base_t, self.base_k = t_pub, k

    def tick(self, k: int) -> float:
        """Tick k [clock s]."""
        return self.base_t + (k - self.base_k) * self.period

    def deadline(self, k: int, t_pub: float | None, fraction: float) -> float:
        """When the command of step k must have arrived: ``fraction`` of a period after x(k)
        went out (a plant that published late, held up by the machine, does not shorten the
        EMS's time) or after tick k, whichever is later."""
        tick_k = self.tick(k)
        return max(tick_k, tick_k if t_pub is None else t_pub) + fraction * self.period

    def overran(self, now: float, tick_next: float, k_next: int, t_pub_next: float) -> bool:
        """After a step due at ``tick_next``: True (and the schedule re-based on x(k_next)'s
        publication) if the plant fell more than a period behind -- re-base rather than burst."""
        if now - tick_next > self.period:
            self.base_t, self.base_k = t_pub_next, k_next
            return True
        return False


__all__ = ["PlantLoop", "PlantStats", "RealtimeSchedule", "Reference", "StepTaken", "miss_worth_logging",
           "valid_command"]
