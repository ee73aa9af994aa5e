"""A node's process: ROS init and shutdown, the launcher's death, the garbage collector,
exit codes, and ``run_node``, the ``main()`` of every node."""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
from typing import Any, Callable

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException

from mhems.errors import MhemsError

#: Exit code of a node that refuses its configuration (bad policy, cycle, bag, parameter).
EXIT_CONFIG = 2
#: Exit code of a node whose peers never showed up within ``start.timeout_s``.
EXIT_PEERS = 3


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


def dump_stacks_on_sigusr1() -> None:
    """``kill -USR1 PID`` prints every thread's Python stack on this process's stderr (for a
    node, its log file): what a hung run was doing, without stopping it (``faulthandler``).
    A no-op where stderr has no file descriptor."""
    import faulthandler
    import sys

    try:
        faulthandler.register(signal.SIGUSR1, file=sys.stderr, all_threads=True)
    except (AttributeError, ValueError, OSError, RuntimeError):
        pass


def die_with_parent() -> None:
    """If started by the launcher (``MHEMS_PARENT_PID`` set), get SIGINT when it dies.

    The launcher stops its children itself; this covers a launcher killed with SIGKILL.
    Linux only; a no-op elsewhere. Also arms :func:`dump_stacks_on_sigusr1`.
    """
    dump_stacks_on_sigusr1()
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


def use_network(name: str) -> bool:
    """Take the network of ``mhems_ros.network`` (the loopback only, unless
    ``MHEMS_NETWORK=any``) for this node process; call it before ``rclpy.init``: Fast DDS
    reads its profile once, at the process's first participant. Returns False, with the
    reason on stderr, for a bad ``MHEMS_NETWORK`` (the node then exits ``EXIT_CONFIG``)."""
    import sys

    from mhems_ros import network

    try:
        network.use_in_this_process()
    except MhemsError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return False
    return True


def run_node(node_class: Callable[[], Any], name: str, args: list[str] | None = None) -> int:
    """The ``main()`` of a node: takes the network (:func:`use_network`), dies with the
    launcher, takes the real-time scheduling the environment asks for, constructs the node
    (a configuration it refuses -- any ``MhemsError`` or ``ParameterException`` -- is logged
    and gives ``EXIT_CONFIG``), applies
    the scheduling to all its threads (after the construction, not before: see
    ``mhems_ros.sched``), runs it, and at the end flushes its writers (the recorder must have
    everything before the node leaves DDS) and destroys it. SIGINT / SIGTERM end it with the
    code so far (0)."""
    from mhems_ros.recording import FLUSH_TIMEOUT_S, flush
    from mhems_ros import sched

    if not use_network(name):
        return EXIT_CONFIG
    die_with_parent()
    request = sched.take_request()
    code = 0
    try:
        with ros_init(args=args):
            try:
                node = node_class()
            except (MhemsError, ParameterException) as exc:
                rclpy.logging.get_logger(name).fatal(f"refusing to start: {exc}")
                return EXIT_CONFIG
            if (done := sched.apply(request)):
                rclpy.logging.get_logger(name).info(f"scheduling: {done}")
            try:
                code = node.run()
            finally:
                flush(node, FLUSH_TIMEOUT_S)
                node.destroy_node()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    return code


__all__ = ["EXIT_CONFIG", "EXIT_PEERS", "die_with_parent", "dump_stacks_on_sigusr1", "freeze_gc", "ros_init",
           "run_node", "use_network"]
