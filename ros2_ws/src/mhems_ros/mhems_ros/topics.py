"""What the mhems nodes share: topic names, QoS profiles, the node defaults of
``params/nodes.yaml``, the fallback rule, and the small rclpy helpers of the hot loops.

Message flow (docs/EMULATION.md has the full picture)::

    player --/mhems/reference (k .. k+lookahead, transient local)--> plant, EMS
    plant  --/mhems/state (x(k))--> EMS --/mhems/command (u(k))--> plant
    plant  --/clock, /mhems/stats-->            EMS --/mhems/policy_events-->

Hot loops. ``SingleThreadedExecutor.spin_once`` rebuilds its wait set and a timeout timer on
every call (about 0.5 ms per message here), which would cap the lockstep loop near 700
steps/s. The plant and the EMS therefore take their critical-path messages themselves: the
subscription sits in a :class:`PolledGroup` (never executed by an executor), a
:class:`Poller` waits on it with one reusable wait set and takes the messages, and
everything else of the node (parameter services, the policy service, rare topics) runs in
a :class:`BackgroundSpinner` thread.
"""

from __future__ import annotations

import contextlib
import ctypes
import enum
import math
import os
import signal
import threading
import time
import typing
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Callable, Iterable

import rclpy
from rclpy.callback_groups import CallbackGroup
from rclpy.executors import ExternalShutdownException, ShutdownException, SingleThreadedExecutor
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy,
)
from rclpy.signals import SignalHandlerGuardCondition
from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType, SetParametersResult,
)
from rclpy.duration import Duration

from mhems.errors import ParameterError
from mhems.params import PARAMS_DIR, check_value, field_spec, read_yaml

# --- names --------------------------------------------------------------------------
TOPIC_REFERENCE = "/mhems/reference"
TOPIC_STATE = "/mhems/state"
TOPIC_COMMAND = "/mhems/command"
TOPIC_STATS = "/mhems/stats"
TOPIC_POLICY_EVENTS = "/mhems/policy_events"
TOPIC_CLOCK = "/clock"
SERVICE_LOAD_POLICY = "/mhems/ems/load_policy"

#: Every topic of a run, with its type (the recorder's default topic list).
RUN_TOPICS = {
    TOPIC_REFERENCE: "mhems_interfaces/msg/DriveReference",
    TOPIC_STATE: "mhems_interfaces/msg/PlantState",
    TOPIC_COMMAND: "mhems_interfaces/msg/EmsCommand",
    TOPIC_STATS: "mhems_interfaces/msg/EmulationStats",
    TOPIC_POLICY_EVENTS: "mhems_interfaces/msg/PolicyEvent",
    TOPIC_CLOCK: "rosgraph_msgs/msg/Clock",
}

NODE_PLAYER = "mhems_player"
NODE_PLANT = "mhems_plant"
NODE_EMS = "mhems_ems"
NODE_RECORDER = "mhems_recorder"

CLOCK_MODES = ("lockstep", "realtime")
DEFAULT_NODES_FILE = PARAMS_DIR / "nodes.yaml"

#: Exit code of a node that refuses its configuration (bad policy, cycle, bag, parameter).
EXIT_CONFIG = 2
#: Exit code of a node whose peers never showed up within ``start.timeout_s``.
EXIT_PEERS = 3


class FallbackRule(str, enum.Enum):
    """What the plant applies when a command is late or missing (``fallback.rule``)."""

    #: the last applied command if ``step`` finds it feasible now, else engine driving
    HOLD_LAST = "hold-last"
    #: engine driving (mode 3, sigma 0) always
    ENGINE = "engine"


FALLBACK_RULES = tuple(r.value for r in FallbackRule)
ENGINE_COMMAND = (3, 0.0)


