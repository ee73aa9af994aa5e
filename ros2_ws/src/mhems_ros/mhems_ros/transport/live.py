"""Watching a run live: the address of ``--live [HOST:]PORT``, the bridge's bounded queues,
and the options of ``mhems live --run-id ID``, which attaches the bridge to a run already
going (``mhems_ros.cli``).

The bridge itself (``mhems_ros.nodes.live_bridge``) serves the Foxglove WebSocket protocol
(Foxglove SDK, subprotocol ``foxglove.sdk.v1``) and forwards every topic of a run with the
ros2msg schemas of the bags. This module holds what needs no rclpy: the address rules
(loopback unless another host is spelled out), :class:`LatestQueue` (the per-channel queue
that keeps the latest messages and counts what it drops) and the command.
"""

from __future__ import annotations

import collections
import socket
import threading
from typing import Any

from mhems_ros.errors import LaunchError

#: ROS node name of the bridge
NODE_LIVE = "mhems_live"
#: the Foxglove app's default address
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
DEFAULT_ADDRESS = f"{DEFAULT_HOST}:{DEFAULT_PORT}"
#: messages kept per channel between the DDS taker and the WebSocket sender
DEFAULT_QUEUE_DEPTH = 256
#: the subprotocol the SDK's server accepts (it answers HTTP 400 to ``foxglove.websocket.v1`` alone)
SUBPROTOCOL = "foxglove.sdk.v1"
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


def parse_live_address(text: str, option: str = "--live") -> tuple[str, int]:
    """``[HOST:]PORT`` -> ``(host, port)``; the host defaults to ``127.0.0.1``.

    Parameters
    ----------
    text
        e.g. ``8765``, ``127.0.0.1:0`` (0: a free port), ``0.0.0.0:8765`` (every interface:
        spelled out on purpose).
    option
        The option the value came from, for the messages.

    Returns
    -------
    tuple
        The host and the port (0..65535).

    Raises
    ------
    LaunchError
        Naming ``option`` and the value, for an empty host, a port that is not a number or
        out of range.
    """
    raw = str(text).strip()
    host, sep, port_text = raw.rpartition(":")
    if not sep:
        host, port_text = DEFAULT_HOST, raw
    host = host.strip("[]")  # [::1]:8765
    if not host:
        raise LaunchError(f"{option} {text!r}: empty host; expected [HOST:]PORT, e.g. {DEFAULT_ADDRESS}")
    try:
        port = int(port_text)
    except ValueError:
        raise LaunchError(f"{option} {text!r}: port {port_text!r} is not a number; expected [HOST:]PORT, "
                          f"e.g. {DEFAULT_ADDRESS}") from None
    if not 0 <= port <= 65535:
        raise LaunchError(f"{option} {text!r}: port {port} is not in 0..65535")
    return host, port


def is_loopback(host: str) -> bool:
    """Whether ``host`` is the loopback (a viewer on another machine cannot connect)."""
    return host in LOOPBACK_HOSTS or host.startswith("127.")


def resolve_port(host: str, port: int, option: str = "--live") -> int:
    """``port``, or for 0 a port free on ``host`` now (asked from the OS), so that the
    launcher can print it before the bridge starts.

    Raises
    ------
    LaunchError
        If ``host`` cannot be bound (not an address of this machine).
    """
    if port:
        return port
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.bind((host, 0))
            return int(s.getsockname()[1])
    except OSError as exc:
        raise LaunchError(f"{option} {host}:0: cannot bind {host} ({exc.strerror or exc})") from None


class LatestQueue:
    """A bounded FIFO that keeps the latest ``depth`` items: a push into a full queue drops
    the oldest one and counts it. Thread-safe (one producer, one consumer).

    The DDS side of the bridge pushes, the WebSocket side pops; a consumer that falls behind
    loses the oldest messages, the producer never waits.
    """

    def __init__(self, depth: int) -> None:
        if depth < 1:
            raise ValueError(f"LatestQueue depth must be >= 1, got {depth}")
        self._items: collections.deque[Any] = collections.deque(maxlen=depth)
        self._lock = threading.Lock()
        self.pushed = 0
        self.dropped = 0

    def push(self, item: Any) -> None:
        with self._lock:
            if len(self._items) == self._items.maxlen:
                self.dropped += 1
            self._items.append(item)
            self.pushed += 1

    def pop_all(self) -> list[Any]:
        """Every queued item, oldest first; the queue is empty after."""
        with self._lock:
            items = list(self._items)
            self._items.clear()
        return items

    def __len__(self) -> int:
        return len(self._items)


def add_live_arguments(ap: Any) -> None:
    """The options of ``mhems live`` on the argparse parser ``ap``."""
    from mhems.limits import MAX_DOMAIN_ID, MAX_PORT, bounded_int

    ap.add_argument("--run-id", required=True, help="the run's id (mhems emulate --run-id, or its summary)")
    ap.add_argument("--port", type=bounded_int("MAX_PORT", 0, MAX_PORT), default=DEFAULT_PORT, help="port (default %(default)s; 0: a free one)")
    ap.add_argument("--host", default=DEFAULT_HOST,
                    help="address to bind (default %(default)s, the loopback only; 0.0.0.0 exposes the run "
                         "to every host that reaches this one)")
    ap.add_argument("--domain-id", type=bounded_int("MAX_DOMAIN_ID", 0, MAX_DOMAIN_ID), help="ROS_DOMAIN_ID of the run (default: the environment's)")


def bridge_ros_args(run_id: str, host: str, port: int) -> list[str]:
    """The ``--ros-args`` of a bridge attached to run ``run_id`` (``mhems live``), serving on
    ``host:port``: its node name, the run's remapping rules, its address.

    Raises
    ------
    RunIdError
        For a run id that is not one (``mhems_ros.transport.run_id.check_run_id``).
    """
    from mhems_ros.transport.run_id import check_run_id, remap_args

    return ["--ros-args", "-r", f"__node:={NODE_LIVE}", *remap_args(check_run_id(run_id)),
            "-p", f"host:={host}", "-p", f"port:={int(port)}"]


__all__ = ["DEFAULT_ADDRESS", "DEFAULT_HOST", "DEFAULT_PORT", "DEFAULT_QUEUE_DEPTH", "LatestQueue", "NODE_LIVE",
           "SUBPROTOCOL", "add_live_arguments", "bridge_ros_args", "is_loopback", "parse_live_address", "resolve_port"]
