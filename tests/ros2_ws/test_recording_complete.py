"""Recordings that never lose a step (mhems_ros.transport.recording).

* a lockstep NEDC run recorded while the machine is loaded by this test (two busy loops and
  a process holding 3 GiB, each bounded in time) has every step of every topic;
* the recorder's gap count: fed directly, and live with a recorder paused (SIGSTOP) under a
  publisher that keeps only its last sample, so that samples are really lost;
* a run whose recorder is killed says its recording is incomplete and exits 1.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from emulation_helpers import (
    StatsWatcher, finish, read_topic, run_emulate, solve_policy, start_emulate, write_cycle_window,
)

pytestmark = pytest.mark.ros

STRESS_S = 150  # every stress process ends by itself after this


def test_gap_counter_counts_sequence_gaps_per_topic():
    from mhems_ros.transport.recording import GapCounter

    g = GapCounter()
    for seq in (1, 2, 3, 7, 8):  # 4, 5, 6 lost
        g.add("/a", seq)
    for seq in (5, 6):  # first sample 5: sent before the recorder subscribed, not a loss
        g.add("/b", seq)
    g.add("/b", 1)  # a new writer (sequence restarts): not a loss
    g.add("/b", 2)
    g.add("/c", None)  # no sequence numbers: counted as received only
    assert g.received == {"/a": 5, "/b": 4, "/c": 1}
    assert g.lost == {"/a": 3, "/b": 0}
    assert g.total_lost == 3 and g.first == {"/a": 1, "/b": 5}
    md = g.metadata()
    assert md["total_lost"] == "3" and '"/a": 3' in md["lost"]


def test_paused_recorder_counts_what_it_lost(ros_node, spawn_peer, tmp_path):
    """A writer that keeps only its last sample, a recorder stopped (SIGSTOP) while 5000 go out
    (more than Fast DDS's shared-memory port and segment hold for it, which is what let a
    smaller burst through): the samples it never got are counted per topic, written to the bag."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from mhems_ros.launch.commands import recorder_command
    from mhems_interfaces.msg import PlantState
    from mhems_ros.transport.recording import read_recording

    out = tmp_path / "paused.mcap"
    node = ros_node("gap_source")
    pub = node.create_publisher(PlantState, "/mhems/state", QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE))
    rec = spawn_peer(recorder_command(out, topics=["/mhems/state"]), stdout=subprocess.DEVNULL,
                     stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while pub.get_subscription_count() < 1:
        assert time.monotonic() < deadline, "the recorder never subscribed"
        time.sleep(0.05)
    n = 0

    def burst(count: int, pause_s: float) -> None:
        nonlocal n
        for _ in range(count):
            pub.publish(PlantState(step=n))
            n += 1
            time.sleep(pause_s)

    burst(20, 0.005)
    time.sleep(0.5)
    os.killpg(rec.pid, signal.SIGSTOP)
    try:
        burst(5000, 0.0)
        time.sleep(0.2)
    finally:
        os.killpg(rec.pid, signal.SIGCONT)
    time.sleep(0.5)
    burst(20, 0.005)
    time.sleep(1.0)
    os.killpg(rec.pid, signal.SIGINT)
    assert rec.wait(timeout=30) == 0
    r = read_recording(out)
    got, lost = r["received"]["/mhems/state"], r["lost"]["/mhems/state"]
    assert lost > 0, r
    assert got + lost == n, (got, lost, n)
    assert len(read_topic(out, "/mhems/state")) == got


def _stress(spawn_peer) -> list[subprocess.Popen]:
    """Two busy loops and one process that allocates and touches 3 GiB, all bounded in time."""
    busy = f"import time\nt = time.time() + {STRESS_S}\nwhile time.time() < t:\n    pass\n"
    hog = (f"import time\nb = bytearray(3 << 30)\nfor i in range(0, len(b), 4096):\n    b[i] = 1\n"
           f"t = time.time() + {STRESS_S}\nwhile time.time() < t:\n    b[int(time.time() * 1e6) % len(b)] = 2\n"
           f"    time.sleep(0.001)\n")
    return [spawn_peer([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            for code in (busy, busy, hog)]


def test_lockstep_recording_under_cpu_and_memory_stress_has_every_step(ros_domain_id, spawn_peer, tmp_path):
    from mhems.bag.reader import read_metadata

    policy = solve_policy("nedc", "hybrid-cold", True, tmp_path / "nedc.npz")
    bag = tmp_path / "stressed.mcap"
    stress = _stress(spawn_peer)
    t0 = time.monotonic()
    code, s, log = run_emulate(["--cycle", "nedc", "--setting", "hybrid-cold", "--policy", str(policy),
                                "--clock", "lockstep", "--record", str(bag)], ros_domain_id, timeout_s=STRESS_S)
    wall = time.monotonic() - t0
    assert all(p.poll() is None for p in stress), "the stress ended before the run did"
    assert code == 0, log
    n = s["n_steps"]
    assert n == 1180 and s["finished"] and s["record_complete"], s["record_problem"]
    refs = [m.step for m in read_topic(bag, "/mhems/reference")]
    states = [m.step for m in read_topic(bag, "/mhems/state")]
    commands = [m.step for m in read_topic(bag, "/mhems/command")]
    clock = [m.clock.sec for m in read_topic(bag, "/clock")]
    stats = read_topic(bag, "/mhems/stats")
    assert sorted(refs) == list(range(n)), f"{n - len(set(refs))} references missing"
    assert sorted(states) == list(range(n + 1)), f"{n + 1 - len(set(states))} states missing"
    assert commands == list(range(n)), f"{n - len(set(commands))} commands missing"
    assert set(range(8, n, 8)) | {n} <= set(clock), "a /clock of the run is missing"  # every 8 steps + the end
    assert stats[-1].finished and stats[-1].steps == n
    assert s["record_lost"] and not any(s["record_lost"].values()), s["record_lost"]
    assert read_metadata(bag)["mhems_recording"]["total_lost"] == "0"
    assert s["fuel_rel_diff"] < 1e-9
    print(f"\nstressed lockstep NEDC: {wall:.1f} s wall, rtf {s['rtf']:.0f}, received {s['record_received']}, "
          f"load {os.getloadavg()[0]:.1f}")


def _kill_a_node_mid_run(tmp_path, ros_domain_id, ros_node, run_id: str, bag, node: str):
    """A recorded lockstep NEDC window (the EMS slowed to 15 ms a step) whose ``node``
    (``mhems_ros.nodes.<node>``) is killed after step 20; returns ``finish``'s (code, summary, log)."""
    import psutil

    cyc = write_cycle_window(tmp_path, "nedc", 200)
    policy = solve_policy(cyc, "hybrid-cold", True, tmp_path / "p.npz")
    proc = start_emulate(["--cycle", str(cyc), "--setting", "hybrid-cold", "--policy", str(policy),
                          "--clock", "lockstep", "--record", str(bag), "--set", "ems.delay_ms=15"],
                         ros_domain_id, run_id=run_id)
    try:
        StatsWatcher(ros_node(f"{run_id}_watch"), run_id).wait_for(lambda m: m.steps >= 20, 90.0, proc)
        child = [c for c in psutil.Process(proc.pid).children() if f"mhems_ros.nodes.{node}" in " ".join(c.cmdline())]
        assert child, f"no {node} child"
        child[0].kill()
    finally:
        result = finish(proc)
    return result


def test_a_run_whose_recorder_died_says_its_recording_is_incomplete(ros_domain_id, ros_node, tmp_path):
    code, s, log = _kill_a_node_mid_run(tmp_path, ros_domain_id, ros_node, "cut", tmp_path / "cut.mcap", "recorder")
    assert code == 1, log
    assert s["finished"] and s["record_complete"] is False
    assert "no account of the recording" in s["record_problem"], s["record_problem"]
    assert any(p.startswith("incomplete recording") for p in s["problems"]), s["problems"]
    # the recorder is the failed node, not the plant whose writer it left unacknowledged (issue 26, item 7)
    assert "mhems_plant" not in s["failed_nodes"] and s["exit_status"]["mhems_plant"] == 0, (
        s["exit_status"], s["forced_stop"], s.get("log_tail"))


def test_a_killed_plant_s_steps_are_the_bag_s(ros_domain_id, ros_node, tmp_path):
    """Regression (issue 26, item 7): the JSON's steps came from the plant's last periodic
    statistics and lagged the bag (935 against 1016); now they are the recording's states."""
    from mhems.bag.reader import read_messages

    bag = tmp_path / "plantcut.mcap"
    code, s, log = _kill_a_node_mid_run(tmp_path, ros_domain_id, ros_node, "plantcut", bag, "plant")
    assert code == 1 and not s["finished"] and "mhems_plant" in s["failed_nodes"], log
    states = [m.step for _l, _p, m in read_messages(bag, "/mhems/state")]
    # never behind the bag; equal to it when the plant's last statistics lagged (the usual case)
    assert s["steps"] >= len(states) - 1 == max(states), (s["steps"], len(states))
    assert s["steps_source"] == "plant statistics" or s["steps"] == len(states) - 1, s["steps_source"]


def test_the_summary_takes_a_dead_plant_s_steps_from_the_recording_when_it_holds_more():
    from types import SimpleNamespace

    from mhems_ros.launch.report import _steps

    rec = {"received": {"/mhems/state": 1017}}  # state 0, then one per step: 1016 steps
    assert _steps(SimpleNamespace(steps=935), False, rec) == {"steps": 1016, "steps_source": "recording"}
    assert _steps(SimpleNamespace(steps=1016), False, rec)["steps_source"] == "plant statistics"
    assert _steps(SimpleNamespace(steps=935), True, rec) == {"steps": 935, "steps_source": "plant statistics"}
    assert _steps(None, False, None) == {"steps": 0, "steps_source": "plant statistics"}
