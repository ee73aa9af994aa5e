"""One service call from a short-lived client process (``mhems policy load``,
``mhems bag pause`` / ``resume``): its own context on the caller's ROS domain."""

from __future__ import annotations

import os
import time
from typing import Any, Callable

from mhems_ros.errors import ServiceClientError
from mhems_ros.transport.network import loopback_environ


def call_service(srv_type: Any, name: str | Callable[[Any], set[str]], request: Any, *, node_name: str,
                 server: str, domain_id: int | None = None, timeout_s: float = 10.0) -> Any:
    """Call service ``name`` once and return its response.

    ``name`` may be a function of the client node that returns the names of the candidate
    services it sees (e.g. the load_policy service of whichever run is there): the one
    candidate is called; several are an error.

    ``server`` names what should be answering, for the error message (e.g. "running
    emulation"). ``domain_id`` defaults to ``ROS_DOMAIN_ID`` (0 if unset).

    Raises
    ------
    ServiceClientError
        If the service is not available, or does not answer, within ``timeout_s``.
    """
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if domain_id is None:
        domain_id = int(os.environ.get("ROS_DOMAIN_ID", "0") or 0)
    ctx = rclpy.Context()
    # the client's participant binds to the loopback only (mhems_ros.transport.network): the profile is
    # read over the init and the first node
    with loopback_environ():
        rclpy.init(context=ctx, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
        try:
            node = rclpy.create_node(node_name, context=ctx, start_parameter_services=False)
        except BaseException:
            rclpy.try_shutdown(context=ctx)
            raise
    try:
        if callable(name):
            name = _find_service(node, name, server, domain_id, timeout_s)
        client = node.create_client(srv_type, name)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        if not client.wait_for_service(timeout_sec=timeout_s):
            raise ServiceClientError(
                f"no {server} on ROS domain {domain_id}: service {name} not available after {timeout_s:g} s")
        future = client.call_async(request)
        deadline = time.monotonic() + timeout_s
        while not future.done():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise ServiceClientError(f"{name} did not answer within {timeout_s:g} s")
            executor.spin_once(timeout_sec=min(remaining, 0.1))
        response = future.result()
        executor.shutdown(timeout_sec=1.0)
        return response
    finally:
        rclpy.try_shutdown(context=ctx)


#: a single match is trusted only after this long: discovery of the other participants of the
#: domain takes about a second here, and a second server seen late must not be missed
DISCOVERY_SETTLE_S = 3.0  # a loaded machine discovers a second server later than an idle one (1 s)
#: ... and only once no node has appeared or gone for this long: a loaded machine announced a
#: second run's nodes more than 3 s after the client joined (a clean-clone CI run, 2026-12-18),
#: so a fixed wait alone swapped the policy of the one run seen so far
DISCOVERY_QUIET_S = 1.0


def _find_service(node: Any, candidates: Callable[[Any], set[str]], server: str, domain_id: int,
                  timeout_s: float) -> str:
    """The one candidate service (waiting up to ``timeout_s`` for one): trusted once
    ``DISCOVERY_SETTLE_S`` have passed and the graph of nodes has been quiet for
    ``DISCOVERY_QUIET_S``, or at the deadline."""
    t0 = time.monotonic()
    deadline = t0 + timeout_s
    graph: frozenset | None = None
    changed = t0
    while True:
        now = time.monotonic()
        g = frozenset(node.get_node_names_and_namespaces())
        if g != graph:
            graph, changed = g, now
        found = sorted(candidates(node))
        if len(found) > 1:
            raise ServiceClientError(f"several {server}s on ROS domain {domain_id} ({', '.join(found)}): "
                                     f"name one (--run-id)")
        if len(found) == 1 and (now >= deadline or (now - t0 >= min(DISCOVERY_SETTLE_S, timeout_s)
                                                    and now - changed >= DISCOVERY_QUIET_S)):
            return found[0]
        if now >= deadline:
            raise ServiceClientError(f"no {server} on ROS domain {domain_id} after {timeout_s:g} s")
        time.sleep(0.05)


__all__ = ["ServiceClientError", "call_service"]
