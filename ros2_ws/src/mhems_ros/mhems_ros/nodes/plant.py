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

The per-step logic (fallback rule, deadline accounting, the guarded step, the counters of
``EmulationStats``) is :class:`mhems_ros.core.plant_loop.PlantLoop`, without rclpy; this node
declares the parameters, wires the topics, waits, and converts messages.

Run on its own: ``python -m mhems_ros.nodes.plant --ros-args -p setting:=hybrid-cold
-p clock_mode:=lockstep`` (or ``ros2 run mhems_ros plant_node ...``, the console script
``plant_node`` of ``setup.py``).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from typing import Any

from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock

from mhems.model import SIGNALS
from mhems.model.override import Override
from mhems.names import (
    CLOCK_MODES, NODE_PLANT, RUN_TOPICS, TOPIC_CLOCK, TOPIC_COMMAND, TOPIC_POLICY_EVENTS, TOPIC_REFERENCE,
    TOPIC_STATE, TOPIC_STATS,
)
from mhems.params import load_plant_params
from mhems.settings import get_setting
from mhems_interfaces.msg import DriveReference, EmsCommand, EmulationStats, PlantState, PolicyEvent
from mhems_ros.transport.cdr import FlatCodec
from mhems_ros.core.plant_loop import PlantLoop, PlantStats, RealtimeSchedule, Reference, StepTaken, miss_worth_logging
from mhems_ros.core.node_config import FALLBACK_RULES, FallbackRule, load_node_config
from mhems_ros.transport.parameters import P_BOOL, P_DOUBLE, P_INT, P_STR, accept, check_choice, descriptor, reject
from mhems_ros.transport.peers import missing_subscribers, node_list
from mhems_ros.transport.polling import BackgroundSpinner, PolledGroup, Poller, polled_subscription
from mhems_ros.transport.process import EXIT_PEERS, freeze_gc, run_node
from mhems_ros.transport.qos import clock_qos, command_qos, latched_qos, reference_qos, state_qos
from mhems_ros.core.timing import stamp
from mhems_ros.transport.recording import FLUSH_TIMEOUT_S, flush, keep_all, publish_or_wait

#: Model signals published under the same name in PlantState (fuel_g -> fuel_step_g;
#: penalty_g is a DP cost, not a physical flow, and is not published).
SIGNAL_FIELDS = tuple(s for s in SIGNALS if s not in ("fuel_g", "penalty_g"))
_missing = [s for s in SIGNAL_FIELDS if s not in PlantState.get_fields_and_field_types()]
assert not _missing, f"PlantState lacks model signals {_missing}"
_SIGNAL_SLOTS = tuple((name, SIGNALS.index(name)) for name in SIGNAL_FIELDS)
#: PlantState fields in the order _publish_state computes them
_STATE_FIELDS = ("header.sec", "header.nanosec", "step", "n_steps", "time_s", "rotor_energy_j", "mode_prev",
                 "temp_powertrain_c", "fuel_total_g", "done", "speed_actual_m_s", "mode_applied", "sigma_applied",
                 "fallback", "infeasible", "override", "fuel_step_g", "speed_m_s", "accel_m_s2", *SIGNAL_FIELDS)
_ZERO_STEP = [0, 0.0, False, False, 0, 0.0, 0.0, 0.0] + [0.0] * len(SIGNAL_FIELDS)
assert set(_STATE_FIELDS) - {"header.sec", "header.nanosec"} | {"header"} == set(
    PlantState.get_fields_and_field_types()), "PlantState fields changed: update _STATE_FIELDS"
#: EmulationStats fields the plant fills from PlantStats (the header from its time_s)
_STATS_FIELDS = tuple(f.name for f in dataclasses.fields(PlantStats) if f.name != "time_s")
assert set(_STATS_FIELDS) <= set(EmulationStats.get_fields_and_field_types()), "PlantStats names a field " \
    "EmulationStats lacks"

_SLICE_S = 0.1  # longest single wait, so liveliness and shutdown are looked at often


