"""Bag player node ``mhems_bag_player``: republishes an MCAP bag onto its topics.

Messages are published as the recorded CDR bytes (``Publisher.publish(bytes)``), in
log-time order, with the recorded spacing divided by ``rate``; ``loop`` starts again at
the end; ``topics`` filters. With ``publish_clock`` the node publishes ``/clock`` from the
log times (the bag's own ``/clock`` topic is then not replayed) at ``clock_rate_hz`` and
before every message, so nodes with ``use_sim_time`` follow the replay. The publishers use
the recorded offered QoS (reliability, durability, depth) where the bag has it.

With ``start_paused`` the node holds before the first message until the service
``/mhems_bag_player/set_paused`` (``mhems_interfaces/srv/SetPaused``, ``mhems bag resume``)
resumes it; the same service pauses it again at any time. While paused the bag time stands
still (``/clock`` goes on repeating it). Start paused when every message must arrive:
a publisher that sees a subscriber does not mean that subscriber's reader has already
matched the publisher (DDS discovery is two-sided), and a volatile reader drops what was
sent before its side matched. The consumer knows when it has matched; the player cannot.

Run::

    python -m mhems_ros.nodes.bag_player --ros-args -p bag:=bags/run.mcap -p rate:=2.0
"""

from __future__ import annotations

import sys
import time
from typing import Any

import rclpy
import yaml
from builtin_interfaces.msg import Time
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, ParameterType
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from mhems.bag.errors import BagError
from mhems.bag.reader import iter_messages, read_summary
from mhems_interfaces.srv import SetPaused
from mhems.names import TOPIC_CLOCK
from mhems_ros.errors import PlayerConfigError
from mhems_ros.transport.polling import message_class
from mhems_ros.transport.process import use_network

NODE_NAME = "mhems_bag_player"
CLOCK_TOPIC = TOPIC_CLOCK
SET_PAUSED_SERVICE = f"/{NODE_NAME}/set_paused"


def recorded_qos(offered_yaml: str) -> QoSProfile:
    """Publisher QoS from a channel's ``offered_qos_profiles`` (default reliable, volatile, 10)."""
    try:
        profiles = yaml.safe_load(offered_yaml) if offered_yaml else None
    except yaml.YAMLError:
        profiles = None
    first = profiles[0] if isinstance(profiles, list) and profiles and isinstance(profiles[0], dict) else {}
    reliability = ReliabilityPolicy.BEST_EFFORT if first.get("reliability") == "best_effort" else ReliabilityPolicy.RELIABLE
    durability = (
        DurabilityPolicy.TRANSIENT_LOCAL if first.get("durability") == "transient_local" else DurabilityPolicy.VOLATILE
    )
    # discovery reports the publishers' history as unknown / depth 0: use a deep queue then
    depth = int(first.get("depth") or 0)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth if depth > 0 else 100,
        reliability=reliability, durability=durability,
    )


def _time_msg(ns: int) -> Time:
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


