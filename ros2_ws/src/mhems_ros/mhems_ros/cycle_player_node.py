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

Run on its own: ``python -m mhems_ros.cycle_player_node --ros-args -p cycle:=nedc`` (or the
console script ``mhems_cycle_player``).
"""

from __future__ import annotations

import bisect
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from mhems.bag.errors import BagError
from mhems.cycles import Cycle, load_cycle
from mhems.errors import MhemsError
from mhems_interfaces.msg import DriveReference
from mhems_ros import topics as T
from mhems_ros.recording import FLUSH_TIMEOUT_S, flush, keep_all, publish_or_wait


@dataclass(frozen=True)
class ReferenceSeries:
    """The per-step reference of a run: from a cycle, or as recorded in a bag."""

    cycle_name: str
    cycle_sha256: str
    time_s: tuple[float, ...]
    speed_m_s: tuple[float, ...]
    accel_m_s2: tuple[float, ...]
    source: str

    @property
    def n_steps(self) -> int:
        return len(self.time_s)

    @property
    def dt_s(self) -> float:
        return self.time_s[1] - self.time_s[0] if self.n_steps > 1 else 1.0

    @property
    def end_time_s(self) -> float:
        """t_n, the time at the end of the last step."""
        return self.time_s[-1] + self.dt_s


def series_from_cycle(cycle: Cycle) -> ReferenceSeries:
    n = cycle.n_steps
    return ReferenceSeries(cycle.name, cycle.sha256, tuple(float(t) for t in cycle.time_s[:n]),
                           tuple(float(v) for v in cycle.step_speed_m_s),
                           tuple(float(a) for a in cycle.step_accel_m_s2), cycle.path)


def series_from_bag(path: str | Path) -> ReferenceSeries:
    """The reference recorded on ``/mhems/reference`` in an MCAP bag.

    Raises
    ------
    BagError
        If the bag cannot be read, has no reference topic or messages, mixes cycles, or
        misses steps.
    """
    from mhems.bag.reader import read_messages

    path = Path(path)
    by_step: dict[int, Any] = {}
    names: set[tuple[str, str]] = set()
    n_steps: set[int] = set()
    try:
        for _log, _pub, m in read_messages(path, T.TOPIC_REFERENCE):
            names.add((str(m.cycle_name), str(m.cycle_sha256)))
            n_steps.add(int(m.n_steps))
            by_step.setdefault(int(m.step), m)
    except BagError as exc:
        raise BagError(f"replay: cannot take the reference from {path}: {exc}") from None
    if not by_step:
        raise BagError(f"replay: {path} has no {T.TOPIC_REFERENCE} messages")
    if len(names) > 1:
        raise BagError(f"replay: {path} mixes the references of several cycles: "
                       + ", ".join(f"{a} ({b[:12]})" for a, b in sorted(names)))
    if len(n_steps) > 1:
        raise BagError(f"replay: {path}: inconsistent n_steps in {T.TOPIC_REFERENCE}: {sorted(n_steps)}")
    n = n_steps.pop()
    missing = [k for k in range(n) if k not in by_step]
    if missing:
        head = ", ".join(map(str, missing[:10])) + (" ..." if len(missing) > 10 else "")
        raise BagError(f"replay: {path}: the recorded reference misses {len(missing)} of {n} steps ({head})")
    name, sha = names.pop()
    msgs = [by_step[k] for k in range(n)]
    return ReferenceSeries(name, sha, tuple(float(m.time_s) for m in msgs),
                           tuple(float(m.speed_m_s) for m in msgs),
                           tuple(float(m.accel_m_s2) for m in msgs), str(path))


class CyclePlayerNode(Node):
    """The cycle player. Construct, then :meth:`run`."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(T.NODE_PLAYER, **kwargs)
        d = T.descriptor
        self.declare_parameter("nodes_file", "", d(
            "node defaults YAML (empty: params/nodes.yaml)", T.P_STR, read_only=True))
        self.cfg = cfg = T.load_node_config(self.get_parameter("nodes_file").value)
        self.declare_parameter("cycle", "nedc", d(
            "cycle name (cycles/) or CSV path; ignored with replay_bag", T.P_STR, read_only=True))
        self.declare_parameter("replay_bag", "", d(
            "MCAP bag whose /mhems/reference is replayed instead of the cycle", T.P_STR, read_only=True))
        self.declare_parameter("lookahead_steps", cfg.player_lookahead_steps, d(
            "references kept published ahead of the plant", T.P_INT, lo=1, hi=cfg.qos_reference_depth - 1,
            read_only=True))
        self.declare_parameter("wait_for_nodes", "", d(
            "comma-separated nodes (e.g. the recorder) that must subscribe to the reference first",
            T.P_STR, read_only=True))
        self.declare_parameter("start_timeout_s", cfg.start_timeout_s, d(
            "give up waiting for wait_for_nodes after this [s]", T.P_DOUBLE, lo=0.1, hi=3600.0, read_only=True))
        self.declare_parameter("exit_when_done", False, d(
            "exit when /clock reaches the end of the cycle (else stay until SIGINT)", T.P_BOOL))
        self.add_post_set_parameters_callback(self._post_set)
        g = self.get_parameter
        bag = g("replay_bag").value
        self.series = series_from_bag(bag) if bag else series_from_cycle(load_cycle(g("cycle").value))
        self.lookahead = int(g("lookahead_steps").value)
        self.wait_for_nodes = T.node_list(g("wait_for_nodes").value)
        self.exit_when_done = bool(g("exit_when_done").value)
        # the whole cycle stays in the writer (transient local): no reference is overwritten
        # before every reader, the recorder included, has it (mhems_ros.recording)
        self._pub = self.create_publisher(DriveReference, T.TOPIC_REFERENCE,
                                          T.reference_qos(cfg, depth=self.series.n_steps))
        self._sub_clock = T.polled_subscription(
            self, Clock, T.TOPIC_CLOCK, QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT),
            T.PolledGroup())
        self._poller = T.Poller(self, [self._sub_clock])
        self.published = 0  # references 0..published-1 are out
        self._msg = DriveReference()
        s = self.series
        self.get_logger().info(
            f"player ready: {'replay of ' + bag if bag else 'cycle'} {s.cycle_name} (sha256 "
            f"{s.cycle_sha256[:12]}), {s.n_steps} steps, lookahead {self.lookahead}")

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
            T.stamp(m.header.stamp, s.time_s[k])
            m.step = k
            m.time_s = s.time_s[k]
            m.speed_m_s = s.speed_m_s[k]
            m.accel_m_s2 = s.accel_m_s2[k]
            m.last = k == n - 1
            self._pub.publish(m)
            self.published = k + 1

    def run(self) -> int:
        spinner = T.BackgroundSpinner(self).start()
        try:
            if self.wait_for_nodes:
                timeout = float(self.get_parameter("start_timeout_s").value)
                if not T.wait_until(lambda: not T.missing_subscribers(self, [T.TOPIC_REFERENCE],
                                                                     self.wait_for_nodes),
                                    timeout, context=self.context):
                    self.get_logger().fatal("still missing: " + "; ".join(
                        T.missing_subscribers(self, [T.TOPIC_REFERENCE], self.wait_for_nodes)))
                    return T.EXIT_PEERS
            T.freeze_gc()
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
                        self.get_logger().info(f"waiting for a plant on {T.TOPIC_CLOCK}")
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
                    self.get_logger().info(f"cycle {s.cycle_name} finished (/clock {t:.3f} s)")
                    if self.exit_when_done:
                        self._pub.wait_for_all_acked(rclpy.duration.Duration(seconds=2.0))
                        return 0
        finally:
            spinner.stop()
            self._poller.destroy()


def main(args: list[str] | None = None) -> int:
    """Entry point of ``mhems_cycle_player`` / ``python -m mhems_ros.cycle_player_node``."""
    T.die_with_parent()
    code = 0
    try:
        with T.ros_init(args=args):
            try:
                node = CyclePlayerNode()
            except (MhemsError, ParameterException) as exc:
                rclpy.logging.get_logger(T.NODE_PLAYER).fatal(f"refusing to start: {exc}")
                return T.EXIT_CONFIG
            try:
                code = node.run()
            finally:
                flush(node, FLUSH_TIMEOUT_S)  # the recorder must have everything before we leave DDS
                node.destroy_node()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    return code


if __name__ == "__main__":
    sys.exit(main())