# --- params/nodes.yaml --------------------------------------------------------------
@dataclass(frozen=True)
class NodeConfig:
    """The validated contents of ``params/nodes.yaml`` (keys ``section.name``)."""

    lockstep_command_timeout_s: float = field_spec(gt=0.0, le=3600.0)
    realtime_rtf: float = field_spec(gt=0.0, le=1e6)
    realtime_deadline_fraction: float = field_spec(gt=0.0, le=1.0)
    realtime_max_deadline_misses: int = field_spec(ge=0, le=100000000)
    realtime_sched_priority: int = field_spec(ge=0, le=99)
    fallback_rule: str = field_spec(choices=FALLBACK_RULES)
    start_timeout_s: float = field_spec(gt=0.0, le=3600.0)
    qos_reference_depth: int = field_spec(ge=2, le=100000)
    qos_state_depth: int = field_spec(ge=1, le=100000)
    qos_command_depth: int = field_spec(ge=1, le=100000)
    qos_event_depth: int = field_spec(ge=1, le=100000)
    player_lookahead_steps: int = field_spec(ge=1, le=100000)
    stats_period_s: float = field_spec(gt=0.0, le=3600.0)
    clock_lockstep_every_steps: int = field_spec(ge=1, le=1000000)
    clock_realtime_every_steps: int = field_spec(ge=1, le=1000000)
    ems_liveliness_lease_s: float = field_spec(gt=0.0, le=3600.0)
    launcher_grace_s: float = field_spec(gt=0.0, le=600.0)
    launcher_recorder_grace_s: float = field_spec(gt=0.0, le=600.0)
    source: str = ""


_SECTIONS = ("lockstep", "realtime", "fallback", "start", "qos", "player", "stats", "clock",
             "ems", "launcher")


def load_node_config(path: str | os.PathLike | None = None) -> NodeConfig:
    """Load and validate the node defaults (``params/nodes.yaml`` when ``path`` is empty).

    Raises
    ------
    ParameterError
        Naming the file and the dotted key of an unknown, missing or bad value.
    """
    path = Path(path) if path else DEFAULT_NODES_FILE
    raw = read_yaml(path)
    if not isinstance(raw, dict):
        raise ParameterError(f"{path}: expected a mapping of sections {list(_SECTIONS)}")
    unknown = sorted(set(raw) - set(_SECTIONS))
    if unknown:
        raise ParameterError(f"{path}: {unknown[0]}: unknown section (known: {', '.join(_SECTIONS)})")
    values: dict[str, Any] = {}
    hints = typing.get_type_hints(NodeConfig)
    for f in fields(NodeConfig):
        if f.name == "source":
            continue
        section = next(s for s in _SECTIONS if f.name.startswith(s + "_"))
        key = f.name[len(section) + 1:]
        where = f"{path}: {section}.{key}"
        sec = raw.get(section)
        if not isinstance(sec, dict):
            raise ParameterError(f"{path}: {section}: missing section or not a mapping")
        known = [g.name[len(section) + 1:] for g in fields(NodeConfig) if g.name.startswith(section + "_")]
        extra = sorted(set(sec) - set(known))
        if extra:
            raise ParameterError(f"{path}: {section}.{extra[0]}: unknown key (known: {', '.join(known)})")
        if key not in sec:
            raise ParameterError(f"{where}: missing key")
        values[f.name] = check_value(where, hints[f.name], dict(f.metadata), sec[key])
    cfg = NodeConfig(**values, source=str(path))
    if cfg.qos_reference_depth <= cfg.player_lookahead_steps:
        raise ParameterError(
            f"{path}: qos.reference_depth: must exceed player.lookahead_steps "
            f"({cfg.player_lookahead_steps}), got {cfg.qos_reference_depth}")
    for key in ("lockstep_every_steps", "realtime_every_steps"):
        every = getattr(cfg, f"clock_{key}")
        if every > max(1, cfg.player_lookahead_steps // 2):
            raise ParameterError(
                f"{path}: clock.{key}: must be <= player.lookahead_steps / 2 "
                f"({cfg.player_lookahead_steps // 2}): the player tops its references up on /clock, "
                f"got {every}")
    return cfg


# --- QoS ----------------------------------------------------------------------------
def reference_qos(cfg: NodeConfig, depth: int = 0) -> QoSProfile:
    """Reliable, transient local: a late subscriber still gets the references ahead
    (``depth``: at least that deep; the player keeps the whole cycle)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(cfg.qos_reference_depth, depth),
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def state_qos(cfg: NodeConfig) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=cfg.qos_state_depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def command_qos(cfg: NodeConfig) -> QoSProfile:
    """Reliable, with an automatic liveliness lease so that the plant notices a killed EMS."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=cfg.qos_command_depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE,
                      liveliness=LivelinessPolicy.AUTOMATIC,
                      liveliness_lease_duration=Duration(seconds=cfg.ems_liveliness_lease_s))


