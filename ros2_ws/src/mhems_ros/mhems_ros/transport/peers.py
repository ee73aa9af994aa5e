"""Waiting for the peers of a node: who subscribes to what, polled from the ROS graph."""

from __future__ import annotations

import time
from typing import Any, Callable, Iterable

from rclpy.executors import ExternalShutdownException
from rclpy.node import Node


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