class PlantNode(Node):
    """The plant simulator: ROS parameters, topics and messages around
    :class:`mhems_ros.core.plant_loop.PlantLoop`. Construct, then :meth:`run`; raises
    MhemsError or ParameterException on a bad configuration."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_PLANT, **kwargs)
        self._ready = False
        self.declare_parameter("nodes_file", "", descriptor(
            "node defaults YAML (empty: params/nodes.yaml)", P_STR, read_only=True))
        cfg = self.cfg = load_node_config(self.get_parameter("nodes_file").value)
        self.add_on_set_parameters_callback(self._on_set)
        self.add_post_set_parameters_callback(self._post_set)
        self._declare_parameters(cfg)
        g = self.get_parameter
        self.setting = get_setting(g("setting").value)
        self.params = self.setting.plant(load_plant_params(g("params_file").value or None))
        self.x0 = self.setting.initial_state(self.params)
        self.dt_s = self.params.simulation.time_step_s
        self.clock_mode = g("clock_mode").value
        self.wait_for_nodes = node_list(g("wait_for_nodes").value)
        self.start_timeout_s = float(g("start_timeout_s").value)
        # lockstep waits for a lagging recorder (flow control), real time never does
        self._publish_wait_s = self.start_timeout_s if self.clock_mode == "lockstep" else 0.0
        self._read_runtime_params()
        # the run: state, commands, fallback, counters (GuardedPlant compiled and loaded here)
        self.core = PlantLoop(self.params, self.x0, self.fallback)
        self._make_endpoints(cfg)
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

    def _make_endpoints(self, cfg: Any) -> None:
        # KEEP_ALL: no sample is overwritten before the recorder has it (mhems_ros.transport.recording);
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
        self.create_subscription(PolicyEvent, TOPIC_POLICY_EVENTS, self._on_policy_event,
                                 latched_qos(cfg.qos.event_depth))
        self._poller = Poller(self, [self._sub_cmd, self._sub_ref], handlers)

    # --- parameters -------------------------------------------------------------------
    def _declare_parameters(self, cfg: Any) -> None:
        """Every parameter but ``nodes_file``; the defaults from ``params/nodes.yaml``. (Literal
        ``declare_parameter`` calls: ``run_config.node_parameters`` reads the names from here.)"""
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
            self.core.fallback = self.fallback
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
            self.core.count_swap()

    # --- messages ---------------------------------------------------------------------
    def _drain(self, ready: list[bool]) -> None:
        core = self.core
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
                core.on_command(int(c.step), int(c.mode), float(c.sigma), arrival)
        if ready[1]:
            for m in self._poller.take_all(self._sub_ref):
                ref = Reference(m.step, m.n_steps, m.time_s, m.speed_m_s, m.accel_m_s2, m.last)
                if not core.on_reference(m.cycle_name, m.cycle_sha256, ref):
                    self.get_logger().error(
                        f"ignoring reference of cycle {m.cycle_name} ({m.cycle_sha256[:12]}): the run "
                        f"plays {core.cycle[0]} ({core.cycle[1][:12]})", throttle_duration_sec=5.0)

    def _publish_state(self, step: StepTaken | None) -> None:
        """Publish x(k) with the step just taken (``step``; None for x(0))."""
        core = self.core
        k = core.k
        t = core.time_of(k)
        sec = math.floor(t)
        x = core.x
        vals = [int(sec), int(round((t - sec) * 1e9)) % 1_000_000_000, k, core.n_steps, t, x.rotor_energy_j,
                x.mode_prev, x.temp_powertrain_c, core.fuel_g, k >= core.n_steps, core.speed_actual_m_s]
        if step is None:  # x(0): no step taken yet
            vals += _ZERO_STEP
        else:
            r, signals = step.result, step.signals
            vals += [r.mode, r.sigma, step.fallback, r.infeasible, r.override, step.fuel_step_g, r.speed_m_s,
                     r.accel_m_s2]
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
        core.mark_published(k)
        self._publish(self._pub_state, data)
        if k % self.clock_every == 0 or k >= core.n_steps:
            stamp(self._clock_msg.clock, t)
            self._publish(self._pub_clock, self._clock_msg)

    def _publish(self, pub: Any, msg: Any) -> None:
        """Publish; a full writer history (the recorder 5000 samples behind) stalls a lockstep
        loop until it has caught up (flow control) and is counted in real time."""
        if not publish_or_wait(pub, msg, self._publish_wait_s):
            self.core.publish_failures += 1
            self.get_logger().error(f"step {self.core.k}: {pub.topic_name}: writer history full (a reader, the "
                                    f"recorder, is far behind): sample dropped ({self.core.publish_failures} so "
                                    f"far)", throttle_duration_sec=2.0)

    def _stats(self, finished: bool) -> EmulationStats:
        v = self.core.stats(finished)
        s = EmulationStats()
        stamp(s.header.stamp, v.time_s)
        for name in _STATS_FIELDS:
            setattr(s, name, getattr(v, name))
        return s

    def _maybe_stats(self) -> None:
        now = time.perf_counter()
        if now >= self._next_stats:
            self._next_stats = now + self.stats_period_s
            self._pub_stats.publish(self._stats(False))

    # --- the step -----------------------------------------------------------------------
    def _advance(self, cmd: tuple[int, float] | None, ref: Reference) -> None:
        """Take step k with ``cmd`` (None: fallback), publish x(k+1)."""
        core = self.core
        step = core.advance(cmd, ref)
        log = self.get_logger()
        if step.invalid is not None:
            mode, sigma = step.invalid
            log.error(f"step {step.step}: invalid command on {TOPIC_COMMAND} (mode {mode}, sigma {sigma}): "
                      f"applying the fallback ({core.invalid_commands} invalid so far)")
        r = step.result
        if r.infeasible:
            cmd = step.command
            log.warning(
                f"step {step.step}: command (mode {cmd[0]}, sigma {cmd[1]:.3f}) is infeasible at the plant's state: "
                f"override {Override(r.override).name} (mode {r.mode}, sigma {r.sigma:.2f}; "
                f"{core.infeasible_steps} overridden steps)", throttle_duration_sec=2.0)
        self._publish_state(step)

    def _reference(self, k: int) -> Reference:
        """The reference of step k, waiting for it if the player is behind."""
        refs = self.core.refs
        ref = refs.get(k)
        if ref is not None:
            return ref
        self.core.reference_stalls += 1
        warned = False
        t0 = time.monotonic()
        while k not in refs:
            self._drain(self._poller.wait(_SLICE_S))
            if not warned and time.monotonic() - t0 > 1.0:
                warned = True
                self.get_logger().warning(f"waiting for the reference of step {k} (is the player alive?)")
        return refs[k]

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
        refs = self.core.refs
        while True:
            self._drain(self._poller.wait(0.02))
            if 0 not in refs and self._sub_ref.get_publisher_count() >= 1 \
                    and time.monotonic() >= next_hello:
                # "ready for the reference": our reader has matched the player's writer, so
                # nothing the player sends from now on can be dropped for want of a match
                # (which would cost a DDS heartbeat period, 3 s). Cycles start at t = 0.
                next_hello = time.monotonic() + 0.05
                stamp(self._clock_msg.clock, 0.0)
                self._pub_clock.publish(self._clock_msg)
            missing = []
            if 0 not in refs:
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
        core = self.core
        try:
            if not self._wait_for_start():
                return EXIT_PEERS
            freeze_gc()
            name, sha = core.cycle
            core.start()
            self.get_logger().info(
                f"start: cycle {name} ({sha[:12]}), {core.n_steps} steps, clock {self.clock_mode}"
                + (f" at rtf {self.rtf:g}" if self.clock_mode == "realtime" else ""))
            self._publish_state(None)
            self._handshake()
            core.start_clock()
            self._pub_stats.publish(self._stats(False))  # "started" (steps = 0)
            self._next_stats = core.t_start + self.stats_period_s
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
                f"{', '.join(f'{k} {v}' for k, v in core.plant.overrides().items())}; trace miss "
                f"{final.trace_miss_s:g} s), engine starts {final.engine_starts}, "
                f"mode switches {final.mode_switches}, policy swaps {final.policy_swaps}, stale commands "
                f"{core.stale_commands}, reference stalls {core.reference_stalls}, overruns {core.overruns}, "
                f"publish failures {core.publish_failures}")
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
        has = self.core.has_command
        deadline = time.perf_counter() + self.start_timeout_s
        while not has(0) and time.perf_counter() < deadline:
            if self._ems_seen and self._ems_alive == 0:
                break
            self._drain(self._poller.wait(min(_SLICE_S, max(0.0, deadline - time.perf_counter()))))
        if not has(0):
            self.get_logger().warning(f"no command for step 0 within {self.start_timeout_s:g} s; going on")

    def _run_lockstep(self) -> None:
        core = self.core
        has = core.has_command
        n = core.n_steps
        while core.k < n:
            k = core.k
            if not has(k):
                deadline = time.perf_counter() + self.command_timeout_s
                while not has(k):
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
            cmd = core.lockstep_command(k)
            if cmd is None and miss_worth_logging(core.deadline_misses):
                self.get_logger().warning(
                    f"step {k}: no command ({'EMS lost' if self._ems_lost() else 'timeout'}); "
                    f"fallback ({core.deadline_misses} misses so far)")
            self._advance(cmd, self._reference(k))
            self._maybe_stats()

    def _run_realtime(self) -> None:
        core = self.core
        has = core.has_command
        n = core.n_steps
        sched = RealtimeSchedule(self.dt_s, self.rtf, core.t_start)
        while core.k < n:
            k = core.k
            if self._rtf_changed:
                self._rtf_changed = False
                sched.set_rtf(self.rtf, k, core.pub_time[k])
                self.get_logger().info(
                    f"rtf now {self.rtf:g} (period {sched.period * 1e3:.3f} ms) from step {k}")
            tick_next = sched.tick(k) + sched.period
            deadline = sched.deadline(k, core.pub_time.get(k), self.deadline_fraction)
            while True:
                remaining = tick_next - time.perf_counter()
                if remaining <= 0:
                    break
                self._drain(self._poller.wait(min(remaining, _SLICE_S)))
            # one more non-blocking look, for a command that came with the tick
            self._drain(self._poller.wait(0.0))
            while not has(k):  # x(k) went out late: its deadline is after the tick
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    break
                self._drain(self._poller.wait(min(remaining, _SLICE_S)))
            cmd, why = core.realtime_command(k, deadline)
            if cmd is None and miss_worth_logging(core.deadline_misses):
                self.get_logger().warning(
                    f"step {k}: command {why} at the deadline; fallback ({core.deadline_misses} misses so far)")
            self._advance(cmd, self._reference(k))
            if sched.overran(time.perf_counter(), tick_next, core.k, core.pub_time.get(core.k, 0.0)):
                core.overruns += 1
            self._maybe_stats()


def main(args: list[str] | None = None) -> int:
    """Entry point of the console script ``plant_node`` and of ``python -m mhems_ros.nodes.plant``."""
    return run_node(PlantNode, NODE_PLANT, args)


if __name__ == "__main__":
    sys.exit(main())