class BagPlayerNode(Node):
    """Replays a bag; :meth:`play` blocks until done (or forever with ``loop``)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        try:
            p = self._declare_and_read()
        except ParameterException as exc:
            raise PlayerConfigError(f"bad parameter: {exc}") from None
        self.bag = p["bag"]
        self.rate = p["rate"]
        self.loop = p["loop"]
        self.publish_clock = p["publish_clock"]
        self.clock_period_s = 1.0 / p["clock_rate_hz"]
        self.wait_for_subscribers_s = p["wait_for_subscribers_s"]
        # monotonic time of the pause (None: playing), and the one the pass's first message maps to
        self._paused_at: float | None = time.monotonic() if p["start_paused"] else None
        self._wall_t0: float | None = None
        try:
            summary = read_summary(self.bag)
        except BagError as exc:
            raise PlayerConfigError(f"parameter 'bag': {exc}") from None
        available = summary.topics
        wanted = p["topics"] or list(available)
        missing = [t for t in wanted if t not in available]
        if missing:
            raise PlayerConfigError(
                f"parameter 'topics': {', '.join(missing)} not in {self.bag} (topics: {', '.join(available)})"
            )
        if self.publish_clock:
            wanted = [t for t in wanted if t != CLOCK_TOPIC]
        self.topics = wanted
        self._outputs: dict[str, Any] = {}
        for topic in wanted:
            info = available[topic]
            try:
                cls = message_class(info["type"])
            except (ImportError, AttributeError, ValueError) as exc:
                raise PlayerConfigError(f"{self.bag}: type {info['type']} of {topic} is not importable ({exc})") from None
            self._outputs[topic] = self.create_publisher(cls, topic, recorded_qos(info["offered_qos_profiles"]))
        self._clock_pub = self.create_publisher(Clock, CLOCK_TOPIC, 10) if self.publish_clock else None
        self.published = 0
        self.create_service(SetPaused, SET_PAUSED_SERVICE, self._on_set_paused)
        # the node is spun only here, from play()'s waits: service calls run between messages
        self._executor = SingleThreadedExecutor(context=self.context)
        self._executor.add_node(self)
        self.get_logger().info(
            f"playing {self.bag} ({', '.join(wanted) or 'no topics'}) at rate {self.rate}"
            f"{', loop' if self.loop else ''}{', publishing /clock' if self.publish_clock else ''}"
            f"{f', paused until {SET_PAUSED_SERVICE} resumes it' if self.paused else ''}"
        )

    def _declare_and_read(self) -> dict[str, Any]:
        def desc(kind: int, text: str, **extra: Any) -> ParameterDescriptor:
            return ParameterDescriptor(type=kind, description=text, read_only=True, **extra)

        positive = [FloatingPointRange(from_value=1e-6, to_value=1e6, step=0.0)]
        self.declare_parameter("bag", "", desc(ParameterType.PARAMETER_STRING, "the .mcap file to play (required)"))
        self.declare_parameter("rate", 1.0, desc(ParameterType.PARAMETER_DOUBLE, "speed factor [-]", floating_point_range=positive))
        self.declare_parameter("loop", False, desc(ParameterType.PARAMETER_BOOL, "start again at the end"))
        self.declare_parameter(
            "topics", [""], desc(ParameterType.PARAMETER_STRING_ARRAY, "topics to play (empty: all)")
        )
        self.declare_parameter("publish_clock", False, desc(ParameterType.PARAMETER_BOOL, "publish /clock from the log times"))
        self.declare_parameter(
            "clock_rate_hz", 40.0, desc(ParameterType.PARAMETER_DOUBLE, "/clock rate while waiting [Hz]", floating_point_range=positive)
        )
        self.declare_parameter(
            "start_paused", False,
            desc(ParameterType.PARAMETER_BOOL, f"hold before the first message until {SET_PAUSED_SERVICE} resumes"),
        )
        self.declare_parameter(
            "wait_for_subscribers_s", 2.0,
            desc(ParameterType.PARAMETER_DOUBLE, "wait up to this long for every topic to have a subscriber [s]",
                 floating_point_range=[FloatingPointRange(from_value=0.0, to_value=3600.0, step=0.0)]),
        )
        get = lambda name: self.get_parameter(name).value  # noqa: E731
        bag = str(get("bag")).strip()
        if not bag:
            raise PlayerConfigError("parameter 'bag' is required (e.g. -p bag:=bags/run.mcap)")
        return {
            "bag": bag,
            "rate": float(get("rate")),
            "loop": bool(get("loop")),
            "topics": [str(t) for t in get("topics") if str(t)],
            "publish_clock": bool(get("publish_clock")),
            "clock_rate_hz": float(get("clock_rate_hz")),
            "wait_for_subscribers_s": float(get("wait_for_subscribers_s")),
            "start_paused": bool(get("start_paused")),
        }

    @property
    def paused(self) -> bool:
        return self._paused_at is not None

    def _on_set_paused(self, request: SetPaused.Request, response: SetPaused.Response) -> SetPaused.Response:
        want = bool(request.paused)
        if want != self.paused:
            now = time.monotonic()
            if want:
                self._paused_at = now
            else:
                if self._wall_t0 is not None:
                    self._wall_t0 += now - self._paused_at  # the bag time stood still meanwhile
                self._paused_at = None
            self.get_logger().info(f"{'paused' if want else 'resumed'} after {self.published} messages")
        response.paused = self.paused
        response.published = self.published
        return response

    def _idle(self, seconds: float) -> None:
        """Wait up to ``seconds``, answering service calls meanwhile."""
        self._executor.spin_once(timeout_sec=max(seconds, 0.0))

    def _wait_for_subscribers(self) -> None:
        deadline = time.monotonic() + self.wait_for_subscribers_s
        while rclpy.ok(context=self.context) and time.monotonic() < deadline:
            if all(pub.get_subscription_count() > 0 for pub in self._outputs.values()):
                return
            self._idle(0.02)
        if self.wait_for_subscribers_s > 0 and rclpy.ok(context=self.context):
            lonely = [t for t, pub in self._outputs.items() if pub.get_subscription_count() == 0]
            if lonely:
                self.get_logger().warning(
                    f"no subscriber after {self.wait_for_subscribers_s:g} s on {', '.join(lonely)}: playing anyway")

    def _bag_now_ns(self, bag_t0_ns: int) -> int:
        """The bag time now: it stands still while paused."""
        assert self._wall_t0 is not None
        now = self._paused_at if self._paused_at is not None else time.monotonic()
        return bag_t0_ns + int((now - self._wall_t0) * self.rate * 1e9)

    def _sleep_until(self, bag_t0_ns: int, due_ns: int) -> bool:
        """Wait until the bag time ``due_ns`` (of a pass that started at ``bag_t0_ns``),
        publishing /clock (never beyond ``due_ns``) and answering service calls meanwhile;
        False if the context was shut down."""
        offset_s = (due_ns - bag_t0_ns) / 1e9 / self.rate
        assert self._wall_t0 is not None
        period_s = self.clock_period_s if self._clock_pub else 0.1
        while True:
            if not rclpy.ok(context=self.context):
                return False
            remaining = self._wall_t0 + offset_s - time.monotonic()
            if not self.paused and remaining <= 0:
                return True
            self._idle(period_s if self.paused else min(remaining, period_s))
            if self._clock_pub is not None:
                self._clock_pub.publish(Clock(clock=_time_msg(min(self._bag_now_ns(bag_t0_ns), due_ns))))

    def play(self) -> int:
        """Publish the bag (again and again with ``loop``); returns the messages published."""
        self._wait_for_subscribers()
        while rclpy.ok(context=self.context):
            self._wall_t0 = time.monotonic()
            if self.paused:  # the pause counts from the start of this pass
                self._paused_at = self._wall_t0
            bag_t0_ns: int | None = None
            for m in iter_messages(self.bag, self.topics, decode=False):
                if bag_t0_ns is None:
                    bag_t0_ns = m.log_time_ns
                if not self._sleep_until(bag_t0_ns, m.log_time_ns):
                    return self.published
                if self._clock_pub is not None:
                    self._clock_pub.publish(Clock(clock=_time_msg(m.log_time_ns)))
                self._outputs[m.topic].publish(m.data)
                self.published += 1
            if not self.loop or bag_t0_ns is None:
                break
        self._flush_publishers()
        self._executor.shutdown(timeout_sec=1.0)
        return self.published

    def _flush_publishers(self, timeout_s: float = 2.0) -> None:
        """Before exiting: wait until reliable subscribers acknowledged the last messages
        (a process that exits right after ``publish`` can lose them)."""
        for pub in self._outputs.values():
            if rclpy.ok(context=self.context):
                pub.wait_for_all_acked(Duration(seconds=timeout_s))


def main(args: list[str] | None = None) -> int:
    """Play the bag until done (or SIGINT / SIGTERM); returns the exit code
    (0 done, 2 bad parameter or unreadable bag)."""
    node: BagPlayerNode | None = None
    code = 0
    if not use_network(NODE_NAME):  # before rclpy.init: the loopback profile (mhems_ros.transport.network)
        return 2
    try:
        rclpy.init(args=args)  # Jazzy's rclpy.init() is not a context manager
    except _rclpy.RCLError as exc:
        print(f"{NODE_NAME}: error: {exc}", file=sys.stderr)
        return 2
    try:
        node = BagPlayerNode()
        n = node.play()
        print(f"[{NODE_NAME}] published {n} messages", file=sys.stderr)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except PlayerConfigError as exc:
        print(f"{NODE_NAME}: error: {exc}", file=sys.stderr)
        code = 2
    except BagError as exc:
        print(f"{NODE_NAME}: error: {exc}", file=sys.stderr)
        code = 2
    except _rclpy.RCLError:  # pitfall 4: shutdown while publishing
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
