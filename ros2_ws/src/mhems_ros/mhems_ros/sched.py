"""Real-time scheduling of the loop processes (plant, EMS) in a real-time run.

On this 2-core machine, loaded by other jobs, a loop process woken by its DDS message was
queued behind them for milliseconds: at rtf 200 (5 ms period) that cost 7-15 deadline
misses per NEDC run. The launcher therefore asks for SCHED_FIFO (``realtime.sched_priority``
of params/nodes.yaml) for the plant and the EMS through the environment variable
:data:`ENV`, and the node applies it first thing in ``main``, before ``rclpy.init`` starts
the DDS threads, so that every thread of the process (DDS's receive threads included)
inherits it. The loops block in waits, so the priority costs the rest of the machine
nothing but the loops' own few percent of CPU; the kernel's RT throttling
(``sched_rt_runtime_us``) still bounds a runaway.

A process the node starts (the EMS's policy worker) must not inherit it:
:func:`normal_scheduling` is what such a child applies first.
"""

from __future__ import annotations

import os

#: SCHED_FIFO priority for this process (1..99), set by the launcher
ENV = "MHEMS_SCHED_FIFO_PRIORITY"


def apply_from_env() -> str | None:
    """Apply ``$MHEMS_SCHED_FIFO_PRIORITY`` to this process; returns what happened (for the
    log) or None when not asked. Never raises: without the privilege the run goes on with
    normal scheduling (and says so)."""
    text = os.environ.pop(ENV, "")  # not inherited by anything this process starts
    if not text:
        return None
    try:
        prio = int(text)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except (ValueError, OSError, AttributeError) as exc:
        return f"real-time scheduling refused ({ENV}={text!r}: {exc}); running with normal scheduling"
    return f"SCHED_FIFO priority {prio}"


def normal_scheduling() -> None:
    """Back to SCHED_OTHER (for a helper process started by a real-time one)."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass


__all__ = ["ENV", "apply_from_env", "normal_scheduling"]
