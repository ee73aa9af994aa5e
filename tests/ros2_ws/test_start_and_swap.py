"""The EMS's start (no InvalidHandle race), a runtime policy swap that costs the real-time
loop nothing (mhems_ros.transport.policy_prep), and DDS participants and other runs joining a real-time
run."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from emulation_helpers import (
    StallProbe, StatsWatcher, finish, solve_policy, start_emulate, write_cycle_window,
)

from mhems.strategies.dp_policy import lookahead_decider

pytestmark = pytest.mark.ros

QUICK_RUNS = 16


# One rerun: in one of the three clean-clone CI runs of 2026-12-18 one of these 16 runs hung
# (no output in 120 s; seen before, rarely; unexplained). A hang now fails with the stacks of the
# launcher and its nodes (emulation_helpers.hung_diagnosis), which tests/conftest.py prints
# even when the rerun passes: the next one says where it hung.
@pytest.mark.realtime
@pytest.mark.flaky(reruns=1)
def test_many_quick_starts_never_lose_the_ems(ros_domain_id, tmp_path):
    """16 short real-time runs, two at a time in one domain (run ids keep them apart): the EMS
    starts and stops cleanly every time (it used to die 0.07 s after 'EMS ready' in about one
    start in 36, destroying a subscription the executor thread was using), and no run misses
    a deadline (2 misses in 32 runs while the loop nodes constructed themselves at SCHED_FIFO,
    0 in 48 since)."""
    cyc = write_cycle_window(tmp_path, "nedc", 20, stem="nedc20")
    policy = solve_policy(cyc, "hybrid-cold", True, tmp_path / "p.npz")
    args = ["--cycle", str(cyc), "--setting", "hybrid-cold", "--policy", str(policy), "--clock", "realtime",
            "--rtf", "20", "--no-record"]
    t0 = time.monotonic()
    results = []
    for _ in range(QUICK_RUNS // 2):
        procs = [start_emulate(args, ros_domain_id) for _ in range(2)]
        results += [finish(p) for p in procs]
    for code, s, log in results:
        assert "InvalidHandle" not in log and "destruction was requested" not in log, log
        assert code == 0, log
        assert s["exit_status"]["mhems_ems"] == 0 and s["deadline_misses"] == 0 and s["fallback_steps"] == 0, s
    assert time.monotonic() - t0 < 240


# Not serial: it checks only the /dev/shm files of its own policy worker (named by the worker's
# pid, mhems_ros.transport.policy_prep), which no other test's run can add to.
def test_prepared_policy_decides_as_the_loaded_one_without_compiling(tmp_path):
    """The child-prepared, mapped policy gives the same decisions as load_policy's, leaves
    nothing in /dev/shm, and needs no numba compilation; a bad file is refused with the reason."""
    import glob

    import numpy as np

    from mhems.errors import PolicyError
    from mhems.model.lookahead import best_control
    from mhems.params import load_plant_params
    from mhems.policy import load_policy
    from mhems_ros.transport.policy_prep import WORKER, PrepareRequest, prepare_decider

    cyc = write_cycle_window(tmp_path, "nedc", 120, stem="nedc120")
    path = solve_policy(cyc, "hybrid-cold", True, tmp_path / "p.npz")
    params = load_plant_params()
    ref = load_policy(path)
    decide_ref = lookahead_decider(ref, params.with_powertrain("hybrid"))
    decide_ref(0, 0.0, 3, 20.0)
    n_sigs = len(best_control.signatures)
    req = PrepareRequest(str(path), ref.cycle_sha256, "nedc120", None, "hybrid", "hybrid-cold", "lookahead")
    pol, decide = prepare_decider(req, params)
    assert pol.sha256 == ref.sha256 and len(best_control.signatures) == n_sigs
    rng = np.random.default_rng(0)
    for _ in range(2000):
        k = int(rng.integers(0, ref.n_steps))
        x = (float(rng.uniform(0, ref.energy_axis_j[-1])), int(rng.integers(1, 4)), float(rng.uniform(0, 90)))
        assert decide(k, *x) == decide_ref(k, *x)
    assert WORKER.pid is not None and not glob.glob(f"/dev/shm/mhems-policy-{WORKER.pid}-*")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(path.read_bytes()[:200])
    with pytest.raises(PolicyError, match="corrupt"):
        prepare_decider(PrepareRequest(str(bad), ref.cycle_sha256, "nedc120", None, "hybrid", None, "lookahead"),
                        params)
    with pytest.raises(PolicyError, match="cycle"):
        prepare_decider(PrepareRequest(str(path), "00" * 32, "other", None, "hybrid", None, "lookahead"), params)


# Not serial: it checks only the /dev/shm files of its own workers (named by the worker's pid,
# mhems_ros.transport.policy_prep), which no other test's run can add to.
def test_policy_worker_answers_again_and_survives_its_failures(tmp_path):
    """The standing policy worker: the same process answers every request; one killed between
    swaps is replaced by the next request; one that times out is killed, what it left in
    /dev/shm removed, and the next request gets a new worker."""
    import glob
    import signal

    from mhems.errors import PolicyError
    from mhems.policy import load_policy
    from mhems_ros.transport.policy_prep import PrepareRequest, PrepWorker

    cyc = write_cycle_window(tmp_path, "nedc", 120, stem="nedc120")
    path = solve_policy(cyc, "hybrid-cold", True, tmp_path / "p.npz")
    ref = load_policy(path)
    req = PrepareRequest(str(path), ref.cycle_sha256, "nedc120", None, "hybrid", "hybrid-cold", "lookahead")

    def answered(w):
        out = w.request(req)
        os.unlink(out["file"])
        return out["ok"] and out["sha256"] == ref.sha256

    worker = PrepWorker().start()
    try:
        first = worker.pid
        assert answered(worker) and answered(worker) and worker.pid == first
        os.kill(first, signal.SIGKILL)
        os.waitid(os.P_PID, first, os.WEXITED | os.WNOWAIT)  # dead, not yet reaped
        assert answered(worker) and worker.pid not in (None, first)
        timed_out = worker.pid
        with pytest.raises(PolicyError, match=rf"not prepared within 0\.001 s \(worker pid {timed_out}\b"):
            worker.request(req, timeout_s=0.001)
        assert worker.pid is None and not glob.glob(f"/dev/shm/mhems-policy-{timed_out}-*")
        assert answered(worker)
        last = worker.pid
    finally:
        worker.close()
    assert worker.pid is None
    with pytest.raises(ChildProcessError):
        os.waitpid(last, os.WNOHANG)  # exited on the closed stdin and reaped


def _cmdline(pid: str) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _node_pid(module: str, run_id: str) -> str:
    """The pid of the node process ``module`` (e.g. mhems_ros.nodes.ems) of run ``run_id``."""
    import glob

    pids = [p.split("/")[2] for p in glob.glob("/proc/[0-9]*/cmdline")
            if module in (c := _cmdline(p.split("/")[2])) and f"/{run_id}" in c]
    assert len(pids) == 1, (module, pids)
    return pids[0]


def _ems_children(run_id: str) -> set[tuple[int, str]]:
    """(pid, command line) of each child of the EMS process of run ``run_id`` (from /proc)."""
    import glob

    ems = _node_pid("mhems_ros.nodes.ems", run_id)
    kids = set()
    for f in glob.glob(f"/proc/{ems}/task/*/children"):
        kids |= {(int(k), _cmdline(k)) for k in Path(f).read_text().split()}
    return kids


@pytest.mark.realtime
def test_participants_joining_mid_run_cost_no_miss(ros_domain_id, ros_node, tmp_path):
    """Three DDS participants join and leave the domain during a real-time run at rtf 20 (as a
    `mhems policy load` or a `ros2 topic echo` does). With Fast DDS's shared memory each join
    blocked a loop node's publish for ~330 ms in about half of the joins (the newcomer's port
    opened under the writers' lock); the loop's nodes now talk UDP on the loopback only
    (params/fastdds_udp_loopback.xml), and none of them maps a shared-memory segment."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    cyc = write_cycle_window(tmp_path, "nedc", 200)
    policy = solve_policy(cyc, "hybrid-cold", True, tmp_path / "p.npz")
    proc = start_emulate(["--cycle", str(cyc), "--setting", "hybrid-cold", "--policy", str(policy),
                          "--clock", "realtime", "--rtf", "20", "--no-record"], ros_domain_id, run_id="rtjoin")
    try:
        StatsWatcher(ros_node("rtjoin_watch"), "rtjoin").wait_for(lambda m: m.steps >= 30, 90.0, proc)
        for module in ("mhems_ros.nodes.plant", "mhems_ros.nodes.ems", "mhems_ros.nodes.cycle_player"):
            maps = Path(f"/proc/{_node_pid(module, 'rtjoin')}/maps").read_text()
            assert "/dev/shm/fastrtps_" not in maps, f"{module} maps a Fast DDS shared-memory segment"
        for i in range(3):
            ctx = rclpy.Context()
            rclpy.init(context=ctx, domain_id=ros_domain_id, signal_handler_options=SignalHandlerOptions.NO)
            try:
                node = rclpy.create_node(f"joining_{i}", context=ctx, start_parameter_services=False)
                time.sleep(1.0)
                node.destroy_node()
            finally:
                ctx.shutdown()
    finally:
        code, s, log = finish(proc)
    assert s["deadline_misses"] == 0 and s["fallback_steps"] == 0, s
    assert code == 0, log
    print(f"\n3 participants joined at rtf 20: misses 0, latency p99/max {s['latency_ms_p99']:.2f}/"
          f"{s['latency_ms_max']:.2f} ms")


