"""Fast DDS shared memory: the launcher removes stale segments at start and at stop, never
one a live process holds (mhems_ros.transport.shm)."""
from __future__ import annotations

import fcntl
import mmap
import os
import secrets
import signal
import time
from pathlib import Path

import pytest

from emulation_helpers import alive, descendants, run_emulate, solve_policy, start_emulate, write_cycle_window

# serial: the launcher and the tests count and remove files in /dev/shm, machine-wide
pytestmark = [pytest.mark.ros, pytest.mark.serial]

SHM = Path("/dev/shm")
#: a file this old is past any minimum age; a file dated this far ahead stays "young" however
#: slowly the machine starts the run (at load 5 a run took longer than the 5 s minimum age)
AGE_S = 3600.0


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("shm")
    cyc = write_cycle_window(d, "nedc", 60, stem="nedc60")
    return ["--cycle", str(cyc), "--setting", "hybrid-cold", "--policy",
            str(solve_policy(cyc, "hybrid-cold", True, d / "p.npz")), "--clock", "lockstep", "--no-record"]


def _fake(base: str, suffixes: tuple[str, ...], age_s: float) -> list[Path]:
    """Files ``<base><suffix>`` in /dev/shm dated ``age_s`` ago (negative: in the future)."""
    files = [SHM / (f"sem.{base}_mutex" if s == "sem" else base + s) for s in suffixes]
    t = time.time() - age_s
    for f in files:
        f.write_bytes(b"x")
        os.utime(f, (t, t))
    return files


def _fake_segment(old: bool) -> list[Path]:
    base = "fastrtps_zz" + secrets.token_hex(7)  # 16 characters of [0-9a-z], as Fast DDS names them
    return _fake(base, ("", "_el"), AGE_S if old else -AGE_S)


def _fake_port(suffixes: tuple[str, ...], old: bool = True) -> list[Path]:
    base = f"fastrtps_port{9 * 10000 + secrets.randbelow(10000)}"  # 90000-99999: no real port
    return _fake(base, suffixes, AGE_S if old else -AGE_S)


def test_cleaner_rule_on_fake_files():
    """The rule itself, on files no Fast DDS owns: a port whose lock files are gone (its
    listener closed it while a killed writer kept a reference) is stale once nothing maps it;
    a locked, a mapped, an open or a young one is left."""
    from mhems_ros.transport.shm import clean_stale, stale_segments

    lockless = _fake_port(("", "sem"))  # what the old cleaner, which went by lock files, never saw
    locked_free = _fake_port(("", "_el", "sem"))
    held_lock = _fake_port(("", "_el", "sem"))
    mapped = _fake_port(("", "sem"))
    opened = _fake_port(("", "sem"))
    young = _fake_port(("", "sem"), old=False)
    keep = held_lock + mapped + opened + young
    try:
        with open(held_lock[1], "rb") as lock, open(mapped[0], "r+b") as seg, open(opened[1], "rb"):
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            view = mmap.mmap(seg.fileno(), 1)
            seg.close()  # mapped, no longer open: only /proc/self/maps names it
            try:
                names = {p.name for p in lockless + locked_free + keep}
                stale = {p.name for p in stale_segments(names, min_age_s=5.0)}
                assert stale == {p.name for p in lockless + locked_free}
                removed = clean_stale(names, min_age_s=5.0)
                assert sorted(removed) == sorted(stale)
                assert all(p.exists() for p in keep) and not any(p.exists() for p in lockless + locked_free)
            finally:
                view.close()
    finally:
        for p in lockless + locked_free + keep:
            p.unlink(missing_ok=True)


def test_launcher_removes_stale_segments_at_start_only(short_run, ros_domain_id):
    stale = _fake_segment(old=True)
    young = _fake_segment(old=False)  # an owner may be starting: left alone (dated ahead: cannot expire)
    held = _fake_segment(old=True)
    lockless = _fake_port(("", "sem"))
    try:
        with open(held[1], "rb") as lock:  # a live owner holds the lock
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            code, s, log = run_emulate(short_run, ros_domain_id)
        assert code == 0, log
        assert not any(p.exists() for p in stale + lockless), "a stale segment survived the start"
        assert all(p.exists() for p in young + held)
        # no count of the launcher's own: a second pytest session's cleaner (a shared /dev/shm,
        # the same rule) may take the stale files first; their absence is what counts
    finally:
        for p in stale + young + held + lockless:
            p.unlink(missing_ok=True)


def _fastdds_files_of(pids: set[int]) -> set[str]:
    """The /dev/shm Fast DDS files that these processes map or have open."""
    out = set()
    for pid in pids:
        try:
            with open(f"/proc/{pid}/maps") as f:
                out |= {ln.split("/dev/shm/", 1)[1].split()[0] for ln in f if "/dev/shm/" in ln}
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:  # gone
            continue
        for fd in fds:
            try:
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if target.startswith("/dev/shm/"):
                out.add(target[len("/dev/shm/"):].split(" (deleted)")[0])
    return {n for n in out if n.startswith(("fastrtps_", "sem.fastrtps_"))}


@pytest.mark.parametrize("kill", ["launcher", "all"])
def test_a_sigkilled_run_leaves_no_segment_after_the_next_start(kill, short_run, ros_domain_id):
    """A run SIGKILLed -- its launcher alone (the nodes stop on PDEATHSIG, each closing its
    own ports while the dead launcher's reference to them stays: ports without locks) or every
    process at once -- leaves Fast DDS files; the next launcher's start removes all of them.
    The next run is on another domain, so that it cannot open the same port names again."""
    proc = start_emulate([*short_run, "--set", "ems.delay_ms=50"], ros_domain_id)
    files: set[str] = set()
    tree: set[int] = set()
    try:
        deadline = time.monotonic() + 90.0
        while time.monotonic() < deadline and proc.poll() is None:
            tree = descendants(proc.pid)
            files |= _fastdds_files_of(tree)
            holders = {p for p in tree if _fastdds_files_of({p})}
            if len(holders) >= 4:  # launcher, EMS, player, plant: every participant is up
                break
            time.sleep(0.2)
        assert proc.poll() is None and len(tree) >= 4, "the run ended or never started its nodes"
        time.sleep(1.0)  # a few steps: the nodes have written to each other's ports
        tree = descendants(proc.pid)
        files |= _fastdds_files_of(tree)
    finally:
        for pid in ([proc.pid] if kill == "launcher" else sorted(tree)):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        proc.communicate(timeout=30)
    end = time.monotonic() + 30.0
    while time.monotonic() < end and any(alive(p) for p in tree):
        time.sleep(0.1)
    assert not any(alive(p) for p in tree), "the killed run's processes are still there"
    left = {n for n in files if (SHM / n).exists()}
    assert left, "the killed run left nothing in /dev/shm: the test would prove nothing"
    # every file past the start-up clean's minimum age, from its own date (not a fixed sleep)
    from mhems_ros.transport.shm import DEFAULT_MIN_AGE_S

    newest = max(((SHM / n).stat().st_mtime for n in left if (SHM / n).exists()), default=0.0)
    time.sleep(max(0.0, newest + DEFAULT_MIN_AGE_S + 0.5 - time.time()))
    code, s, log = run_emulate(short_run, (ros_domain_id + 1) % 102)
    assert code == 0, log
    still = sorted(n for n in left if (SHM / n).exists())
    assert not still, f"files of the SIGKILLed run ({kill}) survived the next start: {still}"
    print(f"\nSIGKILLed run ({kill}) left {len(left)} files; the next start removed "
          f"{s['shm_segments_removed_at_start']}")
