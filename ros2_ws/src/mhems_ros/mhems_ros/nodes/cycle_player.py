"""Cycle player node: publishes the drive reference of each step on ``/mhems/reference``.

Source: a cycle (``cycle`` = name in ``cycles/`` or CSV path, via ``mhems.cycles.load_cycle``)
or, with ``replay_bag``, the ``/mhems/reference`` messages recorded in an MCAP bag (a bag
without that topic, or with an incomplete or mixed reference, is refused with the reason).

Each ``DriveReference`` carries the cycle name and sha256, k, n_steps, t_k, the step-mean
speed v_k = (v(k) + v(k+1)) / 2, a_k = (v(k+1) - v(k)) / dt and ``last``. The player keeps
``lookahead_steps`` references ahead of the plant, whose progress it reads from ``/clock``
(reliable, transient local, so a late subscriber still gets the references ahead): the
reference is never on the plant -> EMS -> plant critical path. The first ``lookahead_steps``
go out when the first /clock arrives: the plant sends /clock = 0 once its reference
subscription has matched this publisher, so the first references cannot be dropped for want
of a match (which DDS would repair only after a heartbeat period, 3 s). It knows the cycle has ended
when /clock reaches t_n (logged; ``exit_when_done`` then ends the node).

``speed_noise_m_s`` / ``speed_noise_seed``: a driver who does not follow the trace exactly
(``mhems.cycles.perturb_speed``; the reference carries the perturbed cycle's name and hash).

Route preview. With ``preview`` (a provider of ``mhems.preview``: perfect, noisy, route,
markov) and ``horizon_s``, the player publishes one ``RoutePreview`` per step on
``/mhems/preview`` (the predicted speed at t_{k+1} .. t_{k+H}, from the provider made for the
trace the driver follows, the perturbed one included), the preview of step k just before its
reference, so it travels ahead of the plant with the references (same QoS: reliable,
transient local, the whole cycle kept) and is at the EMS before x(k). The provider's options:
``preview_seed``, ``preview_sigma_kmh`` (noisy; -1: the provider's default), ``route_file``
(route), ``preview_strategy_file`` (markov). With ``replay_bag`` the previews recorded in the
bag are played instead (the same bytes' values, so a replay reproduces the decisions); a
provider is then refused (the bag's are the run's). ``preview_drop_every`` N (test hook)
leaves out the preview of every N-th step (k = N-1, 2N-1, ...).

Run on its own: ``python -m mhems_ros.nodes.cycle_player --ros-args -p cycle:=nedc`` (or ``ros2 run
mhems_ros cycle_player_node``, the console script of ``setup.py``).
"""

from __future__ import annotations

import bisect
import math
import sys
import time
from typing import Any

import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from mhems.cycles import load_cycle, perturb_speed
from mhems.errors import CycleError, StrategyError
from mhems.names import NODE_PLAYER, TOPIC_CLOCK, TOPIC_PREVIEW, TOPIC_REFERENCE
from mhems.preview import MAX_HORIZON_STEPS, horizon_steps_of, make_provider
from mhems_interfaces.msg import DriveReference, RoutePreview
from mhems_ros.transport.cdr import PreviewCodec
from mhems_ros.core.node_config import load_node_config
from mhems_ros.transport.parameters import P_BOOL, P_DOUBLE, P_INT, P_STR, descriptor
from mhems_ros.transport.peers import missing_subscribers, node_list, wait_until
from mhems_ros.transport.polling import BackgroundSpinner, PolledGroup, Poller, polled_subscription
from mhems_ros.transport.process import EXIT_PEERS, freeze_gc, run_node
from mhems_ros.transport.qos import reference_qos
from mhems_ros.core.timing import stamp
from mhems_ros.core.previews import previews_from_bag, provider_options
from mhems_ros.core.references import series_from_bag, series_from_cycle


