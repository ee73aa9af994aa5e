"""EMS controller node: answers each plant state with the command of an EMS strategy.

Subscribes to ``/mhems/state`` (x(k)) and ``/mhems/reference`` (the driver's demand (v, a)
of step k, which a causal strategy needs); publishes ``EmsCommand`` (step k, mode, sigma) on
``/mhems/command``. ``strategy`` names one of the registry (``mhems.strategies``:
``dp-policy``, the default, ``rule-based``, ...) and ``policy_path`` its file (a policy file
for ``dp-policy``; a thresholds YAML for ``rule-based``, empty: ``params/strategies.yaml``).
A strategy that carries its cycle (``dp-policy``) is checked against the run's cycle; a
causal one runs on any cycle, on the demand of the reference of the step it answers.

Every strategy, ``dp-policy`` included, is built by the registry (``make_strategy``), as
offline. For ``dp-policy`` (``mhems.strategies.dp_policy``), ``lookup`` "lookahead" (default):
the feasible control of least stage cost + interpolated cost-to-go at the actual state, the
same rule as the offline forward simulation, so a lockstep run reproduces its fuel; "nearest":
the control map at the nearest grid point (``Policy.lookup``). With or without theta, as the policy was
solved. A state where no control is feasible gets engine driving, logged (the plant flags the
step). When several states are queued (a slow EMS in real time) only the newest is answered:
a command for a state the plant has left behind is useless.

Validation. At start the policy (``policy_path``) is loaded with the run's plant-parameter
hash (``params_file``), the powertrain of ``setting`` and, when known, the cycle hash
(``cycle`` or ``cycle_sha256``; else the hash carried by the first ``/mhems/reference``).
A mismatch ends the node with exit code 2 and a message naming it.

Runtime swap. Service ``/mhems/ems/load_policy`` (``mhems_interfaces/srv/LoadPolicy``:
``path`` and ``strategy``, empty: the running strategy) or a new value of the
``policy_path`` parameter (same strategy): the file is validated against the run (same
cycle and parameter hashes, readable, right format version, same powertrain). A policy file
is prepared by the policy worker (a child process started with the EMS) and mapped here
(``mhems_ros.transport.policy_prep``: loading in this process held the GIL the loop needs for up to
0.7 s) and its decision function handed to the ``dp-policy`` strategy; another strategy is
built in the service thread. The service / parameter thread
waits for it. Strategies swap with each other as policies do. A good one replaces the running policy at the next step
boundary (the ``effective_step`` of the reply), which is logged with the step index and
published as ``PolicyEvent`` on ``/mhems/policy_events``; a bad one is refused with its
reason (reply / ``SetParametersResult`` / a refused ``PolicyEvent``) and the old policy
keeps running. If two files arrive before one boundary, the later wins and the earlier is
reported as superseded.

Route preview. A strategy that reads one (``needs_preview``: ``mpc``, made with
``horizon_s`` of preview) gets, right before it decides step k, the ``RoutePreview`` of step k
from ``/mhems/preview`` (polled like the reference, buffered by step, bounded). The EMS never
waits for it: a preview that is missing (not there when x(k) is), of another step length, or
malformed is not handed over, and the strategy decides that step as the SDP and counts it
(``preview_fallbacks``, summed over swaps). Only ``preview_wait_s`` > 0 (the launcher sets it
in lockstep when the run has a preview; 0 in real time) lets a lockstep EMS wait that long for
a preview that may still come (none of a later step has arrived), so that lockstep stays
deterministic even at the start, when the preview's DDS match may still be under way. The
EMS's own statistics (``EmulationStats`` on ``/mhems/ems_stats``, latched: commands,
``preview_fallbacks``, decision time p50/p99; the plant's fields 0) go out at the start and
when the plant reports the cycle done.

``delay_ms`` (test parameter) sleeps that long before each command is published, to
provoke deadline misses.

The decision path (active strategy, swaps at a step boundary, preview hand-over, decision
times) is :class:`mhems_ros.core.ems_loop.EmsLoop`, without rclpy; this node declares the
parameters, validates the files against the run, wires the topics and converts messages.

Run on its own: ``python -m mhems_ros.nodes.ems --ros-args -p policy_path:=FILE
-p setting:=hybrid-cold [-p strategy:=NAME]`` (or ``ros2 run mhems_ros ems_node ...``, the
console script ``ems_node`` of ``setup.py``).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

from builtin_interfaces.msg import Time
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message

import mhems.strategies.dp_policy  # noqa: F401 - imported now: a swap to dp-policy imports nothing
from mhems.cycles import load_cycle
from mhems.errors import MhemsError, PolicyError
from mhems.names import (NODE_EMS, SERVICE_LOAD_POLICY, TOPIC_COMMAND, TOPIC_EMS_STATS, TOPIC_POLICY_EVENTS,
                         TOPIC_PREVIEW, TOPIC_REFERENCE, TOPIC_STATE)
from mhems.params import load_plant_params
from mhems.policy import Policy, load_policy
from mhems.preview import MAX_HORIZON_STEPS, horizon_steps_of
from mhems.settings import get_setting
from mhems.strategies import check_name, make_strategy
from mhems_interfaces.msg import DriveReference, EmsCommand, EmulationStats, PlantState, PolicyEvent, RoutePreview
from mhems_interfaces.srv import LoadPolicy
from mhems_ros.transport.cdr import FlatCodec, PreviewCodec
from mhems_ros.core.ems_loop import ActiveStrategy, EmsLoop, Waiting, warm_up
from mhems_ros.core.node_config import load_node_config
from mhems_ros.transport.parameters import P_BOOL, P_DOUBLE, P_STR, accept, descriptor, reject
from mhems_ros.transport.peers import missing_subscribers, node_list, wait_until
from mhems_ros.transport.polling import BackgroundSpinner, PolledGroup, Poller, polled_subscription
from mhems_ros.core.previews import preview_strategy_options
from mhems_ros.transport.process import EXIT_CONFIG, EXIT_PEERS, freeze_gc, run_node
from mhems_ros.transport.qos import command_qos, latched_qos, reference_qos, state_qos
from mhems_ros.transport.recording import keep_all, publish_or_wait

_LOOKUPS = ("lookahead", "nearest")


class EmsNode(Node):
    """The EMS controller: ROS parameters, topics, the swap service and messages around
    :class:`mhems_ros.core.ems_loop.EmsLoop`. Construct, then :meth:`run`; raises MhemsError
    (PolicyError for a policy that does not fit the run) or ParameterException on a bad
    configuration."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_EMS, **kwargs)
        self._ready = False
        self.declare_parameter("nodes_file", "", descriptor(
            "node defaults YAML (empty: params/nodes.yaml)", P_STR, read_only=True))
        self.cfg = cfg = load_node_config(self.get_parameter("nodes_file").value)
        self.add_on_set_parameters_callback(self._on_set)
        self.add_post_set_parameters_callback(self._post_set)
        self._declare_parameters(cfg)
        g = self.get_parameter
        self._configure_run()
        self.core = EmsLoop(self._start_strategy(g("strategy").value, g("policy_path").value), self.dt_s,
                            float(g("preview_wait_s").value))
        self.delay_s = float(g("delay_ms").value) / 1000.0
        self.exit_when_done = bool(g("exit_when_done").value)
        self.wait_for_nodes = node_list(g("wait_for_nodes").value)
        self._make_endpoints(cfg)
        self.n_steps = 0
        self._reference_seen = False
        self._fatal: str | None = None
        self._param_policy: ActiveStrategy | None = None
        self._stamp = PolicyEvent().header.stamp  # sim time of the last state answered
        # the policy worker a swap uses: started now, not by the first swap in real time
        # (its start held the loop's GIL until the child's exec: mhems_ros.transport.policy_prep)
        from mhems_ros.transport.policy_prep import WORKER

        WORKER.start()
        self._ready = True
        a = self.core.active
        if a.policy is not None:
            self.get_logger().info(
                f"EMS ready: dp-policy {a.path} (sha256 {a.sha256[:12]}, setting {a.policy.setting}, "
                f"{'with' if a.policy.with_theta else 'without'} theta, cycle {a.policy.cycle_name})")
        else:
            self.get_logger().info(f"EMS ready: {a.name} {a.path or '(defaults)'} (sha256 {a.sha256[:12]})")

    def _declare_parameters(self, cfg: Any) -> None:
        """Every parameter but ``nodes_file``. (Literal ``declare_parameter`` calls:
        ``run_config.node_parameters`` reads the names from here.)"""
        d = descriptor
        self.declare_parameter("strategy", "dp-policy", d(
            "EMS strategy (mhems.strategies registry); swap it with the load_policy service",
            P_STR, read_only=True))
        self.declare_parameter("policy_path", "", d(
            "the strategy's file (dp-policy: a policy of mhems solve; rule-based: a thresholds YAML, "
            "empty: params/strategies.yaml); a new value is validated and swapped in at a step boundary",
            P_STR))
        self.declare_parameter("setting", "", d(
            "the run's setting (its powertrain must match the policy's); empty: the policy's",
            P_STR, read_only=True))
        self.declare_parameter("params_file", "", d(
            "plant parameter YAML the run uses (empty: params/plant.yaml)", P_STR, read_only=True))
        self.declare_parameter("cycle", "", d(
            "cycle name or CSV the run plays (empty: learn the hash from the first reference)",
            P_STR, read_only=True))
        self.declare_parameter("cycle_sha256", "", d(
            "sha256 of the run's cycle samples (alternative to cycle)", P_STR, read_only=True))
        self.declare_parameter("lookup", "lookahead", d(
            "command rule: lookahead (cost-to-go at the actual state) or nearest (control map)",
            P_STR, read_only=True))
        self.declare_parameter("delay_ms", 0.0, d(
            "test: sleep this long before publishing each command [ms]", P_DOUBLE, lo=0.0, hi=60000.0))
        self.declare_parameter("wait_for_nodes", "", d(
            "comma-separated nodes (e.g. the recorder) that must subscribe to the command and policy "
            "event topics before the EMS answers", P_STR, read_only=True))
        self.declare_parameter("start_timeout_s", cfg.start.timeout_s, d(
            "give up waiting for wait_for_nodes after this [s]", P_DOUBLE, lo=0.1, hi=3600.0, read_only=True))
        self.declare_parameter("exit_when_done", False, d(
            "exit when the plant reports the cycle done (else stay until SIGINT)", P_BOOL))
        self.declare_parameter("horizon_s", 15.0, d(
            f"preview horizon of a preview strategy (mpc), at start and for a swap to it [s]: a whole "
            f"number of steps, 1 .. {MAX_HORIZON_STEPS}", P_DOUBLE, lo=1e-3, hi=3600.0, read_only=True))
        self.declare_parameter("preview_wait_s", 0.0, d(
            "lockstep: wait up to this long for a preview of the step that may still come; 0: never wait "
            "(real time)", P_DOUBLE, lo=0.0, hi=60.0, read_only=True))

    def _configure_run(self) -> None:
        """The run the strategies are checked against: plant parameters, powertrain, cycle."""
        g = self.get_parameter
        self.lookup_rule = g("lookup").value
        if self.lookup_rule not in _LOOKUPS:
            raise PolicyError(f"lookup: unknown rule {self.lookup_rule!r}; expected lookahead or nearest")
        params = load_plant_params(g("params_file").value or None)
        self._params = params
        self.dt_s = float(params.simulation.time_step_s)
        self.horizon_steps = horizon_steps_of(g("horizon_s").value, self.dt_s)
        self.params_sha256 = params.sha256
        setting_name = g("setting").value
        self.powertrain = get_setting(setting_name).powertrain if setting_name else None
        self.setting_name = setting_name or None
        self.cycle_name: str | None = None
        self.cycle_n_steps: int | None = None
        self.cycle_sha256: str | None = g("cycle_sha256").value or None
        if g("cycle").value:
            c = load_cycle(g("cycle").value)
            if self.cycle_sha256 and self.cycle_sha256 != c.sha256:
                raise PolicyError(f"cycle {c.name!r} has sha256 {c.sha256[:12]} but cycle_sha256 is "
                                  f"{self.cycle_sha256[:12]}")
            self.cycle_name, self.cycle_sha256, self.cycle_n_steps = c.name, c.sha256, c.n_steps

    def _start_strategy(self, name: str, path: str) -> ActiveStrategy:
        """The strategy at the start; a policy file is loaded here (before the loop)."""
        name = check_name(name)
        if not path and name == "dp-policy":
            raise PolicyError("policy_path: no policy file given (strategy dp-policy)")
        if name == "dp-policy":
            pol = self._load_policy(path)
            if self.powertrain is None:
                self.powertrain = pol.powertrain
            active = self._make(name, str(Path(path).resolve()), policy=pol)
            if self.lookup_rule == "lookahead":
                warm_up(active)  # compile/load before the loop
            return active
        if self.powertrain is None:
            raise PolicyError(f"setting: required for strategy {name} (the run's powertrain)")
        return self._make(name, str(Path(path).resolve()) if path else "")

    def _make_endpoints(self, cfg: Any) -> None:
        self._pub_cmd = None  # created once the plant's state publisher is matched (see run)
        self._pub_events = self.create_publisher(PolicyEvent, TOPIC_POLICY_EVENTS,
                                                 latched_qos(cfg.qos.event_depth))
        self._pub_stats = self.create_publisher(EmulationStats, TOPIC_EMS_STATS, latched_qos(cfg.qos.event_depth))
        self._srv = self.create_service(LoadPolicy, SERVICE_LOAD_POLICY, self._on_load_policy)
        self._group = PolledGroup()
        # the demand (v, a) of each step, for causal strategies; polled by the loop (a callback
        # would wake the executor thread on every reference, holding the GIL the loop needs)
        self._sub_ref = polled_subscription(self, DriveReference, TOPIC_REFERENCE, reference_qos(cfg),
                                            self._group)
        # the preview of each step (raw: decoded by PreviewCodec), polled like the reference
        self._sub_preview = polled_subscription(self, RoutePreview, TOPIC_PREVIEW, reference_qos(cfg),
                                                self._group, raw=True)
        pcodec = PreviewCodec()
        problem = pcodec.verify()
        if problem:
            self.get_logger().warning(f"RoutePreview fast CDR disabled ({problem}); using rclpy deserialization")
        self._preview_codec = None if problem else pcodec
        self._sub_state = None
        self._poller: Poller | None = None
        self._cmd = EmsCommand()
        codec = FlatCodec(PlantState)
        problem = codec.verify()
        if problem:
            self.get_logger().warning(f"PlantState fast CDR disabled ({problem}); using rclpy deserialization")
        self._codec = None if problem else codec
        self._slots = [codec.slot(n) for n in ("step", "rotor_energy_j", "mode_prev", "temp_powertrain_c", "done",
                                                 "header.sec", "header.nanosec")]

    # --- validation ---------------------------------------------------------------------
    def _load_policy(self, path: str) -> Policy:
        """Load ``path`` and check it against the run (off the loop's thread); raises
        PolicyError naming the mismatch."""
        pol = load_policy(path, expect_cycle_sha256=self.cycle_sha256,
                          expect_params_sha256=self.params_sha256, cycle_name=self.cycle_name,
                          expect_powertrain=self.powertrain, expect_n_steps=self.cycle_n_steps)
        if self.setting_name and pol.setting != self.setting_name:
            self.get_logger().warning(
                f"{path}: policy solved for setting {pol.setting!r}, the run uses {self.setting_name!r} "
                f"(same powertrain and cycle: allowed, e.g. a warm policy on a cold start)")
        return pol

    def _make(self, name: str, path: str, policy: Policy | None = None, decide: Any = None) -> ActiveStrategy:
        """The registry's strategy ``name`` for this run (``dp-policy``: on ``policy``, with
        ``decide`` if prepared already); raises MhemsError naming what does not fit."""
        options = preview_strategy_options(name, self.horizon_steps)
        source: Any = path or None
        if name == "dp-policy":
            options.update(lookup=self.lookup_rule, decide=decide)
            source = policy
        strategy = make_strategy(name, self._params.with_powertrain(self.powertrain), policy=source, **options)
        if strategy.cycle_sha256 is not None and self.cycle_sha256 is not None \
                and strategy.cycle_sha256 != self.cycle_sha256:
            raise PolicyError(f"{path}: made for cycle sha256 {strategy.cycle_sha256[:12]}, the run plays "
                              f"{self.cycle_sha256[:12]}")
        return ActiveStrategy(strategy, path)

    def _prepare_swap(self, name: str, path: str) -> ActiveStrategy:
        """What the start does, for a swap while the loop runs. A policy file is loaded and
        checked by the policy worker (a child process) and mapped here
        (``mhems_ros.transport.policy_prep``), since loading it in this process held the GIL the loop
        needs for up to 0.7 s; its prepared decision function goes to the strategy."""
        if name != "dp-policy":
            return self._make(name, path)
        from mhems_ros.transport.policy_prep import PrepareRequest, prepare_decider

        if not path:
            raise PolicyError("dp-policy: empty path")
        req = PrepareRequest(path=path, cycle_sha256=self.cycle_sha256, cycle_name=self.cycle_name,
                             params_file=self.get_parameter("params_file").value or None,
                             powertrain=self.powertrain, setting=self.setting_name, lookup=self.lookup_rule,
                             n_steps=self.cycle_n_steps)
        pol, decide = prepare_decider(req, self._params, self.get_logger().warning)
        return self._make(name, path, policy=pol, decide=decide)

    def _on_references(self, msgs: list[DriveReference]) -> None:
        """Keep each step's demand; check the cycle on the first reference (loop thread)."""
        add = self.core.add_demand
        for msg in msgs:
            add(msg.step, msg.speed_m_s, msg.accel_m_s2)
        if self._reference_seen:
            return
        self._reference_seen = True
        msg = msgs[0]
        self.n_steps = int(msg.n_steps)
        pol = self.core.active.policy
        if self.cycle_sha256 is None:
            if pol is not None:
                try:
                    pol.check(msg.cycle_sha256, cycle_name=msg.cycle_name, where=self.core.active.path)
                except PolicyError as exc:
                    self._fatal = str(exc)  # the cycle stays unknown: no command is ever sent
                    return
            with self.core.lock:
                self.cycle_name, self.cycle_sha256 = msg.cycle_name, msg.cycle_sha256
        elif msg.cycle_sha256 == self.cycle_sha256:
            if self.cycle_name is None:
                self.cycle_name = msg.cycle_name
        else:
            self._fatal = (f"the player plays cycle {msg.cycle_name!r} (sha256 {msg.cycle_sha256[:12]}) but "
                           f"the EMS was configured for {self.cycle_name or 'a cycle'} (sha256 "
                           f"{self.cycle_sha256[:12]})")

    # --- swaps ----------------------------------------------------------------------------
    def _event(self, step: int, path: str, sha: str, accepted: bool, reason: str, strategy: str) -> None:
        ev = PolicyEvent()
        ev.header.stamp = self._stamp
        ev.step = max(step, 0)
        ev.path = path
        ev.policy_sha256 = sha or ""
        ev.accepted = accepted
        ev.reason = reason
        ev.strategy = strategy
        self._pub_events.publish(ev)

    def _schedule(self, new: ActiveStrategy) -> int:
        """Make ``new`` pending for the next step boundary; returns that step."""
        eff, old = self.core.schedule(new)
        if old is not None:
            self._event(eff, old.path, old.sha256, False, f"superseded by {new.path} before step {eff}", old.name)
        self.get_logger().info(f"{new.name} {new.path or '(defaults)'} (sha256 {new.sha256[:12]}) validated; "
                               f"takes effect at step {eff}")
        return eff

    def _refuse(self, path: str, reason: str, strategy: str) -> None:
        step = self.core.next_step()
        self.get_logger().error(f"{strategy} {path} refused (the running strategy stays): {reason}")
        self._event(step, path, _file_sha(path), False, reason, strategy)

    def _on_load_policy(self, req: LoadPolicy.Request, resp: LoadPolicy.Response) -> LoadPolicy.Response:
        path = str(Path(req.path).expanduser().resolve()) if req.path else ""
        name = req.strategy or self.core.active.name
        try:
            new = self._prepare_swap(check_name(name), path)
        except MhemsError as exc:
            self._refuse(path or req.path, str(exc), name)
            resp.success = False
            resp.message = str(exc)
            resp.policy_sha256 = _file_sha(path) if path else ""
            resp.effective_step = self.core.next_step()
            return resp
        eff = self._schedule(new)
        resp.success = True
        resp.message = f"validated; takes effect at step {eff}"
        resp.policy_sha256 = new.sha256
        resp.effective_step = eff
        return resp

    def _on_set(self, params: list[Parameter]) -> Any:
        for p in params:
            if p.name == "policy_path" and self._ready:
                path = str(Path(p.value).expanduser().resolve()) if p.value else ""
                name = self.core.active.name
                try:
                    self._param_policy = self._prepare_swap(name, path)
                except MhemsError as exc:
                    self._refuse(path or p.value, str(exc), name)
                    return reject(str(exc))
        return accept()

    def _post_set(self, params: list[Parameter]) -> None:
        if not self._ready:
            return
        for p in params:
            if p.name == "policy_path" and self._param_policy is not None:
                new, self._param_policy = self._param_policy, None
                self._schedule(new)
            elif p.name == "delay_ms":
                self.delay_s = float(p.value) / 1000.0
            elif p.name == "exit_when_done":
                self.exit_when_done = bool(p.value)

    # --- the loop -----------------------------------------------------------------------
    def _wait_for_start(self) -> bool:
        """Handshake with the plant, so that neither side's first message waits for DDS
        heartbeats: (1) our state subscription has matched a plant, (2) only then the
        command publisher appears (the plant waits for it), (3) it has matched the plant's
        subscription, (4) the ``wait_for_nodes`` subscribe to our topics."""
        timeout = float(self.get_parameter("start_timeout_s").value)
        log = self.get_logger()
        t0 = time.monotonic()
        while self._sub_state.get_publisher_count() < 1:  # no timeout: a plant may come later
            if self._fatal:
                return True
            if not self.context.ok():
                raise ExternalShutdownException()
            time.sleep(0.01)
            if time.monotonic() - t0 > 10.0:
                t0 = time.monotonic()
                log.info(f"waiting for a plant on {TOPIC_STATE}")
        # KEEP_ALL: no command is overwritten before the recorder has it (mhems_ros.transport.recording)
        self._pub_cmd = self.create_publisher(EmsCommand, TOPIC_COMMAND, keep_all(command_qos(self.cfg)))
        if not wait_until(lambda: self._pub_cmd.get_subscription_count() >= 1, timeout, context=self.context):
            log.fatal(f"the plant never subscribed to {TOPIC_COMMAND}")
            return False
        if not self.wait_for_nodes:
            return True
        topics = (TOPIC_COMMAND, TOPIC_POLICY_EVENTS, TOPIC_EMS_STATS)
        ok = wait_until(lambda: not missing_subscribers(self, topics, self.wait_for_nodes),
                        timeout, context=self.context)
        if not ok:
            log.fatal("still missing: " + "; ".join(missing_subscribers(self, topics, self.wait_for_nodes)))
        return ok

    def run(self) -> int:
        """Serve commands until SIGINT (or the end of the cycle with exit_when_done)."""
        spinner = BackgroundSpinner(self).start()
        try:
            # raw: the state is decoded by FlatCodec (1-3 us) instead of the generated class
            self._sub_state = polled_subscription(self, PlantState, TOPIC_STATE, state_qos(self.cfg),
                                                  self._group, raw=True)
            self._poller = Poller(self, [self._sub_state, self._sub_ref, self._sub_preview])
            if not self._wait_for_start():
                return EXIT_PEERS
            self._publish_stats(False)
            freeze_gc()
            # a policy swap prepares its decision function in another thread: hand the GIL
            # back to the loop within 0.5 ms of its asking, not Python's default 5 ms
            sys.setswitchinterval(0.0005)
            return self._loop(spinner)
        finally:
            spinner.stop()
            if self._poller is not None:
                self._poller.destroy()

    def _loop(self, spinner: BackgroundSpinner) -> int:
        poller = self._poller
        sub, sub_ref, sub_preview = self._sub_state, self._sub_ref, self._sub_preview
        pub = self._pub_cmd
        cmd = self._cmd
        core = self.core
        log = self.get_logger()
        held: Any = None  # newest state not answered yet (waiting for the cycle check or its inputs)
        done_logged = False
        while True:
            if self._fatal:
                log.fatal(f"refusing the {core.active.name}: {self._fatal}")
                return EXIT_CONFIG
            ready = poller.wait(0.5)
            if spinner.error is not None:
                raise spinner.error
            if ready[1]:
                refs = poller.take_all(sub_ref)
                if refs:
                    self._on_references(refs)
                    if self._fatal is not None:
                        continue
            if ready[2]:
                self._on_previews(poller.take_all(sub_preview))
            if ready[0]:
                msgs = poller.take_all(sub)
                if msgs:
                    held = msgs[-1]
            if held is None:
                continue
            if self.cycle_sha256 is None:
                continue  # answer nothing before the cycle is known to match the policy
            k, e_r, mode_prev, temp_c, done, sec, nanosec = self._fields(held)
            if done:
                held = None
                if not done_logged:
                    done_logged = True
                    self._publish_stats(True)
                    log.info(f"cycle finished at step {k}: {core.commands} commands, {core.swaps} strategy swaps, "
                             f"{core.preview_fallbacks} preview fallbacks")
                if self.exit_when_done:
                    return 0
                continue
            new = core.begin_step(k)
            if new is not None:
                log.info(f"{new.name} swapped in at step {k}: {new.path or '(defaults)'} (sha256 {new.sha256[:12]})")
                self._event(k, new.path, new.sha256, True, "ok", new.name)
            inputs = core.inputs(k)
            if type(inputs) is Waiting:
                if inputs.warn:
                    log.warning(f"step {k}: waiting for its reference (the demand) on {TOPIC_REFERENCE}")
                continue
            if inputs.preview_timed_out:
                log.warning(f"step {k}: no preview after {core.preview_wait_s} s; deciding without it",
                            throttle_duration_sec=2.0)
            held = None
            stamp = self._stamp = Time(sec=sec, nanosec=nanosec)
            try:
                d = core.decide(k, e_r, mode_prev, temp_c, inputs)
            except MhemsError as exc:
                log.error(f"step {k}: no command: {exc}", throttle_duration_sec=5.0)
                continue
            if not d.feasible:
                log.error(f"step {k}: no feasible control at E_r {e_r:.1f} J, phi_pre {mode_prev}, "
                          f"theta_p {temp_c:.2f} C: engine driving sent "
                          f"({core.infeasible_decisions} such steps)", throttle_duration_sec=2.0)
            if self.delay_s > 0.0:
                time.sleep(self.delay_s)
            cmd.header.stamp = stamp
            cmd.step = k
            cmd.mode = d.mode
            cmd.sigma = d.sigma
            cmd.policy_sha256 = d.sha256
            cmd.compute_time_ms = d.compute_ms
            if not publish_or_wait(pub, cmd, 2.0):  # a full history: the recorder is far behind
                log.error(f"step {k}: command dropped: writer history full", throttle_duration_sec=2.0)
            core.sent()

    def _on_previews(self, raws: list[bytes]) -> None:
        """Keep each step's preview speeds (None for one of another step length: malformed)."""
        codec = self._preview_codec
        for raw in raws:
            t = codec.decode(raw) if codec is not None else None
            if t is None:
                m = deserialize_message(raw, RoutePreview)
                t = (0, 0, m.step, m.step_s, m.speed_m_s, m.provider)
            self.core.add_preview(t[2], t[3], t[4])

    def _publish_stats(self, finished: bool) -> None:
        """The EMS's own statistics (``/mhems/ems_stats``): the plant's fields stay 0."""
        v = self.core.stats()
        s = EmulationStats()
        s.header.stamp = self._stamp
        s.steps = v.steps
        s.n_steps = self.n_steps
        s.policy_swaps = v.policy_swaps
        s.preview_fallbacks = v.preview_fallbacks
        s.ems_decision_ms_p50 = v.ems_decision_ms_p50
        s.ems_decision_ms_p99 = v.ems_decision_ms_p99
        s.min_engine_on_s = s.min_engine_off_s = float("nan")
        s.finished = finished
        self._pub_stats.publish(s)

    def _fields(self, raw: bytes) -> tuple:
        """(k, E_r, phi_pre, theta_p, done, stamp sec, stamp nanosec) of a raw PlantState."""
        t = self._codec.decode(raw) if self._codec is not None else None
        if t is not None:
            return tuple(t[i] for i in self._slots)
        m = deserialize_message(raw, PlantState)
        return (m.step, m.rotor_energy_j, m.mode_prev, m.temp_powertrain_c, m.done, m.header.stamp.sec,
                m.header.stamp.nanosec)


def _file_sha(path: str) -> str:
    import hashlib

    try:
        with open(path, "rb") as f:
            return hashlib.sha256(f.read()).hexdigest()
    except OSError:
        return ""


def main(args: list[str] | None = None) -> int:
    """Entry point of the console script ``ems_node`` and of ``python -m mhems_ros.nodes.ems``."""
    return run_node(EmsNode, NODE_EMS, args)


if __name__ == "__main__":
    sys.exit(main())
