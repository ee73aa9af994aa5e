"""MCAP recorder node ``mhems_recorder``: writes chosen topics to one ``.mcap`` file.

Thin adapter over :class:`mhems.bag.writer.BagWriter`: subscriptions are raw (the CDR
bytes are stored untouched, nothing is decoded on the hot path); ``log_time`` is the
receive time and ``publish_time`` the DDS source timestamp, both from the message info of
the two-argument callback. Topics are discovered with ``get_topic_names_and_types`` (a
timer picks up topics that appear later); the subscription QoS is adapted to the
publishers' (reliable / transient local only if every publisher offers it) and their
offered QoS and type hash go into the channel metadata.

Hot path: the subscriptions are not run by an executor; the main loop waits on them with
one reusable wait set and takes every queued message as bytes plus message info.

Crash safety: each finished chunk is handed to the OS at once, so SIGKILL loses at most
the chunk in progress: ``chunk_size_bytes`` (uncompressed) or ``flush_period_s`` of data,
whichever comes first. ``mhems bag recover FILE`` salvages the rest. SIGINT / SIGTERM /
shutdown close the file cleanly (last chunk, indexes, summary).

Run::

    python -m mhems_ros.nodes.recorder --ros-args -p output:=bags/run.mcap \\
        -p metadata_json:='{"cycle": "nedc"}'
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import sys
import time
from pathlib import Path
from typing import Any

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

from mhems.bag.errors import BagError
from mhems_ros.transport.recording import RECORDING_METADATA_NAME, GapCounter
from mhems.names import NODE_RECORDER, RUN_TOPICS, TOPIC_EMS_STATS, TOPIC_STATS
from mhems_ros.transport.polling import PolledGroup, message_class
from mhems_ros.transport.process import die_with_parent, use_network
from mhems.bag.writer import (
    DEFAULT_CHUNK_SIZE_BYTES,
    DEFAULT_TOPICS,
    RECORDER_METADATA_NAME,
    BagWriter,
    available_compressions,
    default_compression,
    qos_profile_dict,
)
from mhems_ros.errors import RecorderConfigError

NODE_NAME = NODE_RECORDER  # "mhems_recorder"
COMPRESSIONS = ("zstd", "lz4", "none")
# The recording subscriptions are KEEP_ALL: a reader never overwrites a sample it has not
# taken (a KEEP_LAST 1000 reader lost samples while the recorder was starved of CPU); when
# its history is full it stops acknowledging and the reliable writers (KEEP_ALL, see
# mhems_ros.transport.recording) keep them and send them again.
SUBSCRIPTION_DEPTH = 1000  # nominal only (KEEP_ALL ignores it); kept in the QoS dicts
# never start with less free space than this (or than 4 chunks)
MIN_FREE_BYTES = 16 * 1024 * 1024
IGNORED_TOPICS = ("/rosout", "/parameter_events")
#: MCAP metadata record with the plant's last statistics (``EmulationStats`` on
#: ``/mhems/stats``): the overrides of the plant's guard by kind and the trace miss.
PLANT_METADATA_NAME = "mhems_plant"
#: MCAP metadata record with the EMS's last statistics (``/mhems/ems_stats``): the steps it
#: decided without a valid preview (``preview_fallbacks``) and its decision time.
EMS_METADATA_NAME = "mhems_ems"


# how often the node's services (parameters) are served between takes [s]
SERVICE_PERIOD_S = 0.05


def _never_called(_msg: Any) -> None:
    pass


def _enum_name(value: Any) -> str:
    name = getattr(value, "name", str(value))
    return name.lower()


def qos_to_dict(qos: QoSProfile) -> dict[str, Any]:
    """rclpy QoS profile -> rosbag2 v9 offered-QoS dict (string enums)."""
    return qos_profile_dict(
        history=_enum_name(qos.history),
        depth=int(qos.depth),
        reliability=_enum_name(qos.reliability),
        durability=_enum_name(qos.durability),
        deadline_ns=qos.deadline.nanoseconds,
        lifespan_ns=qos.lifespan.nanoseconds,
        liveliness=_enum_name(qos.liveliness),
        liveliness_lease_duration_ns=qos.liveliness_lease_duration.nanoseconds,
        avoid_ros_namespace_conventions=qos.avoid_ros_namespace_conventions,
    )


def adapted_qos(offered: list[QoSProfile]) -> QoSProfile:
    """Subscription QoS that matches every offering publisher (rosbag2's rule)."""
    reliable = bool(offered) and all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
    transient = bool(offered) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL,
        depth=SUBSCRIPTION_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE,
        liveliness=LivelinessPolicy.AUTOMATIC,
    )