@pytest.mark.realtime
def test_swap_at_rtf_20_costs_no_deadline_miss(ros_domain_id, ros_node, tmp_path):
    """A swap of a full-grid policy (the map is 5.6 MB: loading it in the EMS's process held the
    GIL for 50-130 ms, more than the 50 ms period) during a real-time run at rtf 20. A
    real-time witness (``StallProbe``) runs beside it, so that a failure says whether the
    machine itself stalled."""
    from mhems_offline import DPProblem, load_dp_grids, solve
    from mhems.cycles import load_cycle
    from mhems.params import load_plant_params
    from mhems.settings import get_setting
    from mhems_ros.launch.policy_client import request_policy_load

    cyc = write_cycle_window(tmp_path, "nedc", 200)
    paths = {}
    for key, theta in (("a", True), ("b", False)):
        res = solve(DPProblem(load_cycle(cyc), get_setting("hybrid-cold"), load_plant_params(), load_dp_grids(),
                              with_theta=theta), simulate_forward=False)
        assert res.success, res.message
        paths[key] = res.policy.save(tmp_path / f"{key}.npz")
    with StallProbe(tmp_path) as probe:
        proc = start_emulate(["--cycle", str(cyc), "--setting", "hybrid-cold", "--policy", str(paths["a"]),
                              "--clock", "realtime", "--rtf", "20", "--no-record"], ros_domain_id, run_id="rtswap")
        try:
            StatsWatcher(ros_node("rtswap_watch"), "rtswap").wait_for(lambda m: m.steps >= 30, 90.0, proc)
            workers = _ems_children("rtswap")
            t_swap = time.time()
            r = request_policy_load(paths["b"], domain_id=ros_domain_id, run_id="rtswap", timeout_s=30.0)
            t_done = time.time()
            assert r.success, r.message
            # the swap started no process: its policy worker has been there since the EMS's start
            assert len(workers) == 1 and _ems_children("rtswap") == workers, workers
        finally:
            code, s, log = finish(proc)
    assert s["policy_swaps"] == 1 and 30 <= s["policy_events"][0]["step"] < 200, log
    # on a miss, the message carries what tells the loop's fault from the machine's: the
    # witness's gaps, the swap's wall times and the nodes' lines about it (tests/conftest.py
    # prints it even when the rerun passes). Before the exit code: misses make it 1.
    lines = [x for x in log.splitlines() if any(w in x.lower() for w in ("deadline", "policy", "swap", "miss"))]
    diagnosis = (f"{probe.report()}\nswap requested at wall {t_swap:.3f}, answered at {t_done:.3f}\n"
                 + "\n".join(lines[-40:]))
    assert s["deadline_misses"] == 0 and s["fallback_steps"] == 0, f"{s}\n{diagnosis}"
    assert code == 0, log
    print(f"\nswap at rtf 20: misses {s['deadline_misses']}, latency p50/p99/max {s['latency_ms_p50']:.2f}/"
          f"{s['latency_ms_p99']:.2f}/{s['latency_ms_max']:.2f} ms")