def latched_qos(depth: int) -> QoSProfile:
    """Statistics and policy events: a late subscriber gets the last ``depth`` messages."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def clock_qos() -> QoSProfile:
    """What rclpy's TimeSource subscribes with, offered reliably (compatible with it)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


# --- parameters ---------------------------------------------------------------------
def descriptor(description: str, kind: int, *, lo: float | None = None, hi: float | None = None,
               read_only: bool = False, choices: Iterable[str] | None = None) -> ParameterDescriptor:
    """A parameter descriptor with type, range (enforced by rclpy) and description."""
    d = ParameterDescriptor(description=description, type=kind, read_only=read_only)
    if choices is not None:
        d.additional_constraints = "one of: " + ", ".join(choices)
    if lo is not None and hi is not None:
        if kind == ParameterType.PARAMETER_INTEGER:
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
        else:
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    return d


P_STR = ParameterType.PARAMETER_STRING
P_DOUBLE = ParameterType.PARAMETER_DOUBLE
P_INT = ParameterType.PARAMETER_INTEGER
P_BOOL = ParameterType.PARAMETER_BOOL


def reject(reason: str) -> SetParametersResult:
    return SetParametersResult(successful=False, reason=reason)


def accept() -> SetParametersResult:
    return SetParametersResult(successful=True)


def check_choice(name: str, value: str, choices: Iterable[str]) -> str | None:
    """None if ``value`` is one of ``choices``, else the rejection reason."""
    choices = tuple(choices)
    if value not in choices:
        return f"{name}: unknown value {value!r}; expected one of {', '.join(choices)}"
    return None


# --- hot-loop helpers -----------------------------------------------------------------
class PolledGroup(CallbackGroup):
    """Callback group that no executor ever executes: its entities are taken by a Poller."""

    def can_execute(self, entity: Any) -> bool:
        return False

    def beginning_execution(self, entity: Any) -> bool:
        return False

    def ending_execution(self, entity: Any) -> None:
        pass


def _ignore(_msg: Any) -> None:  # the callback a polled subscription never calls
    pass


def polled_subscription(node: Node, msg_type: Any, topic: str, qos: QoSProfile, group: PolledGroup,
                        **kwargs: Any):
    return node.create_subscription(msg_type, topic, _ignore, qos, callback_group=group, **kwargs)