class CyclePlayerNode(Node):
    """The cycle player. Construct, then :meth:`run`."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_PLAYER, **kwargs)
        d = descriptor
        self.declare_parameter("nodes_file", "", d(
            "node defaults YAML (empty: params/nodes.yaml)", P_STR, read_only=True))
        self.cfg = cfg = load_node_config(self.get_parameter("nodes_file").value)
        self.declare_parameter("cycle", "nedc", d(
            "cycle name (cycles/) or CSV path; ignored with replay_bag", P_STR, read_only=True))
        self.declare_parameter("replay_bag", "", d(
            "MCAP bag whose /mhems/reference is replayed instead of the cycle", P_STR, read_only=True))
        self.declare_parameter("speed_noise_m_s", 0.0, descriptor(
            "driver speed error: standard deviation of a seeded first-order error added to the cycle's "
            "speed (mhems.cycles.perturb_speed) [m/s]; 0: the cycle as it is", P_DOUBLE, lo=0.0, hi=50.0,
            read_only=True))
        self.declare_parameter("speed_noise_seed", 0, descriptor(
            "seed of the driver speed error", P_INT, lo=0, hi=2**31 - 1, read_only=True))
        self.declare_parameter("lookahead_steps", cfg.player.lookahead_steps, d(
            "references kept published ahead of the plant", P_INT, lo=1, hi=cfg.qos.reference_depth - 1,
            read_only=True))
        self.declare_parameter("wait_for_nodes", "", d(
            "comma-separated nodes (e.g. the recorder) that must subscribe to the reference first",
            P_STR, read_only=True))
        self.declare_parameter("start_timeout_s", cfg.start.timeout_s, d(
            "give up waiting for wait_for_nodes after this [s]", P_DOUBLE, lo=0.1, hi=3600.0, read_only=True))
        self.declare_parameter("exit_when_done", False, d(
            "exit when /clock reaches the end of the cycle (else stay until SIGINT)", P_BOOL))
        self.declare_parameter("preview", "", d(
            "route preview provider (mhems.preview: perfect, noisy, route, markov); empty: no preview "
            "(with replay_bag: the bag's recorded previews, if any)", P_STR, read_only=True))
        self.declare_parameter("horizon_s", 15.0, d(
            f"preview horizon [s]: a whole number of steps, 1 .. {MAX_HORIZON_STEPS}", P_DOUBLE, lo=1e-3,
            hi=3600.0, read_only=True))
        self.declare_parameter("preview_seed", -1, d(
            "seed of the noisy preview; -1: the provider's default", P_INT, lo=-1, hi=2**31 - 1, read_only=True))
        self.declare_parameter("preview_sigma_kmh", -1.0, d(
            "noisy preview: error standard deviation at 15 s of look-ahead [km/h]; -1: the provider's default",
            P_DOUBLE, lo=-1.0, hi=200.0, read_only=True))
        self.declare_parameter("route_file", "", d(
            "route preview: the route JSON (mhems route --out); empty: extracted from the cycle", P_STR,
            read_only=True))
        self.declare_parameter("preview_strategy_file", "", d(
            "markov preview: the sdp strategy file whose Markov chain forecasts", P_STR, read_only=True))
        self.declare_parameter("preview_drop_every", 0, d(
            "test: leave out the preview of every N-th step (k = N-1, 2N-1, ...); 0: none", P_INT, lo=0,
            hi=2**31 - 1, read_only=True))
        self.add_post_set_parameters_callback(self._post_set)
        g = self.get_parameter
        bag = g("replay_bag").value
        noise = float(g("speed_noise_m_s").value)
        if bag and noise:
            raise CycleError("speed_noise_m_s: applies to a cycle, not to a replayed bag")
        preview = g("preview").value
        cycle = None if bag else perturb_speed(load_cycle(g("cycle").value), noise, int(g("speed_noise_seed").value))
        self.series = series_from_bag(bag) if bag else series_from_cycle(cycle)
        # the preview of each step: a provider on the played trace, or the bag's recorded ones
        self._provider: Any = None
        if bag and preview:
            raise StrategyError(f"preview: {preview!r} with replay_bag: a replay plays the bag's recorded "
                                f"previews; leave preview empty")
        if bag:
            self._provider = previews_from_bag(bag)
        elif preview:
            sigma = float(g("preview_sigma_kmh").value)
            seed = int(g("preview_seed").value)
            opts = provider_options(seed if seed >= 0 else None, sigma if sigma >= 0 else None,
                                    g("route_file").value, g("preview_strategy_file").value)
            h = horizon_steps_of(g("horizon_s").value, self.series.dt_s)
            self._provider = make_provider(preview, cycle, h, **opts)
        self.drop_every = int(g("preview_drop_every").value)
        self._preview_codec: PreviewCodec | None = None
        self.previews_published = 0
        # created in every run, silent without a preview: the plant starts only once a
        # recorder has subscribed to every topic of the run (mhems.names.RUN_TOPICS), and a
        # recorder subscribes to a topic once it has a publisher
        self._pub_preview = self.create_publisher(RoutePreview, TOPIC_PREVIEW,
                                                  reference_qos(cfg, depth=self.series.n_steps))
        if self._provider is not None:
            codec = PreviewCodec()
            problem = codec.verify()
            if problem:
                self.get_logger().warning(f"RoutePreview fast CDR disabled ({problem}); using rclpy serialization")
            self._preview_codec = None if problem else codec
        self.lookahead = int(g("lookahead_steps").value)
        self.wait_for_nodes = node_list(g("wait_for_nodes").value)
        self.exit_when_done = bool(g("exit_when_done").value)
        # the whole cycle stays in the writer (transient local): no reference is overwritten
        # before every reader, the recorder included, has it (mhems_ros.transport.recording)
        self._pub = self.create_publisher(DriveReference, TOPIC_REFERENCE,
                                          reference_qos(cfg, depth=self.series.n_steps))
        self._sub_clock = polled_subscription(
            self, Clock, TOPIC_CLOCK, QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT),
            PolledGroup())
        self._poller = Poller(self, [self._sub_clock])
        self.published = 0  # references 0..published-1 are out
        self._msg = DriveReference()
        s = self.series
        pv = self._provider
        self.get_logger().info(
            f"player ready: {'replay of ' + bag if bag else 'cycle'} {s.cycle_name} (sha256 "
            f"{s.cycle_sha256[:12]}), {s.n_steps} steps, lookahead {self.lookahead}, preview "
            + (f"{pv.name} H={pv.horizon_steps}" + (" (recorded)" if bag else "") if pv is not None else "none"))

    def _post_set(self, params: list[Any]) -> None:
        for p in params:
            if p.name == "exit_when_done":
                self.exit_when_done = bool(p.value)

    def _publish_upto(self, stop: int) -> None:
        s = self.series
        m = self._msg
        m.cycle_name = s.cycle_name
        m.cycle_sha256 = s.cycle_sha256
        m.n_steps = s.n_steps
        n = s.n_steps
        for k in range(self.published, min(stop, n)):
            if self._provider is not None:
                self._publish_preview(k)  # before its reference: at the EMS no later than it
            stamp(m.header.stamp, s.time_s[k])
            m.step = k
            m.time_s = s.time_s[k]
            m.speed_m_s = s.speed_m_s[k]
            m.accel_m_s2 = s.accel_m_s2[k]
            m.last = k == n - 1
            self._pub.publish(m)
            self.published = k + 1

    def _publish_preview(self, k: int) -> None:
        """The preview of step k (none for a dropped step or one the bag did not record)."""
        if self.drop_every and (k + 1) % self.drop_every == 0:
            return
        speeds = self._provider.predict(k)
        if speeds is None:
            return
        s = self.series
        t = s.time_s[k]
        codec = self._preview_codec
        if codec is not None:
            sec = math.floor(t)
            ns = int(round((t - sec) * 1e9))
            if ns >= 1_000_000_000:
                sec, ns = sec + 1, ns - 1_000_000_000
            self._pub_preview.publish(codec.encode(int(sec), ns, k, s.dt_s, speeds, self._provider.name))
        else:
            msg = RoutePreview()
            stamp(msg.header.stamp, t)
            msg.step, msg.step_s, msg.provider = k, s.dt_s, self._provider.name
            msg.speed_m_s = [float(v) for v in speeds]
            self._pub_preview.publish(msg)
        self.previews_published += 1

    def run(self) -> int:
        spinner = BackgroundSpinner(self).start()
        try:
            if self.wait_for_nodes:
                timeout = float(self.get_parameter("start_timeout_s").value)
                topics = [TOPIC_REFERENCE] + ([TOPIC_PREVIEW] if self._provider is not None else [])
                if not wait_until(lambda: not missing_subscribers(self, topics, self.wait_for_nodes),
                                  timeout, context=self.context):
                    self.get_logger().fatal("still missing: " + "; ".join(
                        missing_subscribers(self, topics, self.wait_for_nodes)))
                    return EXIT_PEERS
            freeze_gc()
            s = self.series
            times = s.time_s
            end = s.end_time_s - 1e-9
            half = max(1, self.lookahead // 2)
            finished = False
            waiting_since = time.monotonic()
            while True:
                ready = self._poller.wait(1.0)
                if spinner.error is not None:
                    raise spinner.error
                if not ready[0]:
                    if self.published == 0 and time.monotonic() - waiting_since > 10.0:
                        waiting_since = time.monotonic()
                        self.get_logger().info(f"waiting for a plant on {TOPIC_CLOCK}")
                    continue
                msgs = self._poller.take_all(self._sub_clock)
                if not msgs:
                    continue
                # The first references go out on the plant's first /clock: it publishes
                # /clock = 0 once its reference subscription has matched us (see the plant).
                c = msgs[-1].clock
                t = c.sec + c.nanosec * 1e-9
                k = bisect.bisect_right(times, t + 1e-9) - 1  # the plant's current step
                if self.published < s.n_steps and self.published - k <= half:
                    if self.published == 0:
                        self.get_logger().debug(
                            f"first /clock ({t:.3f} s): publishing the first references to "
                            f"{self._pub.get_subscription_count()} matched subscriptions")
                    self._publish_upto(k + self.lookahead)
                if t >= end and not finished:
                    finished = True
                    self.get_logger().info(f"cycle {s.cycle_name} finished (/clock {t:.3f} s)"
                                           + (f", {self.previews_published} previews" if self._provider else ""))
                    if self.exit_when_done:
                        self._pub.wait_for_all_acked(rclpy.duration.Duration(seconds=2.0))
                        return 0
        finally:
            spinner.stop()
            self._poller.destroy()


def main(args: list[str] | None = None) -> int:
    """Entry point of the console script ``cycle_player_node`` and of ``python -m mhems_ros.nodes.cycle_player``."""
    return run_node(CyclePlayerNode, NODE_PLAYER, args)


if __name__ == "__main__":
    sys.exit(main())
