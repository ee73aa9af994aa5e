"""A node's process: ROS init and shutdown, the launcher's death, the garbage collector,
exit codes, and ``run_node``, the ``main()`` of every node."""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import threading
from typing import Any, Callable

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException

from mhems.errors import MhemsError

#: Exit code of a node that refuses its configuration (bad policy, cycle, bag, parameter).
EXIT_CONFIG = 2
#: Exit code of a node whose peers never showed up within ``start.timeout_s``.
EXIT_PEERS = 3


#: Environment variable the launcher sets per node: the seconds it waits after SIGINT before
#: it escalates (``launcher.grace_s``, the recorder's ``recorder_grace_s``).
STOP_GRACE_ENV = "MHEMS_STOP_GRACE_S"
DEFAULT_STOP_GRACE_S = 5.0
#: Share of the grace a node's teardown may take before the node leaves on its own.
TEARDOWN_SHARE = 0.8
#: The teardown's flush after a stop signal [s] (``run_node``; else ``FLUSH_TIMEOUT_S``).
STOP_FLUSH_TIMEOUT_S = 1.0
#: Set by the launcher to "0" for a run without a recorder or live bridge: nothing then reads
#: a stopping node's last samples (the launcher has its final statistics before it stops a
#: node), and the peers stopping at the same moment never acknowledge them, so the flush
#: after a stop would only wait out ``STOP_FLUSH_TIMEOUT_S`` (measured: 1.0 s of every run's
#: stop, in the plant and the EMS). Unset: flush.
STOP_FLUSH_ENV = "MHEMS_STOP_FLUSH"


class _Stop:
    """The process's stop state: the first SIGINT / SIGTERM raises KeyboardInterrupt in the
    main thread; a later one is only noted (a KeyboardInterrupt raised again in the middle of
    the teardown -- the flush, ``destroy_node``, ``rclpy.shutdown`` -- could leave it half done
    and hanging). ``requested`` tells ``run_node`` that an error surfacing now (rclpy's binding
    turns a KeyboardInterrupt raised during a ``take`` into a RuntimeError) is the stop."""

    requested: int | None = None
    armed = False
    lock = threading.Lock()


def _interrupt(signum: int, _frame: Any) -> None:
    if _Stop.requested is not None:
        return
    _Stop.requested = signum
    arm_teardown_watchdog()
    raise KeyboardInterrupt


def stop_grace_s() -> float:
    """The launcher's grace for this node (``MHEMS_STOP_GRACE_S``), else 5 s."""
    try:
        grace = float(os.environ.get(STOP_GRACE_ENV, DEFAULT_STOP_GRACE_S))
    except ValueError:
        return DEFAULT_STOP_GRACE_S
    return grace if grace > 0 else DEFAULT_STOP_GRACE_S


def arm_teardown_watchdog(grace_s: float | None = None) -> None:
    """Bound the teardown: if the process is still alive ``TEARDOWN_SHARE`` of the launcher's
    grace after the stop began, print every thread's stack on stderr (the node's log: what
    hung) and leave with exit code 0. By then the flush (at most ``FLUSH_TIMEOUT_S``, 3 s of
    the 4 s) has had its time, so the recorder has what the node sent; a SIGKILL from the
    launcher would instead report a failed node for a teardown only a library held up (seen
    once in CI: the plant, after ``cycle finished``). faulthandler's C watchdog (no GIL
    needed) is the backstop, at 0.95 of the grace, for a teardown stuck in C code that holds
    the GIL: it dumps the stacks and exits 1. Armed once (by the first stop signal, from the
    handler or from the wakeup pipe's thread, or by ``run_node``'s teardown)."""
    import faulthandler
    import sys

    with _Stop.lock:
        if _Stop.armed:
            return
        _Stop.armed = True
    grace = stop_grace_s() if grace_s is None else grace_s

    def leave() -> None:
        print(f"teardown still running {TEARDOWN_SHARE * grace:.1f} s after the stop began; its stacks, then "
              "exit 0 (writers flushed)", file=sys.stderr, flush=True)
        try:
            faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(0)

    try:
        faulthandler.dump_traceback_later(0.95 * grace, exit=True, file=sys.stderr)
    except (ValueError, OSError, RuntimeError, AttributeError):  # no usable stderr
        pass
    timer = threading.Timer(TEARDOWN_SHARE * grace, leave)
    timer.daemon = True
    timer.start()