class Poller:
    """Waits on a few polled subscriptions with one reusable wait set and takes messages.

    The wait set also holds a wake-up guard condition (:meth:`wake`, from other threads)
    and rclpy's SIGINT guard condition, so that a long wait still ends on Ctrl-C.
    """

    def __init__(self, node: Node, subscriptions: list[Any], events: list[Any] = ()) -> None:
        self._context = node.context
        self._subs = list(subscriptions)
        # QoS event handlers (EventHandler of a PolledGroup): waited on here and their callbacks
        # called from wait(). An executor must not wait on the event of a polled subscription:
        # in rmw_fastrtps the event shares the subscription's listener, so every message
        # would wake that executor, which finds no event and spins until the data is taken.
        self._events = list(events)
        self._wake = GuardCondition(None, None, context=self._context)
        self._sigint = SignalHandlerGuardCondition(self._context)
        with self._context.handle:
            self._ws = _rclpy.WaitSet(len(self._subs), 2, 0, 0, 0, len(self._events), self._context.handle)
        self._ready = [False] * len(self._subs)

    def wake(self) -> None:
        self._wake.trigger()

    def wait(self, timeout_s: float) -> list[bool]:
        """Block until a subscription has data, a wake-up, or ``timeout_s`` (< 0: forever).

        Returns which subscriptions have data. Raises ExternalShutdownException when the
        context was shut down (e.g. by SIGINT).
        """
        ws = self._ws
        ws.clear_entities()
        for sub in self._subs:
            ws.add_subscription(sub.handle)
        ws.add_guard_condition(self._wake.handle)
        ws.add_guard_condition(self._sigint.handle)
        for ev in self._events:
            ev.add_to_wait_set(ws)
        ws.wait(-1 if timeout_s < 0 else max(0, int(timeout_s * 1e9)))
        if not self._context.ok():
            raise ExternalShutdownException()
        for i in range(len(self._subs)):
            self._ready[i] = ws.is_ready("subscription", i)
        for ev in self._events:
            if ev.is_ready(ws):
                info = ev.take_data()
                if info is not None:
                    ev.callback(info)
        return self._ready

    @staticmethod
    def take(sub: Any) -> Any:
        """The next message of ``sub``, or None if it has none."""
        taken = sub.handle.take_message(sub.msg_type, sub.raw)
        return None if taken is None else taken[0]

    def take_all(self, sub: Any) -> list[Any]:
        out = []
        while True:
            msg = self.take(sub)
            if msg is None:
                return out
            out.append(msg)

    def destroy(self) -> None:
        for ev in self._events:
            try:
                ev.destroy()
            except Exception:  # noqa: BLE001 - already gone at shutdown
                pass
        for gc in (self._sigint, self._wake):
            try:
                gc.destroy()
            except Exception:  # noqa: BLE001 - already gone at shutdown
                pass


class BackgroundSpinner:
    """Runs a SingleThreadedExecutor for one node in a daemon thread (services, parameters,
    rare topics), leaving the main thread to the node's hot loop."""

    def __init__(self, node: Node) -> None:
        self._node = node
        self._executor = SingleThreadedExecutor(context=node.context)
        self._executor.add_node(node)
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=f"{node.get_name()}-spin", daemon=True)

    def start(self) -> "BackgroundSpinner":
        self._thread.start()
        return self

    def _run(self) -> None:
        ctx = self._node.context
        try:
            while not self._stop.is_set() and ctx.ok():
                self._executor.spin_once(timeout_sec=0.1)
        except (ExternalShutdownException, ShutdownException, KeyboardInterrupt):
            pass
        except BaseException as exc:  # noqa: BLE001 - reported by the main thread
            if ctx.ok() and not self._stop.is_set():
                self.error = exc
                self._node.get_logger().error(f"background executor failed: {exc!r}")

    def stop(self) -> None:
        self._stop.set()
        try:
            self._executor.wake()
        except Exception:  # noqa: BLE001 - context already invalid
            pass
        self._thread.join(timeout=2.0)
        try:
            self._executor.shutdown(timeout_sec=1.0)
        except Exception:  # noqa: BLE001
            pass


# --- fast CDR for flat messages -----------------------------------------------------------
_CDR_HEADER = b"\x00\x01\x00\x00"  # plain CDR, little endian
_PRIMITIVES = {"boolean": ("?", 1), "octet": ("B", 1), "char": ("B", 1), "uint8": ("B", 1), "int8": ("b", 1),
               "uint16": ("H", 2), "int16": ("h", 2), "uint32": ("I", 4), "int32": ("i", 4),
               "uint64": ("Q", 8), "int64": ("q", 8), "float": ("f", 4), "double": ("d", 8)}