def check_output(path: Path, chunk_size_bytes: int) -> None:
    """Fail before spinning if the bag cannot be written: directory missing or read-only,
    or too little free space.

    Raises
    ------
    RecorderConfigError
    """
    directory = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise RecorderConfigError(f"parameter 'output': {path} is a directory, expected a .mcap file path")
    if not directory.is_dir():
        raise RecorderConfigError(f"parameter 'output': directory {directory} does not exist")
    if not os.access(directory, os.W_OK | os.X_OK):
        raise RecorderConfigError(f"parameter 'output': directory {directory} is not writable")
    if path.exists() and not os.access(path, os.W_OK):
        raise RecorderConfigError(f"parameter 'output': {path} exists and is not writable")
    need = max(MIN_FREE_BYTES, 4 * chunk_size_bytes)
    free = shutil.disk_usage(directory).free
    if free < need:
        raise RecorderConfigError(
            f"parameter 'output': only {free} bytes free in {directory}, need at least {need}"
        )


class RecorderNode(Node):
    """Records topics to MCAP. All parameters are read-only (fixed at start)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        p = self._declare_parameters()
        self.output = p["output"]
        self.topics: list[str] = p["topics"]
        self.record_all = "*" in self.topics
        # The launcher puts a run under its own namespace with remapping rules
        # (mhems_ros.transport.run_id): the topics are given by their canonical names, subscribed to
        # under the run's names, and stored under the canonical ones, which the bag tools
        # and --replay read.
        self._canonical = {} if self.record_all else {self.resolve_topic_name(t): t for t in self.topics}
        self.gaps = GapCounter()
        check_output(self.output, p["chunk_size_bytes"])
        if self.output.exists():
            self.get_logger().warning(f"overwriting {self.output}")
        try:
            self.writer = BagWriter(
                self.output,
                chunk_size_bytes=p["chunk_size_bytes"],
                compression=p["compression"],
                run_config=p["metadata"],
            )
            self.writer.add_metadata(
                RECORDER_METADATA_NAME,
                {
                    "node": self.get_fully_qualified_name(),
                    "topics": json.dumps(self.topics),
                    "chunk_size_bytes": str(p["chunk_size_bytes"]),
                    "flush_period_s": str(p["flush_period_s"]),
                    "compression": self.writer.compression,
                    "start_time_ns": str(time.time_ns()),
                    "host": socket.gethostname(),
                    "ros_domain_id": os.environ.get("ROS_DOMAIN_ID", "0"),
                    "ros_topics": json.dumps({c: a for a, c in self._canonical.items() if a != c}),
                },
            )
        except BagError as exc:
            raise RecorderConfigError(f"parameter 'output': {exc}") from None
        self._recording: dict[str, Any] = {}  # topic -> subscription (None: cannot record)
        self._polled: list[tuple[Any, int]] = []  # (subscription, channel id)
        self._group = PolledGroup()
        self._waitset: Any = None
        self._pending = False
        self._last_stats: bytes | None = None  # the plant's last EmulationStats (CDR), for the metadata
        self._last_ems_stats: bytes | None = None  # the EMS's (preview fallbacks), likewise
        self.discovery_period_s = p["discovery_period_s"]
        self.flush_period_s = p["flush_period_s"]
        now = time.monotonic()
        self._next_discovery = now + self.discovery_period_s
        self._next_flush = now + self.flush_period_s
        try:
            self.discover()
        except BaseException:
            self.close()  # leave a valid (empty) bag, not a truncated one
            raise
        self.get_logger().info(
            f"recording {'all topics' if self.record_all else ', '.join(self.topics)} to {self.output} "
            f"(chunks of {p['chunk_size_bytes']} B, {self.writer.compression})"
        )

    # --- parameters ------------------------------------------------------------------
    def _declare_parameters(self) -> dict[str, Any]:
        try:
            return self._declare_and_read()
        except ParameterException as exc:  # out of range, wrong type (from --ros-args)
            raise RecorderConfigError(f"bad parameter: {exc}") from None

    def _declare_and_read(self) -> dict[str, Any]:
        def desc(kind: int, text: str, **extra: Any) -> ParameterDescriptor:
            return ParameterDescriptor(type=kind, description=text, read_only=True, **extra)

        self.declare_parameter("output", "", desc(ParameterType.PARAMETER_STRING, "output .mcap file (required)"))
        self.declare_parameter(
            "topics", list(DEFAULT_TOPICS),
            desc(ParameterType.PARAMETER_STRING_ARRAY, "topics to record; '*' records every topic"),
        )
        self.declare_parameter(
            "chunk_size_bytes", DEFAULT_CHUNK_SIZE_BYTES,
            desc(ParameterType.PARAMETER_INTEGER,
                 "uncompressed chunk size [B]; a crash loses at most the chunk in progress",
                 integer_range=[IntegerRange(from_value=1, to_value=1 << 30, step=0)]),
        )
        self.declare_parameter(
            "compression", default_compression(),
            desc(ParameterType.PARAMETER_STRING, "chunk compression", additional_constraints="one of zstd, lz4, none"),
        )
        self.declare_parameter(
            "flush_period_s", 1.0,
            desc(ParameterType.PARAMETER_DOUBLE,
                 "close the chunk in progress at least this often [s] (0: only when full)",
                 floating_point_range=[FloatingPointRange(from_value=0.0, to_value=3600.0, step=0.0)]),
        )
        self.declare_parameter(
            "discovery_period_s", 0.5,
            desc(ParameterType.PARAMETER_DOUBLE, "how often to look for new topics [s]",
                 floating_point_range=[FloatingPointRange(from_value=0.01, to_value=60.0, step=0.0)]),
        )
        self.declare_parameter(
            "metadata_json", "{}",
            desc(ParameterType.PARAMETER_STRING, "run configuration, a JSON object, stored as MCAP metadata"),
        )
        get = lambda name: self.get_parameter(name).value  # noqa: E731
        output = str(get("output")).strip()
        if not output:
            raise RecorderConfigError("parameter 'output' is required (e.g. -p output:=bags/run.mcap)")
        topics = [str(t) for t in get("topics")]
        if not topics:
            raise RecorderConfigError("parameter 'topics': empty list, nothing to record")
        bad = [t for t in topics if t != "*" and not t.startswith("/")]
        if bad:
            raise RecorderConfigError(f"parameter 'topics': not absolute topic names: {', '.join(bad)}")
        compression = str(get("compression"))
        if compression not in COMPRESSIONS:
            raise RecorderConfigError(f"parameter 'compression': {compression!r} is not one of {', '.join(COMPRESSIONS)}")
        if compression not in available_compressions():
            raise RecorderConfigError(
                f"parameter 'compression': {compression!r} is not available here "
                f"(available: {', '.join(available_compressions())})"
            )
        try:
            meta = json.loads(str(get("metadata_json")) or "{}")
        except json.JSONDecodeError as exc:
            raise RecorderConfigError(f"parameter 'metadata_json': not valid JSON: {exc}") from None
        if not isinstance(meta, dict):
            raise RecorderConfigError("parameter 'metadata_json': must be a JSON object")
        metadata = {str(k): v if isinstance(v, str) else json.dumps(v) for k, v in meta.items()}
        return {
            "output": Path(output),
            "topics": topics,
            "chunk_size_bytes": int(get("chunk_size_bytes")),
            "compression": compression,
            "flush_period_s": float(get("flush_period_s")),
            "discovery_period_s": float(get("discovery_period_s")),
            "metadata": metadata,
        }

    # --- discovery -------------------------------------------------------------------
    def _wanted(self, topic: str) -> bool:
        if topic in self._recording:
            return False
        if self.record_all:
            return topic not in IGNORED_TOPICS
        return topic in self._canonical

    def discover(self) -> None:
        """Subscribe to wanted topics that have publishers now."""
        for topic, types in self.get_topic_names_and_types():
            if not self._wanted(topic):
                continue
            infos = self.get_publishers_info_by_topic(topic)
            if not infos:
                continue  # no publisher yet: its QoS decides how we subscribe
            type_name = types[0]
            if len(types) > 1:
                self.get_logger().warning(f"{topic} has several types {types}; recording {type_name}")
            infos = [i for i in infos if i.topic_type == type_name]
            try:
                cls = message_class(type_name)
            except (ImportError, AttributeError, ValueError) as exc:
                self.get_logger().error(f"cannot record {topic}: type {type_name} not importable ({exc})")
                self._recording[topic] = None
                continue
            hashes = {str(i.topic_type_hash) for i in infos} - {"INVALID"}
            try:
                channel = self.writer.add_topic(
                    self._canonical.get(topic, topic),
                    type_name,
                    qos_profiles=[qos_to_dict(i.qos_profile) for i in infos],
                    type_hash=hashes.pop() if len(hashes) == 1 else "",
                )
            except BagError as exc:
                self.get_logger().error(f"cannot record {topic}: {exc}")
                self._recording[topic] = None
                continue
            sub = self.create_subscription(
                cls, topic, _never_called, adapted_qos([i.qos_profile for i in infos]),
                callback_group=self._group, raw=True,
            )
            self._recording[topic] = sub
            self._polled.append((sub, channel, self._canonical.get(topic, topic)))
            self._waitset = None  # rebuilt with the new subscription
            self.get_logger().info(f"recording {topic} [{type_name}]")

    # --- hot path: take messages ourselves (no executor, no decode) --------------------
    def take(self, timeout_s: float) -> int:
        """Wait up to ``timeout_s`` for messages, write every queued one; returns how many.

        The subscriptions sit in a callback group no executor runs; one reusable wait set
        and ``take_message(raw=True)`` (bytes + message info) avoid the executor's cost per
        message (it caps a Python subscriber near 2-3 k msg/s here).
        """
        if not self._polled:
            time.sleep(timeout_s)
            return 0
        if self._waitset is None:
            with self.context.handle:
                self._waitset = _rclpy.WaitSet(len(self._polled), 0, 0, 0, 0, 0, self.context.handle)
        ws = self._waitset
        ws.clear_entities()
        for sub, _channel, _name in self._polled:
            ws.add_subscription(sub.handle)
        ws.wait(max(0, int(timeout_s * 1e9)))
        write = self.writer.write
        count = self.gaps.add
        n = 0
        for i, (sub, channel, name) in enumerate(self._polled):
            if not ws.is_ready("subscription", i):
                continue
            handle, msg_type = sub.handle, sub.msg_type
            while True:
                taken = handle.take_message(msg_type, True)
                if taken is None:
                    break
                data, info = taken
                write(channel, data, info["received_timestamp"], info["source_timestamp"])
                if name == TOPIC_STATS:
                    self._last_stats = data
                elif name == TOPIC_EMS_STATS:
                    self._last_ems_stats = data
                count(name, info.get("publication_sequence_number"))
                n += 1
        if n:
            self._pending = True
        return n

    def tick(self, now: float) -> None:
        """Periodic work between takes: discovery of new topics, time-bounded flush."""
        if now >= self._next_discovery:
            self._next_discovery = now + self.discovery_period_s
            self.discover()
        if self.flush_period_s > 0 and now >= self._next_flush:
            self._next_flush = now + self.flush_period_s
            if self._pending:
                self._pending = False
                self.writer.flush()

    # --- close -----------------------------------------------------------------------
    def close(self) -> None:
        """Write the last chunk, the indexes and the summary (idempotent)."""
        if getattr(self, "writer", None) is not None and not self.writer.closed:
            gaps = getattr(self, "gaps", None)
            if gaps is not None:
                self.writer.add_metadata(RECORDING_METADATA_NAME, gaps.metadata())
            plant = plant_metadata(getattr(self, "_last_stats", None))
            if plant is not None:
                self.writer.add_metadata(PLANT_METADATA_NAME, plant)
            ems = ems_metadata(getattr(self, "_last_ems_stats", None))
            if ems is not None:
                self.writer.add_metadata(EMS_METADATA_NAME, ems)
            self.writer.close()
            counts = self.writer.topic_counts()
            summary = ", ".join(f"{t}: {n}" for t, n in counts.items()) or "no topics"
            lost = {t: n for t, n in (gaps.lost if gaps else {}).items() if n}
            print(
                f"[{NODE_NAME}] closed {self.output}: {self.writer.message_count} messages ({summary}); "
                + (f"LOST {sum(lost.values())} ({', '.join(f'{t}: {n}' for t, n in lost.items())})"
                   if lost else "nothing lost"),
                file=sys.stderr,
            )


def _stats(data: bytes | None, topic: str):
    """The ``EmulationStats`` of ``topic`` decoded from its CDR bytes; None without any or if
    they do not decode (a message of another version: no record rather than no bag)."""
    if data is None:
        return None
    from rclpy.serialization import deserialize_message

    try:
        return deserialize_message(data, message_class(RUN_TOPICS[topic]))
    except Exception:  # noqa: BLE001
        return None


def plant_metadata(data: bytes | None) -> dict[str, str] | None:
    """The ``mhems_plant`` metadata record from the plant's last ``EmulationStats`` (CDR):
    steps, fuel, whether the cycle finished, the overrides by kind (JSON), the trace miss
    (JSON) and the infeasible (overridden) steps; None without statistics or if they do
    not decode."""
    from mhems.model.override import KINDS, trace_miss_figures

    s = _stats(data, TOPIC_STATS)
    if s is None:
        return None
    overrides = {k: int(getattr(s, f"overrides_{k}", 0)) for k in KINDS}
    miss = trace_miss_figures(getattr(s, "trace_miss_s", 0.0), getattr(s, "trace_miss_max_deficit_kmh", 0.0) / 3.6,
                              getattr(s, "trace_miss_distance_short_m", 0.0))
    return {"steps": str(int(s.steps)), "n_steps": str(int(s.n_steps)), "finished": json.dumps(bool(s.finished)),
            "fuel_g": repr(float(s.fuel_g)), "infeasible_steps": str(int(s.infeasible_steps)),
            "overrides": json.dumps(overrides), "trace_miss": json.dumps(miss)}


def ems_metadata(data: bytes | None) -> dict[str, str] | None:
    """The ``mhems_ems`` metadata record from the EMS's last ``EmulationStats`` (CDR): its
    commands, swaps, ``preview_fallbacks`` and decision time p50/p99 [ms]; None without
    statistics or if they do not decode."""
    s = _stats(data, TOPIC_EMS_STATS)
    if s is None:
        return None
    return {"commands": str(int(s.steps)), "policy_swaps": str(int(s.policy_swaps)),
            "preview_fallbacks": str(int(s.preview_fallbacks)), "finished": json.dumps(bool(s.finished)),
            "ems_decision_ms_p50": repr(float(s.ems_decision_ms_p50)),
            "ems_decision_ms_p99": repr(float(s.ems_decision_ms_p99))}


class _StopFlag:
    """Set by SIGINT / SIGTERM; the spin loop then drains the queues and closes the file."""

    def __init__(self) -> None:
        self.signum = 0

    def __call__(self, signum: int, _frame: object) -> None:
        self.signum = signum


def _drain(node: RecorderNode, max_s: float = 2.0) -> None:
    """Take the messages already queued (received before the stop) so none is lost."""
    deadline = time.monotonic() + max_s
    idle_rounds = 0
    while idle_rounds < 2 and time.monotonic() < deadline and rclpy.ok(context=node.context):
        idle_rounds = idle_rounds + 1 if node.take(0.05) == 0 else 0


def main(args: list[str] | None = None) -> int:
    """Run the recorder until SIGINT / SIGTERM / shutdown; returns the exit code
    (0 clean, 2 bad parameter or unwritable output, 1 write failure while recording).

    The node installs its own SIGINT/SIGTERM handlers (not rclpy's) so that on a stop it
    can still take the messages already queued before it closes the file.
    """
    node: RecorderNode | None = None
    code = 0
    stop = _StopFlag()
    if not use_network(NODE_NAME):  # before rclpy.init: the loopback profile (mhems_ros.transport.network)
        return 2
    try:
        # Jazzy's rclpy.init() is not a context manager
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except _rclpy.RCLError as exc:  # e.g. a -p value that is not valid YAML
        print(f"{NODE_NAME}: error: {exc}", file=sys.stderr)
        return 2
    old_handlers = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    die_with_parent()  # a launcher killed with SIGKILL still gets us to close the file
    executor = SingleThreadedExecutor()
    try:
        node = RecorderNode()
        executor.add_node(node)
        next_spin = 0.0
        while not stop.signum and rclpy.ok():
            node.take(0.05)
            now = time.monotonic()
            node.tick(now)
            if now >= next_spin:  # parameter services etc.; subscriptions are polled
                next_spin = now + SERVICE_PERIOD_S
                executor.spin_once(timeout_sec=0.0)
        if stop.signum:
            _drain(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RecorderConfigError as exc:
        print(f"{NODE_NAME}: error: {exc}", file=sys.stderr)
        code = 2
    except BagError as exc:  # disk full while recording, ...
        print(f"{NODE_NAME}: error: {exc}", file=sys.stderr)
        code = 1
    except _rclpy.RCLError:  # pitfall 4: "context is not valid" after an external shutdown
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            try:
                node.close()
            except BagError as exc:
                print(f"{NODE_NAME}: error: {exc}", file=sys.stderr)
                code = code or 1
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown()
        rclpy.try_shutdown()
        for sig, handler in old_handlers.items():
            signal.signal(sig, handler)
    return code


if __name__ == "__main__":
    sys.exit(main())
