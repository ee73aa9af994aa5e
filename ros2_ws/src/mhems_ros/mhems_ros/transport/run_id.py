"""Run ids: every emulation lives under its own ROS namespace, so runs never mix.

Two runs started together in one ROS domain used to share ``/mhems/state``,
``/mhems/command``, ``/clock``, ...: each plant took the other run's commands, both
reported the same mixed fuel and each bag held both runs. Now the launcher gives every run
an id (``mhems emulate --run-id ID``, default a fresh random ``r<8 hex>``) and starts its
nodes with ROS remapping rules (:func:`remap_args`)::

    node namespace       /mhems/<id>               e.g. /mhems/<id>/mhems_plant
    /mhems/<topic>   ->  /mhems/<id>/<topic>       reference, state, command, stats, policy_events
    /clock           ->  /mhems/<id>/clock         the plant's clock and every sim-time node's
    /mhems/ems/load_policy -> /mhems/<id>/ems/load_policy

The node code keeps the canonical names (``mhems.names``): rcl applies the rules to
every publisher, subscription, service and graph query of the node (rclpy's TimeSource
included). Messages of another run are therefore never delivered at all, there is nothing
to refuse or count. The recorder stores the run's topics under their canonical names (the
bag tools, ``--replay`` and bags of earlier runs keep working) and the run id in the bag's
metadata. A node started by hand without rules uses the canonical names, as before.

The launcher refuses a run id whose namespace already has live nodes in the domain.
"""

from __future__ import annotations

import re
import secrets

from mhems.names import RUN_TOPICS, SERVICE_LOAD_POLICY
from mhems_ros.errors import RunIdError


#: topics and services of a run (canonical name -> name relative to the run's namespace)
_RUN_NAMES = {name: name.removeprefix("/mhems/").lstrip("/") for name in (*RUN_TOPICS, SERVICE_LOAD_POLICY)}
_ID_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,62}$")
#: a load_policy service of any run (or of nodes started by hand: no run id)
LOAD_POLICY_SERVICE_RE = re.compile(r"^/mhems/(?:(?P<run_id>[A-Za-z][A-Za-z0-9_]*)/)?ems/load_policy$")


def new_run_id() -> str:
    """A fresh run id: ``r`` + 8 random hex digits (a valid ROS name token)."""
    return "r" + secrets.token_hex(4)


def check_run_id(run_id: str) -> str:
    """``run_id`` if it is a letter followed by up to 62 letters, digits or underscores.

    Raises
    ------
    RunIdError
    """
    if not isinstance(run_id, str) or not _ID_RE.match(run_id):
        raise RunIdError(f"--run-id: {run_id!r} is not a valid run id (a letter, then up to 62 letters, "
                         f"digits or underscores)")
    return run_id


def run_namespace(run_id: str) -> str:
    """``/mhems/<run_id>``: the namespace of the run's nodes, topics and services."""
    return f"/mhems/{check_run_id(run_id)}"


def run_name(canonical: str, run_id: str | None) -> str:
    """The name ``canonical`` (e.g. ``/mhems/state``) has in run ``run_id`` (None: itself)."""
    if not run_id:
        return canonical
    return f"{run_namespace(run_id)}/{_RUN_NAMES[canonical]}"


def remap_args(run_id: str) -> list[str]:
    """The ``--ros-args`` remapping rules that put a node into run ``run_id``."""
    ns = run_namespace(run_id)
    out = ["-r", f"__ns:={ns}"]
    for canonical, rel in _RUN_NAMES.items():
        out += ["-r", f"{canonical}:={ns}/{rel}"]
    return out


def live_nodes(node, run_id: str) -> list[str]:
    """Fully qualified names of the nodes that ``node`` sees in the run's namespace
    (``node`` itself excluded)."""
    ns = run_namespace(run_id)
    me = node.get_fully_qualified_name()
    out = []
    for name, namespace in node.get_node_names_and_namespaces():
        fq = f"{namespace.rstrip('/')}/{name}"
        if (namespace == ns or namespace.startswith(ns + "/")) and fq != me:
            out.append(fq)
    return sorted(out)


__all__ = ["LOAD_POLICY_SERVICE_RE", "RunIdError", "check_run_id", "live_nodes", "new_run_id", "remap_args",
           "run_name", "run_namespace"]