class FlatCodec:
    """CDR encoding of a message made of a ``std_msgs/Header`` (empty ``frame_id``) and
    primitive fields, with one ``struct`` format.

    The generated Python message classes cost 40-150 us per PlantState to (de)serialize
    (one Python property per field); this costs 1-3 us. The layout is derived from the
    message's own field list, and :meth:`verify` checks it against rclpy's serializer, so
    a node uses it only when it reproduces the generated type support exactly.

    ``values`` is the list a publisher fills (``slot(name)`` gives the index; a header
    ``h`` has slots ``h.sec`` and ``h.nanosec``); :meth:`encode` packs it.
    :meth:`decode` returns the tuple of the same slots, or None for a message it does not
    cover (a non-empty frame_id), which the caller then deserializes the usual way.
    """

    def __init__(self, msg_type: Any) -> None:
        import struct

        fmt = ["<"]
        offset = 0
        slots: list[tuple[str | None, Any]] = []  # (name, constant) per struct item
        for name, typ in msg_type.get_fields_and_field_types().items():
            if typ == "std_msgs/Header":
                items = [("i", 4, f"{name}.sec", 0), ("I", 4, f"{name}.nanosec", 0),
                         ("I", 4, None, 1), ("B", 1, None, 0)]  # frame_id "": length 1, NUL
            elif typ in _PRIMITIVES:
                code, size = _PRIMITIVES[typ]
                items = [(code, size, name, False if code == "?" else 0)]
            else:
                raise TypeError(f"{msg_type.__name__}.{name}: type {typ} is not flat")
            for code, size, slot, const in items:
                pad = (-offset) % size
                if pad:
                    fmt.append(f"{pad}x")
                    offset += pad
                fmt.append(code)
                offset += size
                slots.append((slot, const))
        self.msg_type = msg_type
        self._struct = struct.Struct("".join(fmt))
        self._names = [n for n, _ in slots]
        self._index = {n: i for i, n in enumerate(self._names) if n is not None}
        self._frame_len_slot = next(i for i, (n, c) in enumerate(slots) if n is None and c == 1) \
            if any(n is None for n, _ in slots) else None
        self.values: list[Any] = [c for _, c in slots]
        self.size = len(_CDR_HEADER) + self._struct.size

    def slot(self, name: str) -> int:
        return self._index[name]

    def encode(self, values: list[Any] | None = None) -> bytes:
        return _CDR_HEADER + self._struct.pack(*(self.values if values is None else values))

    def decode(self, data: bytes) -> tuple | None:
        if len(data) != self.size or data[:2] != _CDR_HEADER[:2]:
            return None
        t = self._struct.unpack_from(data, 4)
        if self._frame_len_slot is not None and t[self._frame_len_slot] != 1:
            return None
        return t

    def verify(self) -> str | None:
        """Compare with rclpy's (de)serialization on a message with a distinct value in
        every field; None if they agree, else what differs."""
        from rclpy.serialization import deserialize_message, serialize_message

        msg = self.msg_type()
        values = list(self.values)
        for i, name in enumerate(self._names):
            if name is None:
                continue
            field, _, sub = name.partition(".")
            if sub:
                v = 1000 + i
                setattr(getattr(msg, field).stamp, sub, v)
            else:
                typ = self.msg_type.get_fields_and_field_types()[field]
                v = bool(i % 2) if typ == "boolean" else (i + 0.25 if typ in ("double", "float") else i + 1)
                setattr(msg, field, v)
            values[i] = v
        ours = self.decode(serialize_message(msg))
        if ours is None or list(ours) != values:
            return f"decode: {ours} != {values}"
        back = deserialize_message(self.encode(values), self.msg_type)
        if back != msg:
            return "encode: rclpy decodes other values"
        return None


