"""The test infrastructure of tests/conftest.py itself (no rclpy needed)."""
from __future__ import annotations

import fcntl
import os
import time
from pathlib import Path

import pytest


def test_environment_is_local_and_logs_are_temporary():
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    log_dir = Path(os.environ["ROS_LOG_DIR"])
    assert log_dir.is_dir()
    assert not str(log_dir).startswith(str(Path.home() / ".ros"))


def test_domain_ids_are_in_range(ros_domain_id):
    assert 0 <= ros_domain_id <= 101
    assert os.environ["ROS_DOMAIN_ID"] == str(ros_domain_id)


_seen: list[int] = []


def test_domain_ids_differ_between_tests_a(ros_domain_id):
    _seen.append(ros_domain_id)


def test_domain_ids_differ_between_tests_b(ros_domain_id):
    _seen.append(ros_domain_id)
    assert len(set(_seen)) == len(_seen)


def _make(shm: Path, base: str, old: bool = True, port: bool = False) -> list[Path]:
    files = [shm / base, shm / f"{base}_el"]
    if port:
        files.append(shm / f"sem.{base}_mutex")
    for f in files:
        f.write_bytes(b"x")
        if old:
            t = time.time() - 60
            os.utime(f, (t, t))
    return files


def test_shm_cleaner_removes_only_unlocked_old_segments(tmp_path, fastdds_shm_cleaner):
    stale = _make(tmp_path, "fastrtps_0123456789abcdef")
    stale_port = _make(tmp_path, "fastrtps_port7413", port=True)
    busy = _make(tmp_path, "fastrtps_fedcba9876543210")
    young = _make(tmp_path, "fastrtps_00000000000000aa", old=False)
    other = tmp_path / "lttng-ust-wait-6"
    other.write_bytes(b"x")

    with open(busy[1], "rb") as held:  # a live owner holds the _el lock
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        removed = fastdds_shm_cleaner(tmp_path)

    assert sorted(removed) == sorted(p.name for p in stale + stale_port)
    assert not any(p.exists() for p in stale + stale_port)
    assert all(p.exists() for p in busy + young)
    assert other.exists()


def test_the_stall_probe_sees_a_stall_and_only_one(tmp_path):
    """The witness of the real-time tests: a 150 ms stop of its process (SIGSTOP, as a machine
    stall would stop it) is one gap of about 150 ms; the rest of a quiet second, none."""
    import signal

    import pytest

    from emulation_helpers import StallProbe

    with StallProbe(tmp_path, gap_s=0.05) as probe:
        time.sleep(0.3)
        probe.proc.send_signal(signal.SIGSTOP)
        time.sleep(0.15)
        probe.proc.send_signal(signal.SIGCONT)
        time.sleep(0.5)
    gaps = probe.result["gaps"]
    assert probe.result["policy"] == "SCHED_FIFO 5", probe.result
    assert len(gaps) == 1 and 140.0 <= gaps[0][1] < 400.0, gaps
    assert gaps[0][0] == pytest.approx(probe.t0 + 0.3, abs=0.5)
    assert f"{gaps[0][1]:.0f} ms at t0+" in probe.report() and probe.steal >= 0


_HANGS = r"""
import subprocess, sys, time
from mhems_ros.transport.process import dump_stacks_on_sigusr1
dump_stacks_on_sigusr1()
log = open(sys.argv[1], "wb")
child = "from mhems_ros.transport.process import dump_stacks_on_sigusr1 as d; d(); print('node up', flush=True)\n" \
        "import time\ndef stuck_in_the_node():\n    time.sleep(600)\nstuck_in_the_node()"
subprocess.Popen([sys.executable, "-c", child], stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
def stuck_in_the_launcher():
    time.sleep(600)
print("launcher up", file=sys.stderr, flush=True)
stuck_in_the_launcher()
"""


@pytest.mark.slow
def test_a_hung_run_fails_with_the_stacks_of_the_launcher_and_its_nodes(tmp_path):
    """``finish`` on a run that does not end: the test fails (it used to raise TimeoutExpired with no
    output and leave the processes running) with where each process was stuck, and nothing is left."""
    import subprocess
    import sys

    import pytest

    from emulation_helpers import _children, finish

    proc = subprocess.Popen([sys.executable, "-c", _HANGS, str(tmp_path / "node.log")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not (tmp_path / "node.log").exists():
        time.sleep(0.1)
    time.sleep(1.5)  # both have armed the handler
    kids = _children(proc.pid)
    with pytest.raises(AssertionError) as exc:
        finish(proc, timeout_s=1.0)
    text = str(exc.value)
    assert "did not end within 1 s" in text and "stuck_in_the_launcher" in text, text
    assert "node up" in text and "stuck_in_the_node" in text, text
    assert proc.poll() is not None
    from emulation_helpers import alive

    assert kids and not any(alive(k) for k in kids)
