"""A node's stop is bounded (mhems_ros.transport.process): a teardown that hangs leaves on its own,
with its stacks in the log, before the launcher's SIGKILL."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.ros

HANGS_IN_TEARDOWN = """
import time
from mhems_ros.transport.process import arm_teardown_watchdog
arm_teardown_watchdog(1.0)
print("armed", flush=True)
while True:
    time.sleep(0.1)  # a teardown that never ends
"""

# The Python handler does nothing (as if the main thread never got back to the interpreter):
# only the wakeup pipe's thread can arm the watchdog.
SIGNAL_THE_HANDLER_CANNOT_ACT_ON = """
import os, signal, time
os.environ["MHEMS_STOP_GRACE_S"] = "1.0"
from mhems_ros.transport import process
process._watch_stop_signals()
signal.signal(signal.SIGINT, lambda *_: None)
print("ready", flush=True)
while True:
    time.sleep(0.1)
"""


def _start(code: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() in ("armed", "ready")
    return p


def test_a_hanging_teardown_leaves_with_its_stacks_within_the_grace():
    t0 = time.monotonic()
    p = _start(HANGS_IN_TEARDOWN)
    _, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    assert time.monotonic() - t0 < 15
    assert "teardown still running 0.8 s after the stop began" in err
    assert "most recent call first" in err and 'File "<string>", line 7' in err  # the stacks: where it hung


def test_a_stop_signal_arms_the_watchdog_even_when_the_python_handler_cannot_run():
    p = _start(SIGNAL_THE_HANDLER_CANNOT_ACT_ON)
    try:
        time.sleep(0.2)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
    finally:
        p.kill()
    assert p.returncode == 0, err
    assert "teardown still running 0.8 s" in err


def test_no_stop_no_watchdog():
    """Without a stop signal nothing is armed: a node runs as long as it runs."""
    p = _start(SIGNAL_THE_HANDLER_CANNOT_ACT_ON)
    try:
        with pytest.raises(subprocess.TimeoutExpired):
            p.wait(timeout=2.0)
    finally:
        p.kill()
        p.communicate()
