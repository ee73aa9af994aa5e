"""Live bridge node ``mhems_live``: serves every topic of a run to Foxglove over WebSocket.

Built on the Foxglove SDK's WebSocket server (``foxglove.start_server``; subprotocol
``foxglove.sdk.v1``). Each topic of the run (``mhems.names.RUN_TOPICS``: reference, preview,
command, state, stats, EMS stats, policy events, clock) is advertised on one channel under
its canonical name, with the ``ros2msg`` schema text the recorder writes into the bags
(``mhems.bag.schema.schema_text``) and message encoding ``cdr``; each message's CDR bytes go
out unchanged (nothing is decoded).

The loop never waits for a viewer:

* the subscriptions are BEST_EFFORT, KEEP_LAST ``dds_depth``: the run's reliable writers
  never hold a sample for the bridge (it never acknowledges), and a bridge starved of CPU
  loses samples in its own reader history;
* the main thread takes the raw messages (one wait set, ``take_message(raw=True)``, as the
  recorder does) into a :class:`mhems_ros.transport.live.LatestQueue` per channel, which keeps the
  latest ``queue_depth`` and counts the dropped; a sender thread drains the queues into the
  SDK, whose server keeps at most ``message_backlog_size`` messages per client and drops the
  oldest for a slow one. Garbage frames, unknown channels and broken connections are the
  SDK's to refuse; none reaches the run.

Run (the launcher does it for ``mhems emulate --live``; ``mhems live --run-id ID``)::

    python -m mhems_ros.nodes.live_bridge --ros-args -p host:=127.0.0.1 -p port:=8765
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Any

from rcl_interfaces.msg import IntegerRange, ParameterDescriptor, ParameterType
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from mhems.bag.schema import SCHEMA_ENCODING, schema_text
from mhems.names import RUN_TOPICS
from mhems_ros.errors import LaunchError
from mhems_ros.transport.live import DEFAULT_HOST, DEFAULT_PORT, DEFAULT_QUEUE_DEPTH, NODE_LIVE, LatestQueue, is_loopback
from mhems_ros.transport.polling import PolledGroup, message_class, polled_subscription
from mhems_ros.transport.process import run_node

NODE_NAME = NODE_LIVE
MESSAGE_ENCODING = "cdr"
#: how long the main loop waits on the subscriptions before it checks for a stop [s]
WAIT_S = 0.05
#: after a take, how long the main loop lets messages gather before the next wait [s]: a
#: viewer draws at about 60 Hz, and 2 ms at 2000x real time is 4 steps, well within the
#: readers' ``dds_depth`` (64)
COALESCE_S = 0.002


class LiveBridgeNode(Node):
    """Subscribes to every topic of the run and forwards it to the Foxglove WebSocket server."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        p = self._declare_parameters()
        import foxglove

        self.host, self.queue_depth = p["host"], p["queue_depth"]
        self._foxglove = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=f"mhems {self.get_namespace()}", host=p["host"], port=p["port"],
                                                context=self._foxglove, message_backlog_size=p["backlog"])
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own error type (address in use, ...)
            raise LaunchError(f"parameter 'port': cannot serve on {p['host']}:{p['port']} ({exc})") from None
        self.port = int(self.server.port)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=p["dds_depth"],
                         reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)
        group = PolledGroup()
        #: (subscription, foxglove channel, queue, canonical topic)
        self.routes: list[tuple[Any, Any, LatestQueue, str]] = []
        for topic, type_name in RUN_TOPICS.items():
            schema = foxglove.Schema(name=type_name, encoding=SCHEMA_ENCODING, data=schema_text(type_name).encode())
            channel = foxglove.Channel(topic, schema=schema, message_encoding=MESSAGE_ENCODING, context=self._foxglove)
            # the canonical name; the run's remapping rules (mhems_ros.transport.run_id) put it in the run
            sub = polled_subscription(self, message_class(type_name), topic, qos, group, raw=True)
            self.routes.append((sub, channel, LatestQueue(self.queue_depth), topic))
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._sender = threading.Thread(target=self._send_loop, name="mhems_live_sender", daemon=True)
        self._sender.start()
        self.forwarded = 0
        exposed = "" if is_loopback(self.host) else " (NOT the loopback: every host that reaches this one can watch)"
        self.get_logger().info(f"serving {len(self.routes)} topics on ws://{self.host}:{self.port}{exposed}")

    def _declare_parameters(self) -> dict[str, Any]:
        def desc(kind: int, text: str, lo: int | None = None, hi: int | None = None) -> ParameterDescriptor:
            extra = {"integer_range": [IntegerRange(from_value=lo, to_value=hi, step=0)]} if lo is not None else {}
            return ParameterDescriptor(type=kind, description=text, read_only=True, **extra)

        self.declare_parameter("host", DEFAULT_HOST, desc(
            ParameterType.PARAMETER_STRING, "address the WebSocket server binds (127.0.0.1: this machine only)"))
        self.declare_parameter("port", DEFAULT_PORT, desc(
            ParameterType.PARAMETER_INTEGER, "WebSocket port (0: a free one)", 0, 65535))
        self.declare_parameter("queue_depth", DEFAULT_QUEUE_DEPTH, desc(
            ParameterType.PARAMETER_INTEGER, "messages kept per channel for the sender; older ones are dropped",
            1, 1 << 20))
        self.declare_parameter("dds_depth", 64, desc(
            ParameterType.PARAMETER_INTEGER, "KEEP_LAST depth of the best-effort subscriptions", 1, 1 << 16))
        self.declare_parameter("backlog", 1024, desc(
            ParameterType.PARAMETER_INTEGER, "messages the server buffers per client (oldest dropped)", 1, 1 << 20))
        g = lambda name: self.get_parameter(name).value  # noqa: E731
        host = str(g("host")).strip()
        if not host:
            raise LaunchError("parameter 'host': empty")
        return {"host": host, "port": int(g("port")), "queue_depth": int(g("queue_depth")),
                "dds_depth": int(g("dds_depth")), "backlog": int(g("backlog"))}

    # --- the two sides --------------------------------------------------------------------
    def take(self, ws: Any, timeout_s: float) -> int:
        """Wait up to ``timeout_s`` on the subscriptions, queue every message taken."""
        ws.clear_entities()
        for sub, _c, _q, _t in self.routes:
            ws.add_subscription(sub.handle)
        ws.wait(max(0, int(timeout_s * 1e9)))
        n = 0
        for i, (sub, _channel, queue, _topic) in enumerate(self.routes):
            if not ws.is_ready("subscription", i):
                continue
            handle, msg_type = sub.handle, sub.msg_type
            while (taken := handle.take_message(msg_type, True)) is not None:
                data, info = taken
                queue.push((data, int(info["received_timestamp"])))
                n += 1
        if n:
            self._wake.set()
        return n

    def _send_loop(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.2)
            self._wake.clear()
            for _sub, channel, queue, _topic in self.routes:
                for data, log_time_ns in queue.pop_all():
                    channel.log(data, log_time=log_time_ns)
                    self.forwarded += 1

    def run(self) -> int:
        """Forward until SIGINT / SIGTERM / shutdown; then stop the server."""
        with self.context.handle:
            ws = _rclpy.WaitSet(len(self.routes), 0, 0, 0, 0, 0, self.context.handle)
        try:
            while self.context.ok():
                if self.take(ws, WAIT_S):
                    # let the next messages gather: one wake-up and one pass over the readers
                    # for several steps' messages instead of one per message (at 2000x real
                    # time a wake per message cost the loop's processes a quarter of the cores)
                    time.sleep(COALESCE_S)
        except _rclpy.RCLError:  # the context shut down under the wait
            if self.context.ok():
                raise
        finally:
            self.close()
        return 0

    def dropped(self) -> dict[str, int]:
        """Messages dropped per topic by the bridge's own queues (a slow sender)."""
        return {t: q.dropped for _s, _c, q, t in self.routes if q.dropped}

    def close(self) -> None:
        """Stop the sender and the server (idempotent); print what went out and was dropped."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._wake.set()
        self._sender.join(timeout=2.0)
        try:
            self.server.stop()
        except Exception:  # noqa: BLE001 - stopping anyway
            pass
        received = sum(q.pushed for _s, _c, q, _t in self.routes)
        dropped = self.dropped()
        print(f"[{NODE_NAME}] received {received}, forwarded {self.forwarded}, "
              + (f"dropped {sum(dropped.values())} ({', '.join(f'{t}: {n}' for t, n in dropped.items())})"
                 if dropped else "dropped none"), file=sys.stderr, flush=True)


def main(args: list[str] | None = None) -> int:
    """Entry point of the console script ``live_bridge_node`` and of ``python -m mhems_ros.nodes.live_bridge``."""
    return run_node(LiveBridgeNode, NODE_NAME, args)


if __name__ == "__main__":
    sys.exit(main())
