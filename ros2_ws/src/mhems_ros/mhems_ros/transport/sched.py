"""Real-time scheduling of the loop processes (plant, EMS) in a real-time run.

On this 2-core machine, loaded by other jobs, a loop process woken by its DDS message was
queued behind them for milliseconds: at rtf 200 (5 ms period) that cost 7-15 deadline
misses per NEDC run. The launcher therefore asks for SCHED_FIFO (``realtime.sched_priority``
of params/nodes.yaml) for the plant and the EMS through the environment variable
:data:`ENV`. The node takes the request first thing in ``main`` (:func:`take_request`: the
variable leaves the environment, so nothing the node starts inherits it) and applies it once
the node is constructed, just before its loop (:func:`apply`), to every thread the process
has then (DDS's receive threads included); threads started later inherit it. The loops
block in waits, so the priority costs the rest of the machine nothing but the loops' own few
percent of CPU; the kernel's RT throttling (``sched_rt_runtime_us``) still bounds a runaway.

*Not before the node is constructed:* the construction (policy load, compiled functions,
warm-up) is 0.5-0.7 s of CPU per node. At SCHED_FIFO the plant and the EMS of a run
starting up took both cores from everything below them and queued the loop threads of a
run already going, at the same priority, behind them: a second run starting cost a running
one a deadline miss at rtf 20 (1 miss, latency max 54-123 ms, in each of 3 runs).

A process the node starts (the EMS's policy worker) must not inherit it: it is spawned with
SCHED_OTHER (``mhems_ros.transport.policy_prep.PrepWorker``), and the environment no longer asks.
"""

from __future__ import annotations

import os
from typing import Iterable

#: SCHED_FIFO priority for this process (1..99), set by the launcher
ENV = "MHEMS_SCHED_FIFO_PRIORITY"


def take_request() -> str | None:
    """Remove ``$MHEMS_SCHED_FIFO_PRIORITY`` from the environment and return it (None when
    not asked), so that nothing this process starts inherits it."""
    return os.environ.pop(ENV, "") or None


def _threads() -> set[int]:
    return {int(t) for t in os.listdir("/proc/self/task")}


def apply(request: str | None) -> str | None:
    """Apply the priority of :func:`take_request` to every thread of this process; returns
    what happened (for the log) or None when not asked. Never raises: without the privilege
    the run goes on with normal scheduling (and says so)."""
    if request is None:
        return None
    try:
        param = os.sched_param(int(request))
        done: set[int] = set()
        while todo := _threads() - done:  # a thread started meanwhile is in the next listing
            for tid in todo:
                try:
                    os.sched_setscheduler(tid, os.SCHED_FIFO, param)
                except ProcessLookupError:  # it ended meanwhile
                    pass
            done |= todo
    except (ValueError, OSError, AttributeError) as exc:
        _normal_scheduling(_threads())
        return f"real-time scheduling refused ({ENV}={request!r}: {exc}); running with normal scheduling"
    return f"SCHED_FIFO priority {param.sched_priority} on {len(done)} threads"


def _normal_scheduling(tids: Iterable[int]) -> None:
    """The threads ``tids`` back to SCHED_OTHER (after a refusal half-way through :func:`apply`)."""
    for tid in tids:
        try:
            if os.sched_getscheduler(tid) != os.SCHED_OTHER:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except (OSError, AttributeError):
            pass


__all__ = ["ENV", "apply", "take_request"]