# --- peers ----------------------------------------------------------------------------
def node_list(value: str) -> list[str]:
    """The node names of a comma-separated parameter value."""
    return [n.strip() for n in value.split(",") if n.strip()]


def _matches(name: str, namespace: str, wanted: str) -> bool:
    if wanted.startswith("/"):
        full = (namespace.rstrip("/") + "/" + name) if namespace not in ("", "/") else "/" + name
        return full == wanted
    return name == wanted


def subscribed(node: Node, topic: str, wanted_nodes: Iterable[str]) -> list[str]:
    """Those of ``wanted_nodes`` that ``node`` has not yet seen subscribe to ``topic``."""
    infos = node.get_subscriptions_info_by_topic(topic)
    return [w for w in wanted_nodes
            if not any(_matches(i.node_name, i.node_namespace, w) for i in infos)]


def missing_subscribers(node: Node, topics: Iterable[str], wanted_nodes: Iterable[str]) -> list[str]:
    """``topic <- node`` strings for each wanted node not yet seen on each topic."""
    wanted = list(wanted_nodes)
    return [f"{t} <- {w}" for t in topics for w in subscribed(node, t, wanted)]


def wait_until(predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.02,
               context: Any = None) -> bool:
    """Poll ``predicate`` (graph queries need no spinning) until true or timeout."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        if context is not None and not context.ok():
            raise ExternalShutdownException()
        time.sleep(poll_s)


# --- processes ------------------------------------------------------------------------
def _interrupt(_signum: int, _frame: Any) -> None:
    raise KeyboardInterrupt


@contextlib.contextmanager
def ros_init(args: list[str] | None = None):
    """``with ros_init(args=args):`` -- what ``with rclpy.init(args=args):`` does in newer
    rclpy (Jazzy's ``rclpy.init`` returns None): init the default context, shut it down after.

    SIGINT and SIGTERM raise KeyboardInterrupt in the main thread instead of going to
    rclpy's handler, which shuts the context down at once: a node must still be able to
    flush its writers (``mhems_ros.recording.flush``) before it leaves, or the recorder
    loses what it had not acknowledged yet.
    """
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    old = {sig: signal.signal(sig, _interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        rclpy.try_shutdown()
        for sig, handler in old.items():
            signal.signal(sig, handler)


PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """If started by the launcher (``MHEMS_PARENT_PID`` set), get SIGINT when it dies.

    The launcher stops its children itself; this covers a launcher killed with SIGKILL.
    Linux only; a no-op elsewhere.
    """
    parent = os.environ.get("MHEMS_PARENT_PID")
    if not parent:
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGINT, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if str(os.getppid()) != parent:  # the parent died before prctl: act now
        os.kill(os.getpid(), signal.SIGINT)


def freeze_gc() -> None:
    """Collect once, then move every object alive into the collector's permanent generation.

    After start-up (rclpy, numpy, numba: ~10^6 objects) a full collection pauses a node
    for 60-120 ms -- several real-time periods at rtf 100. Frozen, the later collections
    only scan what the loop itself allocates.
    """
    import gc

    gc.collect()
    gc.freeze()


def stamp(t_msg: Any, t_s: float) -> None:
    """Set a ``builtin_interfaces/Time`` (e.g. ``header.stamp``) to sim time ``t_s`` [s]."""
    sec = math.floor(t_s)
    ns = int(round((t_s - sec) * 1e9))
    if ns >= 1_000_000_000:
        sec, ns = sec + 1, ns - 1_000_000_000
    t_msg.sec = int(sec)
    t_msg.nanosec = ns


def percentile(sorted_values: list[float], q: float) -> float:
    """Nearest-rank percentile of an already sorted list (0 for an empty list)."""
    if not sorted_values:
        return 0.0
    rank = max(1, math.ceil(q / 100.0 * len(sorted_values)))
    return sorted_values[min(rank, len(sorted_values)) - 1]