def _policies(pid: str) -> dict[int, int]:
    """Scheduling policy of each thread of process ``pid``."""

    out = {}
    for t in os.listdir(f"/proc/{pid}/task"):
        try:
            out[int(t)] = os.sched_getscheduler(int(t))
        except ProcessLookupError:
            pass
    return out


@pytest.mark.realtime
def test_runs_starting_beside_a_real_time_run_cost_it_no_miss(ros_domain_id, ros_node, tmp_path):
    """Two short runs start, one after the other, beside a real-time run at rtf 20. Their
    plant and EMS construct themselves (0.5-0.7 s of CPU each) under normal scheduling and
    take SCHED_FIFO only for their loops: started at SCHED_FIFO, they queued the running
    run's loop threads behind them (1 miss, latency max 54-123 ms, in each of 3 runs). Every
    thread of the running loop nodes is SCHED_FIFO; the EMS's policy worker is not."""

    cyc = write_cycle_window(tmp_path, "nedc", 200)
    policy = solve_policy(cyc, "hybrid-cold", True, tmp_path / "p.npz")
    short = write_cycle_window(tmp_path, "nedc", 20, stem="nedc20")
    short_policy = solve_policy(short, "hybrid-cold", True, tmp_path / "short.npz")
    proc = start_emulate(["--cycle", str(cyc), "--setting", "hybrid-cold", "--policy", str(policy),
                          "--clock", "realtime", "--rtf", "20", "--no-record"], ros_domain_id, run_id="rtbeside")
    others = []
    try:
        StatsWatcher(ros_node("rtbeside_watch"), "rtbeside").wait_for(lambda m: m.steps >= 30, 90.0, proc)
        for module in ("mhems_ros.nodes.plant", "mhems_ros.nodes.ems"):
            threads = _policies(_node_pid(module, "rtbeside"))
            assert len(threads) > 3 and set(threads.values()) == {os.SCHED_FIFO}, (module, threads)
        ((worker, _),) = _ems_children("rtbeside")
        assert os.sched_getscheduler(worker) == os.SCHED_OTHER
        for i in range(2):
            other = start_emulate(["--cycle", str(short), "--setting", "hybrid-cold", "--policy", str(short_policy),
                                   "--clock", "realtime", "--rtf", "20", "--no-record", "--max-misses", "20"],
                                  ros_domain_id, run_id=f"rtbeside{i}")
            others.append(finish(other))
    finally:
        code, s, log = finish(proc)
    for other_code, _, other_log in others:
        assert other_code == 0, other_log
    assert s["deadline_misses"] == 0 and s["fallback_steps"] == 0, s
    assert code == 0, log
    print(f"\n2 runs started beside one at rtf 20: misses 0, latency p99/max {s['latency_ms_p99']:.2f}/"
          f"{s['latency_ms_max']:.2f} ms")


