"""Client of the EMS's ``/mhems/ems/load_policy`` service (``mhems policy load``)."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

from mhems.errors import MhemsError


class PolicyClientError(MhemsError):
    """No running emulation answered (service not found, timeout)."""


@dataclass(frozen=True)
class LoadResult:
    success: bool
    message: str
    policy_sha256: str
    effective_step: int
    path: str


def request_policy_load(path: str | os.PathLike, *, domain_id: int | None = None,
                        timeout_s: float = 10.0) -> LoadResult:
    """Ask the EMS of a running emulation to validate and swap in the policy ``path``.

    The path is made absolute here (the EMS may run in another directory). The EMS
    validates the file; a refusal comes back as ``success=False`` with the reason.

    Raises
    ------
    PolicyClientError
        If no EMS service answers within ``timeout_s``.
    """
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from mhems_interfaces.srv import LoadPolicy
    from mhems_ros.topics import SERVICE_LOAD_POLICY

    abs_path = str(Path(path).expanduser().resolve())
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if domain_id is None:
        domain_id = int(os.environ.get("ROS_DOMAIN_ID", "0") or 0)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node("mhems_policy_client", context=ctx, start_parameter_services=False)
        client = node.create_client(LoadPolicy, SERVICE_LOAD_POLICY)
        from rclpy.executors import SingleThreadedExecutor

        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        if not client.wait_for_service(timeout_sec=timeout_s):
            raise PolicyClientError(
                f"no running emulation on ROS domain {domain_id}: service {SERVICE_LOAD_POLICY} not "
                f"available after {timeout_s:g} s")
        future = client.call_async(LoadPolicy.Request(path=abs_path))
        deadline = time.monotonic() + timeout_s
        while not future.done():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise PolicyClientError(f"{SERVICE_LOAD_POLICY} did not answer within {timeout_s:g} s")
            executor.spin_once(timeout_sec=min(remaining, 0.1))
        r = future.result()
        executor.shutdown(timeout_sec=1.0)
        return LoadResult(bool(r.success), str(r.message), str(r.policy_sha256), int(r.effective_step), abs_path)
    finally:
        rclpy.try_shutdown(context=ctx)
