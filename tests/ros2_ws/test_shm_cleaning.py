"""Fast DDS shared memory: the launcher removes stale segments at start and at stop, never
one a live process holds (mhems_ros.shm)."""
from __future__ import annotations

import fcntl
import os
import secrets
import time
from pathlib import Path

import pytest

from emulation_helpers import StatsWatcher, run_emulate, solve_policy, start_emulate, write_cycle_window

pytestmark = pytest.mark.ros

SHM = Path("/dev/shm")


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("shm")
    cyc = write_cycle_window(d, "nedc", 60, stem="nedc60")
    return ["--cycle", str(cyc), "--setting", "hybrid-cold", "--policy",
            str(solve_policy(cyc, "hybrid-cold", True, d / "p.npz")), "--clock", "lockstep", "--no-record"]


def _fake_segment(old: bool) -> list[Path]:
    base = "fastrtps_zz" + secrets.token_hex(7)  # 16 characters of [0-9a-z], as Fast DDS names them
    files = [SHM / base, SHM / f"{base}_el"]
    for f in files:
        f.write_bytes(b"x")
        if old:
            t = time.time() - 60
            os.utime(f, (t, t))
    return files


def test_launcher_removes_stale_segments_at_start_only(short_run, ros_domain_id):
    stale = _fake_segment(old=True)
    young = _fake_segment(old=False)  # an owner may be starting: left alone
    held = _fake_segment(old=True)
    try:
        with open(held[1], "rb") as lock:  # a live owner holds the lock
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            code, s, log = run_emulate(short_run, ros_domain_id)
        assert code == 0, log
        assert not any(p.exists() for p in stale), "a stale segment survived the start"
        assert all(p.exists() for p in young + held)
        assert s["shm_segments_removed_at_start"] >= len(stale)
    finally:
        for p in stale + young + held:
            p.unlink(missing_ok=True)


def test_segments_of_a_sigkilled_launcher_go_at_the_next_start(short_run, ros_domain_id, ros_node):
    """A launcher killed with SIGKILL cannot clean up; its own Fast DDS segment stays behind
    until the next launcher starts (its children stop on PDEATHSIG and clean their own)."""
    from mhems_ros.shm import shm_names, stale_segments

    before = shm_names()
    proc = start_emulate([*short_run, "--set", "ems.delay_ms=50"], ros_domain_id, run_id="killed")
    try:
        StatsWatcher(ros_node("killed_watch"), "killed").wait_for(lambda m: m.steps >= 3, 90.0, proc)
    finally:
        proc.kill()
        proc.communicate(timeout=30)
    time.sleep(3.0)  # the children stop on PDEATHSIG
    left = {p.name for p in stale_segments(shm_names() - before)}
    time.sleep(5.5)  # older than the start-up clean's minimum age
    code, s, log = run_emulate(short_run, ros_domain_id)
    assert code == 0, log
    # port segments (fastrtps_port<N>, and their semaphores) are named by the DDS port: the next
    # run's own participants open the same names again, so only per-participant files count
    still = [n for n in left if (SHM / n).exists() and "fastrtps_port" not in n]
    assert not still, f"segments of the killed launcher survived the next start: {still}"
    print(f"\nSIGKILLed launcher left {len(left)} files; the next start removed "
          f"{s['shm_segments_removed_at_start']}")
