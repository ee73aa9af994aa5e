"""The network a run's DDS participants use: the loopback only (default), or any interface.

``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` limits discovery, not sockets: under it
rmw_fastrtps binds UDP on 0.0.0.0 and on every interface's address (a host on the same
network reaches those ports), and it puts its own transports in place of a Fast DDS
profile's. So every participant of a run -- the launcher's, the nodes', the clients of
``mhems policy load`` and ``mhems bag pause|resume`` -- gets a Fast DDS profile with an
interface allowlist of 127.0.0.1 (``params/fastdds_loopback.xml``: shared memory + UDPv4 on
the loopback; ``params/fastdds_udp_loopback.xml``: UDPv4 on the loopback only, for a real-time
run's loop nodes) and ``ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT``, so that rmw_fastrtps
keeps the profile's transports; discovery is unicast to 127.0.0.1, without multicast.

``MHEMS_NETWORK=any`` opens it up on purpose (e.g. nodes or tools on a second host): mhems sets
no profile, rmw_fastrtps's own transports and ``ROS_AUTOMATIC_DISCOVERY_RANGE`` apply
(docs/EMULATION.md, "Network").

Fast DDS reads its profile file once per process, when the process creates its first
participant: the environment must be in place before that, which is why node processes take
it at their start (:func:`use_in_this_process`) and the launcher hands it to its children in
their environment (:func:`dds_env`). Nothing here imports rclpy.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator, Mapping, MutableMapping

from mhems.paths import PARAMS_DIR
from mhems_ros.errors import LaunchError
from mhems_ros.core.node_config import UDP_LOOPBACK_PROFILE

#: environment variable that chooses the network (``NETWORKS``); unset: ``loopback``
NETWORK_ENV = "MHEMS_NETWORK"
LOOPBACK = "loopback"
ANY = "any"
NETWORKS = (LOOPBACK, ANY)
#: shared memory + UDPv4 on 127.0.0.1 (every participant of a run but a real-time loop node)
LOOPBACK_PROFILE = PARAMS_DIR / "fastdds_loopback.xml"
#: the variables Fast DDS reads for its default profile file (2.x; 3.x)
PROFILE_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
#: mhems's own profiles: a node that inherits one keeps it (the launcher chose it)
PROFILES = (LOOPBACK_PROFILE, UDP_LOOPBACK_PROFILE)


def network(env: Mapping[str, str] | None = None) -> str:
    """The network ``env`` (default ``os.environ``) asks for: ``loopback`` or ``any``.

    Raises
    ------
    LaunchError
        If ``MHEMS_NETWORK`` is set to anything else.
    """
    env = os.environ if env is None else env
    value = env.get(NETWORK_ENV, "").strip() or LOOPBACK
    if value not in NETWORKS:
        raise LaunchError(f"{NETWORK_ENV}={env.get(NETWORK_ENV)!r}: expected one of {', '.join(NETWORKS)}")
    return value


def dds_env(env: Mapping[str, str], *, shared_memory: bool = True) -> dict[str, str]:
    """``env`` for a process whose DDS participants bind to the loopback only.

    Parameters
    ----------
    env
        The environment to start from (not changed).
    shared_memory
        True: ``params/fastdds_loopback.xml`` (shared memory and UDP); False:
        ``params/fastdds_udp_loopback.xml`` (UDP only: a real-time run's loop nodes).

    Returns
    -------
    dict
        A copy of ``env`` with the profile in ``PROFILE_VARS``,
        ``ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT`` (rmw_fastrtps keeps the profile's
        transports then) and without ``ROS_LOCALHOST_ONLY`` (deprecated; it would put rmw's
        transports back). Under ``MHEMS_NETWORK=any`` an unchanged copy.

    Raises
    ------
    LaunchError
        For a bad ``MHEMS_NETWORK``, or a profile file that is missing.
    """
    out = dict(env)
    if network(env) == ANY:
        return out
    profile = LOOPBACK_PROFILE if shared_memory else UDP_LOOPBACK_PROFILE
    if not profile.is_file():
        raise LaunchError(f"{NETWORK_ENV}=loopback: no Fast DDS profile {profile}")
    out.pop("ROS_LOCALHOST_ONLY", None)
    out.update({var: str(profile) for var in PROFILE_VARS})
    out["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"
    return out


def inherited_profile(env: Mapping[str, str]) -> Path | None:
    """The mhems profile ``env`` already names (set by a launcher), or None."""
    value = env.get(PROFILE_VARS[0])
    if not value:
        return None
    for profile in PROFILES:
        if Path(value) == profile:
            return profile
    return None


def dds_started_in_this_process() -> bool:
    """True once this process has created a Fast DDS participant: its threads are named
    ``dds.*`` (events, receivers; the shared-memory watchdog stays after the participant is
    gone). From then on Fast DDS keeps the profiles it read; a changed environment would
    only change rmw's discovery range, which without the profile means multicast."""
    try:
        tasks = os.listdir("/proc/self/task")
    except OSError:
        return False
    for tid in tasks:
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                if f.read().startswith("dds."):
                    return True
        except OSError:
            continue
    return False


def use_in_this_process(environ: MutableMapping[str, str] | None = None) -> bool:
    """Put the loopback profile in this process's environment, for good (a node process, at
    its start): the one a launcher gave it if it is one of mhems's, else
    ``params/fastdds_loopback.xml``. Returns False (and changes nothing) under
    ``MHEMS_NETWORK=any`` or once a participant exists here (:func:`dds_started_in_this_process`).

    Raises
    ------
    LaunchError
        For a bad ``MHEMS_NETWORK`` or a missing profile.
    """
    environ = os.environ if environ is None else environ
    if network(environ) == ANY or dds_started_in_this_process():
        return False
    inherited = inherited_profile(environ)
    new = dds_env(environ, shared_memory=inherited != UDP_LOOPBACK_PROFILE)
    for key in set(environ) - set(new):
        del environ[key]
    environ.update(new)
    return True


@contextlib.contextmanager
def loopback_environ(*, shared_memory: bool = True) -> Iterator[bool]:
    """``with loopback_environ():`` around the ``rclpy.init`` and the first node of a
    process's own participant (the launcher's, a service client's): ``os.environ`` carries
    the profile meanwhile (rcl reads the discovery range at init, Fast DDS the profile at the
    first participant) and is restored after, so that a caller that is itself a long-lived
    process (a test session) is left as it was. Yields whether the profile was applied
    (False under ``MHEMS_NETWORK=any`` or if a participant already exists in this process,
    whose profiles Fast DDS has fixed).

    Raises
    ------
    LaunchError
        For a bad ``MHEMS_NETWORK`` or a missing profile.
    """
    if network() == ANY or dds_started_in_this_process():
        yield False
        return
    saved = dict(os.environ)
    new = dds_env(saved, shared_memory=shared_memory)
    try:
        for key in set(saved) - set(new):
            del os.environ[key]
        os.environ.update(new)
        yield True
    finally:
        for key in set(os.environ) - set(saved):
            del os.environ[key]
        os.environ.update(saved)


__all__ = ["ANY", "LOOPBACK", "LOOPBACK_PROFILE", "NETWORKS", "NETWORK_ENV", "PROFILES", "PROFILE_VARS",
           "UDP_LOOPBACK_PROFILE", "dds_env", "dds_started_in_this_process", "inherited_profile",
           "loopback_environ", "network", "use_in_this_process"]