@contextlib.contextmanager
def ros_init(args: list[str] | None = None):
    """``with ros_init(args=args):`` -- what ``with rclpy.init(args=args):`` does in newer
    rclpy (Jazzy's ``rclpy.init`` returns None): init the default context, shut it down after.

    SIGINT and SIGTERM raise KeyboardInterrupt in the main thread instead of going to
    rclpy's handler, which shuts the context down at once: a node must still be able to
    flush its writers (``mhems_ros.transport.recording.flush``) before it leaves, or the recorder
    loses what it had not acknowledged yet.
    """
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    old = {sig: signal.signal(sig, _interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    old_fd = _watch_stop_signals()
    try:
        yield
    finally:
        rclpy.try_shutdown()
        for sig, handler in old.items():
            signal.signal(sig, handler)
        signal.set_wakeup_fd(old_fd)


def _watch_stop_signals() -> int:
    """Arm the teardown watchdog from a thread the moment a signal arrives, even while the
    main thread is inside a C call that does not return (a Python handler runs only when the
    main thread is back in the interpreter): the C-level handler writes the signal number to
    the wakeup pipe at once. Returns the previous wakeup fd."""
    r, w = os.pipe()
    os.set_blocking(w, False)

    def watch() -> None:
        while True:
            try:
                got = os.read(r, 16)
            except OSError:
                return
            if not got:
                return
            if any(b in (signal.SIGINT, signal.SIGTERM) for b in got):
                arm_teardown_watchdog()

    threading.Thread(target=watch, name="stop-watch", daemon=True).start()
    return signal.set_wakeup_fd(w, warn_on_full_buffer=False)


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
    """Take the network of ``mhems_ros.transport.network`` (the loopback only, unless
    ``MHEMS_NETWORK=any``) for this node process; call it before ``rclpy.init``: Fast DDS
    reads its profile once, at the process's first participant. Returns False, with the
    reason on stderr, for a bad ``MHEMS_NETWORK`` (the node then exits ``EXIT_CONFIG``)."""
    import sys

    from mhems_ros.transport import network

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
    ``mhems_ros.transport.sched``), runs it, and at the end flushes its writers (the recorder must have
    everything before the node leaves DDS) and destroys it. SIGINT / SIGTERM end it with the
    code so far (0); the teardown is bounded (:func:`arm_teardown_watchdog`)."""
    from mhems_ros.transport.recording import FLUSH_TIMEOUT_S, flush
    from mhems_ros.transport import sched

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
            except RuntimeError:
                if _Stop.requested is None:
                    raise
                # the stop signal surfaced inside an rclpy call (see _Stop): a stop, not a crash
            finally:
                arm_teardown_watchdog()
                # asked to stop, the flush is short: the recorder, stopped last, acknowledges at
                # once; a reader that is gone (a killed recorder) must not hold the teardown,
                # and the wait holds the interpreter, so the watchdog cannot cut it
                if _Stop.requested is None:
                    flush(node, FLUSH_TIMEOUT_S)
                elif os.environ.get(STOP_FLUSH_ENV, "1") != "0":
                    flush(node, STOP_FLUSH_TIMEOUT_S)
                node.destroy_node()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    return code


__all__ = ["EXIT_CONFIG", "EXIT_PEERS", "STOP_FLUSH_ENV", "STOP_GRACE_ENV", "arm_teardown_watchdog", "die_with_parent", "dump_stacks_on_sigusr1", "freeze_gc", "ros_init",
           "run_node", "stop_grace_s", "use_network"]
