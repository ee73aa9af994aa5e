"""Client of the EMS's ``/mhems/ems/load_policy`` service (``mhems policy load``)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from mhems_ros.transport.service_client import ServiceClientError, call_service


@dataclass(frozen=True)
class LoadResult:
    success: bool
    message: str
    policy_sha256: str
    effective_step: int
    path: str
    strategy: str = ""


def request_policy_load(path: str | os.PathLike, *, domain_id: int | None = None,
                        timeout_s: float = 10.0, run_id: str | None = None, strategy: str = "") -> LoadResult:
    """Ask the EMS of a running emulation to validate and swap in the policy ``path`` (or the
    file of ``strategy``, a registry name: empty is the running strategy; an empty path is
    that strategy's default, e.g. params/strategies.yaml for rule-based).

    The path is made absolute here (the EMS may run in another directory). The EMS
    validates the file; a refusal comes back as ``success=False`` with the reason.
    ``run_id``: the emulation's (``/mhems/<run_id>/ems/load_policy``); None: the only
    load_policy service in the domain (several: an error naming their run ids).

    Raises
    ------
    ServiceClientError
        If no EMS service answers within ``timeout_s``.
    """
    from mhems_interfaces.srv import LoadPolicy
    from mhems_ros.transport.run_id import run_name
    from mhems.names import SERVICE_LOAD_POLICY

    abs_path = str(Path(path).expanduser().resolve()) if str(path) else ""
    name = run_name(SERVICE_LOAD_POLICY, run_id) if run_id else running_ems_services
    r = call_service(LoadPolicy, name, LoadPolicy.Request(path=abs_path, strategy=strategy),
                     node_name="mhems_policy_client", server="running emulation",
                     domain_id=domain_id, timeout_s=timeout_s)
    return LoadResult(bool(r.success), str(r.message), str(r.policy_sha256), int(r.effective_step), abs_path,
                      strategy)


def running_ems_services(node) -> set[str]:
    """The load_policy services of the EMSs ``node`` sees: by service name, and by EMS node
    (``mhems_ems`` in ``/mhems/<run_id>``, or in ``/`` when started by hand), since node names
    are discovered well before a loaded machine has announced every service endpoint."""
    from mhems_ros.transport.run_id import LOAD_POLICY_SERVICE_RE, run_name
    from mhems.names import NODE_EMS, SERVICE_LOAD_POLICY

    found = {n for n, _types in node.get_service_names_and_types() if LOAD_POLICY_SERVICE_RE.match(n)}
    for name, ns in node.get_node_names_and_namespaces():
        if name != NODE_EMS:
            continue
        if ns == "/":
            found.add(SERVICE_LOAD_POLICY)
        elif ns.startswith("/mhems/") and ns.count("/") == 2:
            try:
                found.add(run_name(SERVICE_LOAD_POLICY, ns.split("/")[2]))
            except ValueError:
                continue
    return found


__all__ = ["LoadResult", "ServiceClientError", "request_policy_load", "running_ems_services"]