def test_a_scheduling_request_applies_to_every_thread_or_is_refused_whole():
    """``sched.apply`` in a child process: a priority reaches the threads started before it
    and after it; a malformed one is refused with its value named, leaving normal scheduling."""
    code = (
        "import os, threading\n"
        "from mhems_ros.transport import sched\n"
        "os.environ[sched.ENV] = __import__('sys').argv[1]\n"
        "req = sched.take_request()\n"
        "assert sched.ENV not in os.environ\n"
        "ev = threading.Event(); before = threading.Thread(target=ev.wait); before.start()\n"
        "print(sched.apply(req))\n"
        "after = threading.Thread(target=ev.wait); after.start()\n"
        "print(sorted({os.sched_getscheduler(int(t)) for t in os.listdir('/proc/self/task')}))\n"
        "ev.set()\n"
    )
    outs = {}
    for request in ("7", "seven"):
        r = subprocess.run([sys.executable, "-c", code, request], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        outs[request] = r.stdout.splitlines()
    assert outs["7"][0].startswith("SCHED_FIFO priority 7 on ") and outs["7"][1] == str([os.SCHED_FIFO]), outs
    assert "refused" in outs["seven"][0] and "'seven'" in outs["seven"][0], outs
    assert outs["seven"][1] == str([os.SCHED_OTHER]), outs


def test_the_policy_worker_of_a_real_time_ems_runs_under_normal_scheduling():
    """A worker started by a SCHED_FIFO process (a replacement after a failure is started
    from the running EMS) is spawned with SCHED_OTHER."""
    code = (
        "import os\n"
        "os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))\n"
        "from mhems_ros.transport.policy_prep import PrepWorker\n"
        "w = PrepWorker().start()\n"
        "print(os.sched_getscheduler(0), os.sched_getscheduler(w.pid))\n"
        "w.close()\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == [str(os.SCHED_FIFO), str(os.SCHED_OTHER)], r.stdout
