"""Client of the EMS's ``/mhems/ems/load_policy`` service (``mhems policy load``)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from mhems_ros.service_client import ServiceClientError, call_service


@dataclass(frozen=True)
class LoadResult:
    success: bool
    message: str
    policy_sha256: str
    effective_step: int
    path: str


def request_policy_load(path: str | os.PathLike, *, domain_id: int | None = None,
                        timeout_s: float = 10.0, run_id: str | None = None) -> LoadResult:
    """Ask the EMS of a running emulation to validate and swap in the policy ``path``.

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
    from mhems_ros.run_id import LOAD_POLICY_SERVICE_RE, run_name
    from mhems_ros.topics import SERVICE_LOAD_POLICY

    abs_path = str(Path(path).expanduser().resolve())
    name = run_name(SERVICE_LOAD_POLICY, run_id) if run_id else LOAD_POLICY_SERVICE_RE
    r = call_service(LoadPolicy, name, LoadPolicy.Request(path=abs_path),
                     node_name="mhems_policy_client", server="running emulation",
                     domain_id=domain_id, timeout_s=timeout_s)
    return LoadResult(bool(r.success), str(r.message), str(r.policy_sha256), int(r.effective_step), abs_path)


__all__ = ["LoadResult", "ServiceClientError", "request_policy_load"]
