"""Plant simulator node: integrates the plant (``mhems.model.step``) with the EMS commands.

Holds x = (E_r, phi_pre, theta_p) and the fuel so far, starting from the setting's initial
state. For each step k it publishes ``PlantState`` x(k) (with the power flows of the step
k-1 -> k) on ``/mhems/state`` and ``/clock`` = t_k, waits for the ``EmsCommand`` of step k
on ``/mhems/command``, takes the step with the reference (v_k, a_k) of ``/mhems/reference``
and repeats. ``EmulationStats`` go to ``/mhems/stats`` every ``stats_period_s`` and at the
end (finished = true, latched).

Clock modes (``clock_mode``):

* ``lockstep``: each step waits for the command of exactly that step (matched on the step
  index), as fast as the nodes allow. After ``command_timeout_s`` -- or at once while no
  live EMS publisher is matched (liveliness lost, e.g. the EMS was killed) -- the fallback
  is applied and counted as a deadline miss.
* ``realtime``: the step k -> k+1 is taken at wall tick k+1 of a schedule with period
  dt / rtf. The command of step k must arrive within ``deadline_fraction`` of the period
  after tick k; otherwise it is a deadline miss and the fallback is applied.

Fallback (``fallback``): ``hold-last`` = the last applied command if ``step`` finds it
feasible for the current state, else engine driving (3, 0); ``engine`` = (3, 0).

The plant's guard (``mhems.model.override.GuardedPlant``, the same object as the offline
simulation's): a command (the EMS's or the fallback) that is infeasible at the plant's state
is overridden by the cheapest feasible action (another sigma, engine driving, a starter
start, or full power with a trace miss whose shortfall is carried); each step's override is
in ``PlantState.override``, the counts and the trace miss in ``EmulationStats``.

Run on its own: ``python -m mhems_ros.plant_node --ros-args -p setting:=hybrid-cold
-p clock_mode:=lockstep`` (or the console script ``mhems_plant``).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from typing import Any

from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock

from mhems.drivability import DrivabilityCounter
from mhems.model import SIGNALS
from mhems.model.override import GuardedPlant, Override
from mhems.names import (
    CLOCK_MODES, NODE_PLANT, RUN_TOPICS, TOPIC_CLOCK, TOPIC_COMMAND, TOPIC_POLICY_EVENTS, TOPIC_REFERENCE,
    TOPIC_STATE, TOPIC_STATS,
)
from mhems.params import load_plant_params
from mhems.settings import get_setting
from mhems_interfaces.msg import DriveReference, EmsCommand, EmulationStats, PlantState, PolicyEvent
from mhems_ros.cdr import FlatCodec
from mhems_ros.node_config import ENGINE_COMMAND, FALLBACK_RULES, FallbackRule, load_node_config
from mhems_ros.parameters import P_BOOL, P_DOUBLE, P_INT, P_STR, accept, check_choice, descriptor, reject
from mhems_ros.peers import missing_subscribers, node_list
from mhems_ros.polling import BackgroundSpinner, PolledGroup, Poller, polled_subscription
from mhems_ros.process import EXIT_PEERS, freeze_gc, run_node
from mhems_ros.qos import clock_qos, command_qos, latched_qos, reference_qos, state_qos
from mhems_ros.timing import percentile, stamp
from mhems_ros.recording import FLUSH_TIMEOUT_S, flush, keep_all, publish_or_wait

#: Model signals published under the same name in PlantState (fuel_g -> fuel_step_g;
#: penalty_g is a DP cost, not a physical flow, and is not published).
SIGNAL_FIELDS = tuple(s for s in SIGNALS if s not in ("fuel_g", "penalty_g"))
_missing = [s for s in SIGNAL_FIELDS if s not in PlantState.get_fields_and_field_types()]
assert not _missing, f"PlantState lacks model signals {_missing}"
_SIGNAL_SLOTS = tuple((name, SIGNALS.index(name)) for name in SIGNAL_FIELDS)
_FUEL_SLOT = SIGNALS.index("fuel_g")
#: PlantState fields in the order _publish_state computes them
_STATE_FIELDS = ("header.sec", "header.nanosec", "step", "n_steps", "time_s", "rotor_energy_j", "mode_prev",
                 "temp_powertrain_c", "fuel_total_g", "done", "speed_actual_m_s", "mode_applied", "sigma_applied",
                 "fallback", "infeasible", "override", "fuel_step_g", "speed_m_s", "accel_m_s2", *SIGNAL_FIELDS)
_ZERO_STEP = [0, 0.0, False, False, 0, 0.0, 0.0, 0.0] + [0.0] * len(SIGNAL_FIELDS)
assert set(_STATE_FIELDS) - {"header.sec", "header.nanosec"} | {"header"} == set(
    PlantState.get_fields_and_field_types()), "PlantState fields changed: update _STATE_FIELDS"


_SLICE_S = 0.1  # longest single wait, so liveliness and shutdown are looked at often


class _Reference:
    __slots__ = ("step", "n_steps", "time_s", "speed_m_s", "accel_m_s2", "last")

    def __init__(self, msg: Any) -> None:
        self.step = int(msg.step)
        self.n_steps = int(msg.n_steps)
        self.time_s = float(msg.time_s)
        self.speed_m_s = float(msg.speed_m_s)
        self.accel_m_s2 = float(msg.accel_m_s2)
        self.last = bool(msg.last)


class PlantNode(Node):
    """The plant simulator. Construct, then :meth:`run`; raises MhemsError or
    ParameterException on a bad configuration."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_PLANT, **kwargs)
        self._ready = False
        self.declare_parameter("nodes_file", "", descriptor(
            "node defaults YAML (empty: params/nodes.yaml)", P_STR, read_only=True))
        cfg = load_node_config(self.get_parameter("nodes_file").value)
        self.cfg = cfg
        self.add_on_set_parameters_callback(self._on_set)
        self.add_post_set_parameters_callback(self._post_set)
        d = descriptor
        self.declare_parameter("setting", "hybrid-cold", d(
            "simulation setting of params/settings.yaml (powertrain and x(0))", P_STR, read_only=True))
        self.declare_parameter("params_file", "", d(
            "plant parameter YAML (empty: params/plant.yaml)", P_STR, read_only=True))
        self.declare_parameter("clock_mode", "lockstep", d(
            "lockstep | realtime", P_STR, read_only=True, choices=CLOCK_MODES))
        self.declare_parameter("rtf", cfg.realtime.rtf, d(
            "realtime: real-time factor, cycle s per wall s", P_DOUBLE, lo=1e-3, hi=1e6))
        self.declare_parameter("deadline_fraction", cfg.realtime.deadline_fraction, d(
            "realtime: the command must arrive within this fraction of the period", P_DOUBLE, lo=0.01, hi=1.0))
        self.declare_parameter("command_timeout_s", cfg.lockstep.command_timeout_s, d(
            "lockstep: wait at most this long for a command, then apply the fallback [s]",
            P_DOUBLE, lo=1e-3, hi=3600.0))
        self.declare_parameter("fallback", cfg.fallback.rule, d(
            "fallback rule: hold-last | engine", P_STR, choices=FALLBACK_RULES))
        self.declare_parameter("stats_period_s", cfg.stats.period_s, d(
            "EmulationStats period [wall s]", P_DOUBLE, lo=1e-3, hi=3600.0))
        every = cfg.clock.lockstep_every_steps if self.get_parameter("clock_mode").value == "lockstep" \
            else cfg.clock.realtime_every_steps
        self.declare_parameter("clock_publish_every_steps", every, d(
            "/clock once per this many steps (and always at the last one); default by clock_mode "
            "from params/nodes.yaml; at most half the player's lookahead", P_INT, lo=1, hi=1000000))
        self.declare_parameter("start_timeout_s", cfg.start.timeout_s, d(
            "give up waiting for EMS, reference and wait_for_nodes after this [s]",
            P_DOUBLE, lo=0.1, hi=3600.0, read_only=True))
        self.declare_parameter("wait_for_nodes", "", d(
            "comma-separated nodes (e.g. the recorder) that must subscribe to every topic of the run "
            "before step 0", P_STR, read_only=True))
        self.declare_parameter("exit_when_done", False, d(
            "exit after the cycle (else stay until SIGINT)", P_BOOL))

        g = self.get_parameter
        self.setting = get_setting(g("setting").value)
        self.params = self.setting.plant(load_plant_params(g("params_file").value or None))
        self.x0 = self.setting.initial_state(self.params)
        # the plant with its guard (mhems.model.override); compiled and loaded here, not in the loop
        self._plant = GuardedPlant(self.params)
        self.dt_s = self.params.simulation.time_step_s
        self.clock_mode = g("clock_mode").value
        self.wait_for_nodes = node_list(g("wait_for_nodes").value)
        self.start_timeout_s = float(g("start_timeout_s").value)
        # lockstep waits for a lagging recorder (flow control), real time never does
        self._publish_wait_s = self.start_timeout_s if self.clock_mode == "lockstep" else 0.0
        self._read_runtime_params()

        # KEEP_ALL: no sample is overwritten before the recorder has it (mhems_ros.recording);
        # the statistics, latched, keep their last qos.event_depth for late joiners
        self._pub_state = self.create_publisher(PlantState, TOPIC_STATE, keep_all(state_qos(cfg)))
        self._pub_clock = self.create_publisher(Clock, TOPIC_CLOCK, keep_all(clock_qos()))
        self._pub_stats = self.create_publisher(EmulationStats, TOPIC_STATS, latched_qos(cfg.qos.event_depth))
        group = PolledGroup()
        self._sub_cmd = polled_subscription(
            self, EmsCommand, TOPIC_COMMAND, command_qos(cfg), group,
            event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False))
        self._sub_ref = polled_subscription(
            self, DriveReference, TOPIC_REFERENCE, reference_qos(cfg), group)
        # liveliness of the EMS command publishers (and the usual incompatible-QoS warning),
        # taken by the hot loop's Poller, not by an executor (see topics.Poller)
        self._ems_alive = 0
        self._ems_seen = False
        handlers = SubscriptionEventCallbacks(liveliness=self._on_liveliness).create_event_handlers(
            group, self._sub_cmd.handle, TOPIC_COMMAND)
        self._swaps = 0
        self._swap_lock = threading.Lock()
        self.create_subscription(PolicyEvent, TOPIC_POLICY_EVENTS, self._on_policy_event,
                                 latched_qos(cfg.qos.event_depth))
        self._poller = Poller(self, [self._sub_cmd, self._sub_ref], handlers)

        # run state
        self._refs: dict[int, _Reference] = {}
        self._cycle: tuple[str, str] | None = None  # (name, sha256) of the reference
        self.n_steps = 0
        self._cmds: dict[int, tuple[int, float, float]] = {}  # step -> (mode, sigma, arrival)
        self._pub_time: dict[int, float] = {}
        self._latency_ms: list[float] = []
        self._last_cmd: tuple[int, float] | None = None
        self.k = 0
        self.x = self.x0
        self.fuel_g = 0.0
        self.drivability = DrivabilityCounter(self.x0.mode_prev, self.dt_s)  # engine starts, mode switches
        self.deadline_misses = 0
        self.fallback_steps = 0
        self.infeasible_steps = 0  # commanded controls infeasible at the state (each overridden)
        self.speed_actual_m_s = 0.0  # the car's speed at t_k (set from the reference of step 0)
        self.invalid_commands = 0  # commands with a mode outside 1..3 or sigma outside [0, 1] / NaN
        self.stale_commands = 0
        self.reference_stalls = 0
        self.overruns = 0
        self.publish_failures = 0  # real time: samples that found the writer history full
        self._t_start = 0.0
        self._t0_sim = 0.0
        self._t_end: float | None = None
        self._next_stats = 0.0
        self._state_msg = PlantState()
        codec = FlatCodec(PlantState)
        problem = codec.verify()
        if problem:
            self.get_logger().warning(f"PlantState fast CDR disabled ({problem}); using rclpy serialization")
        self._codec = None if problem else codec
        self._codec_slots = [codec.slot(n) for n in _STATE_FIELDS]
        self._clock_msg = Clock()
        self._ready = True
        self.get_logger().info(
            f"plant ready: setting {self.setting.name} ({self.params.powertrain}), x0 = {tuple(self.x0)}, "
            f"clock {self.clock_mode}, params sha256 {self.params.sha256[:12]}")

    # --- parameters -------------------------------------------------------------------
    def _on_set(self, params: list[Parameter]) -> Any:
        for p in params:
            if p.name == "fallback":
                reason = check_choice("fallback", p.value, FALLBACK_RULES)
                if reason:
                    return reject(reason)
            elif p.name == "clock_mode":
                reason = check_choice("clock_mode", p.value, CLOCK_MODES)
                if reason:
                    return reject(reason)
            elif p.name == "use_sim_time" and p.value and self._ready:
                return reject("use_sim_time: the plant is the /clock source and runs on wall time")
        return accept()

    def _post_set(self, params: list[Parameter]) -> None:
        if self._ready:
            old_rtf = self.rtf
            self._read_runtime_params()
            if self.rtf != old_rtf:
                self._rtf_changed = True
            self.get_logger().info("parameters updated: " + ", ".join(f"{p.name}={p.value}" for p in params))

    def _read_runtime_params(self) -> None:
        """Cache the parameters the loop uses (the loop never reads parameters itself)."""
        g = self.get_parameter
        self.rtf = float(g("rtf").value)
        self.deadline_fraction = float(g("deadline_fraction").value)
        self.command_timeout_s = float(g("command_timeout_s").value)
        self.fallback = FallbackRule(g("fallback").value)
        self.stats_period_s = float(g("stats_period_s").value)
        self.clock_every = int(g("clock_publish_every_steps").value)
        self.exit_when_done = bool(g("exit_when_done").value)
        self._rtf_changed = False

    def _on_liveliness(self, info: Any) -> None:
        self._ems_alive = int(info.alive_count)
        if info.alive_count > 0:
            self._ems_seen = True
        elif info.alive_count_change < 0:
            self.get_logger().warning("EMS command publisher lost (liveliness); falling back without waiting")

    def _on_policy_event(self, msg: PolicyEvent) -> None:
        if msg.accepted:
            with self._swap_lock:
                self._swaps += 1

    # --- messages ---------------------------------------------------------------------
    def _drain(self, ready: list[bool]) -> None:
        now = time.perf_counter()
        if ready[0]:
            sub = self._sub_cmd
            take = sub.handle.take_message
            wall_ns = time.time_ns()
            while True:
                taken = take(sub.msg_type, sub.raw)
                if taken is None:
                    break
                c, info = taken
                # Arrival = when DDS received the command (its reader thread stamps it), not when
                # this loop took it: a plant thread held up by the machine must not turn a command
                # that came in time into a deadline miss. Same clock as perf_counter via the lag.
                rx = info.get("received_timestamp", 0)
                arrival = now - min(max(wall_ns - rx, 0), 10**9) * 1e-9 if rx > 0 else now
                k = int(c.step)
                if k < self.k or k in self._cmds:
                    self.stale_commands += 1
                    if k in self._pub_time and k not in self._cmds:
                        self._latency_ms.append((arrival - self._pub_time[k]) * 1e3)
                    continue
                self._cmds[k] = (int(c.mode), float(c.sigma), arrival)
                t_pub = self._pub_time.get(k)
                if t_pub is not None and k > 0:  # step 0: start handshake, not counted
                    self._latency_ms.append((arrival - t_pub) * 1e3)
        if ready[1]:
            for m in self._poller.take_all(self._sub_ref):
                if self._cycle is None:
                    self._cycle = (m.cycle_name, m.cycle_sha256)
                    self.n_steps = int(m.n_steps)
                elif m.cycle_sha256 != self._cycle[1]:
                    self.get_logger().error(
                        f"ignoring reference of cycle {m.cycle_name} ({m.cycle_sha256[:12]}): the run "
                        f"plays {self._cycle[0]} ({self._cycle[1][:12]})", throttle_duration_sec=5.0)
                    continue
                if int(m.step) >= self.k:
                    self._refs[int(m.step)] = _Reference(m)

    def _publish_state(self, signals: list[float] | None, r: Any, fb: bool, fuel_step_g: float) -> None:
        """Publish x(k) with the step just taken (``r``, a ``GuardedStep``; None for x(0))."""
        k = self.k
        t = self._t0_sim + k * self.dt_s
        sec = math.floor(t)
        x = self.x
        vals = [int(sec), int(round((t - sec) * 1e9)) % 1_000_000_000, k, self.n_steps, t, x.rotor_energy_j,
                x.mode_prev, x.temp_powertrain_c, self.fuel_g, k >= self.n_steps, self.speed_actual_m_s]
        if signals is None:  # x(0): no step taken yet
            vals += _ZERO_STEP
        else:
            vals += [r.mode, r.sigma, fb, r.infeasible, r.override, fuel_step_g, r.speed_m_s, r.accel_m_s2]
            vals += [signals[i] for _name, i in _SIGNAL_SLOTS]
        codec = self._codec
        if codec is not None:
            cv = codec.values
            for slot, v in zip(self._codec_slots, vals):
                cv[slot] = v
            data: Any = codec.encode()
        else:
            data = self._state_msg
            for name, v in zip(_STATE_FIELDS, vals):
                if "." in name:
                    setattr(data.header.stamp, name.split(".", 1)[1], v)
                else:
                    setattr(data, name, v)
        self._pub_time[k] = time.perf_counter()
        self._publish(self._pub_state, data)
        if k % self.clock_every == 0 or k >= self.n_steps:
            stamp(self._clock_msg.clock, t)
            self._publish(self._pub_clock, self._clock_msg)

    def _publish(self, pub: Any, msg: Any) -> None:
        """Publish; a full writer history (the recorder 5000 samples behind) stalls a lockstep
        loop until it has caught up (flow control) and is counted in real time."""
        if not publish_or_wait(pub, msg, self._publish_wait_s):
            self.publish_failures += 1
            self.get_logger().error(f"step {self.k}: {pub.topic_name}: writer history full (a reader, the "
                                    f"recorder, is far behind): sample dropped ({self.publish_failures} so far)",
                                    throttle_duration_sec=2.0)

    def _stats(self, finished: bool) -> EmulationStats:
        s = EmulationStats()
        now = time.perf_counter()
        end = self._t_end if self._t_end is not None else now
        stamp(s.header.stamp, self._t0_sim + self.k * self.dt_s)
        s.steps = self.k
        s.n_steps = self.n_steps
        wall = end - self._t_start
        s.rtf = self.k * self.dt_s / wall if wall > 0 and self.k else 0.0
        lat = sorted(self._latency_ms)
        s.latency_ms_p50 = percentile(lat, 50)
        s.latency_ms_p99 = percentile(lat, 99)
        s.latency_ms_max = lat[-1] if lat else 0.0
        s.deadline_misses = self.deadline_misses
        s.fallback_steps = self.fallback_steps
        s.infeasible_steps = self.infeasible_steps
        with self._swap_lock:
            s.policy_swaps = self._swaps
        s.fuel_g = self.fuel_g
        d = self.drivability.summary()
        s.engine_starts = d["engine_starts"]
        s.engine_starts_per_km = d["engine_starts_per_km"] or 0.0
        s.mode_switches = d["mode_switches"]
        s.min_engine_on_s = math.nan if d["min_engine_on_s"] is None else d["min_engine_on_s"]
        s.min_engine_off_s = math.nan if d["min_engine_off_s"] is None else d["min_engine_off_s"]
        counts = self._plant.counts
        s.overrides_sigma = counts[Override.sigma]
        s.overrides_engine = counts[Override.engine]
        s.overrides_starter = counts[Override.starter]
        s.overrides_trace_miss = counts[Override.trace_miss]
        miss = self._plant.trace_miss()
        s.trace_miss_s = miss["seconds"]
        s.trace_miss_max_deficit_kmh = miss["max_speed_deficit_kmh"]
        s.trace_miss_distance_short_m = miss["distance_short_m"]
        s.finished = finished
        return s

    def _maybe_stats(self) -> None:
        now = time.perf_counter()
        if now >= self._next_stats:
            self._next_stats = now + self.stats_period_s
            self._pub_stats.publish(self._stats(False))

    # --- the step -----------------------------------------------------------------------
    def _fallback_command(self, ref: _Reference) -> tuple[int, float]:
        if self.fallback is FallbackRule.HOLD_LAST and self._last_cmd is not None:
            if self._plant.feasible(self.x, self._last_cmd, ref.speed_m_s, ref.accel_m_s2):
                return self._last_cmd
        return ENGINE_COMMAND  # if infeasible too, the guard overrides it like any command

    def _advance(self, cmd: tuple[int, float] | None, ref: _Reference) -> None:
        """Take step k with ``cmd`` (None: fallback), publish x(k+1)."""
        if cmd is not None and not (cmd[0] in (1, 2, 3) and 0.0 <= cmd[1] <= 1.0):  # NaN fails too
            self.invalid_commands += 1
            self.get_logger().error(
                f"step {self.k}: invalid command on {TOPIC_COMMAND} (mode {cmd[0]}, sigma {cmd[1]}): "
                f"applying the fallback ({self.invalid_commands} invalid so far)")
            cmd = None
        fb = cmd is None
        if fb:
            cmd = self._fallback_command(ref)
            self.fallback_steps += 1
        r = self._plant.step(self.x, cmd, ref.speed_m_s, ref.accel_m_s2)
        if r.infeasible:
            self.infeasible_steps += 1
            self.get_logger().warning(
                f"step {self.k}: command (mode {cmd[0]}, sigma {cmd[1]:.3f}) is infeasible at the plant's state: "
                f"override {Override(r.override).name} (mode {r.mode}, sigma {r.sigma:.2f}; "
                f"{self.infeasible_steps} overridden steps)", throttle_duration_sec=2.0)
        self.drivability.update(r.mode, ref.speed_m_s)  # the reference's distance, as offline
        sig = self._plant.signals.tolist()
        fuel = sig[_FUEL_SLOT]
        self.fuel_g += fuel
        self.x = r.x_next
        self.speed_actual_m_s = r.speed_end_m_s
        self._last_cmd = cmd
        self._cmds.pop(self.k, None)
        self._pub_time.pop(self.k - 8, None)
        self._refs.pop(self.k, None)
        self.k += 1
        if self.k >= self.n_steps:
            self._t_end = time.perf_counter()
        self._publish_state(sig, r, fb, fuel)

    def _reference(self, k: int) -> _Reference:
        """The reference of step k, waiting for it if the player is behind."""
        ref = self._refs.get(k)
        if ref is not None:
            return ref
        self.reference_stalls += 1
        warned = False
        t0 = time.monotonic()
        while k not in self._refs:
            self._drain(self._poller.wait(_SLICE_S))
            if not warned and time.monotonic() - t0 > 1.0:
                warned = True
                self.get_logger().warning(f"waiting for the reference of step {k} (is the player alive?)")
        return self._refs[k]

    def _ems_lost(self) -> bool:
        """True while no live EMS is there to wait for."""
        if self._ems_seen and self._ems_alive == 0:
            return True
        return self._sub_cmd.get_publisher_count() == 0

    # --- start ------------------------------------------------------------------------
    def _wait_for_start(self) -> bool:
        deadline = time.monotonic() + self.start_timeout_s
        need_subs = 1 + len(self.wait_for_nodes)
        next_hello = 0.0
        last_missing: tuple = ()
        while True:
            self._drain(self._poller.wait(0.02))
            if 0 not in self._refs and self._sub_ref.get_publisher_count() >= 1 \
                    and time.monotonic() >= next_hello:
                # "ready for the reference": our reader has matched the player's writer, so
                # nothing the player sends from now on can be dropped for want of a match
                # (which would cost a DDS heartbeat period, 3 s). Cycles start at t = 0.
                next_hello = time.monotonic() + 0.05
                stamp(self._clock_msg.clock, 0.0)
                self._pub_clock.publish(self._clock_msg)
            missing = []
            if 0 not in self._refs:
                missing.append(f"the reference of step 0 on {TOPIC_REFERENCE} (player)")
            if self._sub_cmd.get_publisher_count() < 1:
                missing.append(f"a publisher on {TOPIC_COMMAND} (EMS)")
            if self._pub_state.get_subscription_count() < need_subs:
                missing.append(f"{need_subs} subscriptions on {TOPIC_STATE} (EMS + wait_for_nodes)")
            # A recorder subscribes to a topic once it has seen its publisher, so its reader
            # is matched to that publisher from the start: seeing its subscription on every
            # topic of the run means nothing of step 0 on will be missed.
            missing += missing_subscribers(self, RUN_TOPICS, self.wait_for_nodes)
            if tuple(missing) != last_missing:  # --ros-args --log-level mhems_plant:=debug
                last_missing = tuple(missing)
                self.get_logger().debug("start: waiting for " + ("; ".join(missing) or "nothing"))
            if not missing:
                return True
            if time.monotonic() > deadline:
                self.get_logger().fatal("peers did not show up; still missing: " + "; ".join(missing))
                return False

    # --- loops ------------------------------------------------------------------------
    def run(self) -> int:
        """Wait for the peers, run the cycle, report; returns the exit code."""
        spinner = BackgroundSpinner(self).start()
        try:
            if not self._wait_for_start():
                return EXIT_PEERS
            freeze_gc()
            name, sha = self._cycle
            self._t0_sim = self._refs[0].time_s
            self._plant.reset()
            ref0 = self._refs[0]
            self.speed_actual_m_s = self._plant.demand(ref0.speed_m_s, ref0.accel_m_s2)[2]  # the trace's at t_0
            self.get_logger().info(
                f"start: cycle {name} ({sha[:12]}), {self.n_steps} steps, clock {self.clock_mode}"
                + (f" at rtf {self.rtf:g}" if self.clock_mode == "realtime" else ""))
            self._publish_state(None, None, False, 0.0)
            self._handshake()
            self._t_start = time.perf_counter()
            self._pub_stats.publish(self._stats(False))  # "started" (steps = 0)
            self._next_stats = self._t_start + self.stats_period_s
            if self.clock_mode == "lockstep":
                self._run_lockstep()
            else:
                self._run_realtime()
            final = self._stats(True)
            self._pub_stats.publish(final)
            self.get_logger().info(
                f"cycle finished: {final.steps} steps, fuel {final.fuel_g:.6f} g, rtf {final.rtf:.1f}, "
                f"latency p50/p99/max {final.latency_ms_p50:.3f}/{final.latency_ms_p99:.3f}/"
                f"{final.latency_ms_max:.3f} ms, deadline misses {final.deadline_misses}, fallback steps "
                f"{final.fallback_steps}, infeasible steps {final.infeasible_steps} (overrides "
                f"{', '.join(f'{k} {v}' for k, v in self._plant.overrides().items())}; trace miss "
                f"{final.trace_miss_s:g} s), engine starts {final.engine_starts}, "
                f"mode switches {final.mode_switches}, policy swaps {final.policy_swaps}, stale commands "
                f"{self.stale_commands}, reference stalls {self.reference_stalls}, overruns {self.overruns}, "
                f"publish failures {self.publish_failures}")
            flush(self, FLUSH_TIMEOUT_S)
            if self.exit_when_done:
                return 0
            while True:  # stay (answering parameter calls) until SIGINT
                self._poller.wait(1.0)
                if spinner.error is not None:
                    raise spinner.error
        finally:
            spinner.stop()
            self._poller.destroy()

    def _handshake(self) -> None:
        """Wait for the command of step 0 (as long as for the peers at start).

        It ends the start handshake: the EMS may still be matching the player (it checks
        the cycle on the first reference) or a late DDS endpoint, so neither its latency
        nor this wait counts in the statistics, and the real-time schedule starts here.
        """
        deadline = time.perf_counter() + self.start_timeout_s
        while 0 not in self._cmds and time.perf_counter() < deadline:
            if self._ems_seen and self._ems_alive == 0:
                break
            self._drain(self._poller.wait(min(_SLICE_S, max(0.0, deadline - time.perf_counter()))))
        if 0 not in self._cmds:
            self.get_logger().warning(f"no command for step 0 within {self.start_timeout_s:g} s; going on")

    def _run_lockstep(self) -> None:
        n = self.n_steps
        while self.k < n:
            k = self.k
            cmd = None
            if k not in self._cmds:
                deadline = time.perf_counter() + self.command_timeout_s
                while k not in self._cmds:
                    if self._ems_seen and self._ems_alive == 0:
                        break  # liveliness lost: nobody to wait for
                    remaining = deadline - time.perf_counter()
                    if remaining <= 0:
                        break
                    ready = self._poller.wait(min(remaining, _SLICE_S))
                    if ready[0] or ready[1]:
                        self._drain(ready)
                    elif self._sub_cmd.get_publisher_count() == 0:
                        break
                if k not in self._cmds:
                    self.deadline_misses += 1
                    if self.deadline_misses <= 5 or self.deadline_misses % 100 == 0:
                        self.get_logger().warning(
                            f"step {k}: no command ({'EMS lost' if self._ems_lost() else 'timeout'}); "
                            f"fallback ({self.deadline_misses} misses so far)")
            c = self._cmds.get(k)
            if c is not None:
                cmd = (c[0], c[1])
            self._advance(cmd, self._reference(k))
            self._maybe_stats()

    def _run_realtime(self) -> None:
        n = self.n_steps
        period = self.dt_s / self.rtf
        base_t, base_k = self._t_start, 0  # tick k happens at base_t + (k - base_k) period
        while self.k < n:
            k = self.k
            if self._rtf_changed:
                self._rtf_changed = False
                period = self.dt_s / self.rtf
                base_t, base_k = self._pub_time[k], k
                self.get_logger().info(f"rtf now {self.rtf:g} (period {period * 1e3:.3f} ms) from step {k}")
            tick_k = base_t + (k - base_k) * period
            # The EMS gets its fraction of a period from when x(k) went out: a plant that
            # published late (held up by the machine) does not shorten the EMS's time.
            deadline = max(tick_k, self._pub_time.get(k, tick_k)) + self.deadline_fraction * period
            tick_next = tick_k + period
            while True:
                remaining = tick_next - time.perf_counter()
                if remaining <= 0:
                    break
                self._drain(self._poller.wait(min(remaining, _SLICE_S)))
            # one more non-blocking look, for a command that came with the tick
            self._drain(self._poller.wait(0.0))
            while k not in self._cmds:  # x(k) went out late: its deadline is after the tick
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    break
                self._drain(self._poller.wait(min(remaining, _SLICE_S)))
            c = self._cmds.get(k)
            cmd = None
            if c is not None and c[2] <= deadline:
                cmd = (c[0], c[1])
            else:
                self.deadline_misses += 1
                if self.deadline_misses <= 5 or self.deadline_misses % 100 == 0:
                    self.get_logger().warning(
                        f"step {k}: command {'late' if c else 'missing'} at the deadline; fallback "
                        f"({self.deadline_misses} misses so far)")
            self._advance(cmd, self._reference(k))
            late = time.perf_counter() - tick_next
            if late > period:  # fell more than a period behind: re-base rather than burst
                self.overruns += 1
                base_t, base_k = self._pub_time[self.k], self.k
            self._maybe_stats()


def main(args: list[str] | None = None) -> int:
    """Entry point of ``mhems_plant`` / ``python -m mhems_ros.plant_node``."""
    return run_node(PlantNode, NODE_PLANT, args)


if __name__ == "__main__":
    sys.exit(main())
