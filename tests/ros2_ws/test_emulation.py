"""Closed-loop emulation over ROS 2: player, plant and EMS as separate processes.

Every run goes through ``mhems emulate`` (the launcher) with real DP policies
(``mhems_offline``, coarse grids) on the first 200 s of NEDC, written to a CSV of its own.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from emulation_helpers import (
    REPO, StatsWatcher, child_env, finish, read_topic, run_emulate, solve_policy, start_emulate,
    write_cycle_window,
)

from mhems.strategies.dp_policy import lookahead_decider

pytestmark = pytest.mark.ros

REL_TOL = 1e-9


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> dict:
    """Short cycle, its policies (hybrid cold with and without theta, conventional cold),
    a policy of another cycle, a corrupt file, and a parameter file with other values."""
    d = tmp_path_factory.mktemp("emulation")
    cyc = write_cycle_window(d, "nedc", 200)
    other = write_cycle_window(d, "nedc", 120, stem="nedc120")
    out = {"dir": d, "cycle": cyc}
    for key, setting, theta in (("hc_theta", "hybrid-cold", True), ("hc_notheta", "hybrid-cold", False),
                                ("cc", "conventional-cold", True)):
        out[key] = solve_policy(cyc, setting, theta, d / f"{key}.npz")
    out["other_cycle"] = solve_policy(other, "hybrid-cold", True, d / "other_cycle.npz")
    corrupt = d / "corrupt.npz"
    corrupt.write_bytes(out["hc_theta"].read_bytes()[:300])
    out["corrupt"] = corrupt
    plant = (REPO / "params" / "plant.yaml").read_text()
    assert "gravity_m_s2: 9.81" in plant
    other_params = d / "plant_other.yaml"
    other_params.write_text(plant.replace("gravity_m_s2: 9.81", "gravity_m_s2: 9.80"))
    out["other_params"] = other_params
    return out


def _plant(setting: str):
    from mhems.params import load_plant_params
    from mhems.settings import get_setting

    return get_setting(setting).plant(load_plant_params())


def _offline_fuel(cycle: Path, setting: str, controller) -> float:
    from mhems.cycles import load_cycle
    from mhems.params import load_plant_params
    from mhems.settings import get_setting
    from mhems.simulate import simulate

    s = get_setting(setting)
    p = s.plant(load_plant_params())
    return simulate(load_cycle(cycle), p, s.initial_state(p), controller).fuel_g


def _children(proc: subprocess.Popen) -> list:
    import psutil

    try:
        return psutil.Process(proc.pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def _assert_gone(procs: list, timeout_s: float = 5.0) -> None:
    import psutil

    gone, alive = psutil.wait_procs(procs, timeout=timeout_s)
    assert not alive, f"processes left running: {[(p.pid, p.cmdline()) for p in alive]}"


def _wait_for_child(proc: subprocess.Popen, module: str, timeout_s: float = 60.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for c in _children(proc):
            try:
                if module in " ".join(c.cmdline()):
                    return c
            except Exception:  # noqa: BLE001 - exited meanwhile
                continue
        time.sleep(0.1)
    raise AssertionError(f"no {module} child of the launcher")


def _policy_controller(pol, plant, lookup: str = "lookahead"):
    """The offline controller of a policy file: the dp-policy strategy, as every run builds it."""
    from mhems.strategies import make_strategy

    return make_strategy("dp-policy", plant, policy=pol, lookup=lookup).controller()


# --- lockstep: closed loop == offline forward simulation --------------------------------
LOCKSTEP_CASES = [("hc_theta", "hybrid-cold"), ("hc_notheta", "hybrid-cold"), ("cc", "conventional-cold")]


@pytest.fixture(scope="module")
def lockstep_runs(work, new_ros_domain_id) -> dict:
    """The three lockstep runs of the next test, started together, each in a domain of its own
    (lockstep runs are exact whatever the load: one run's wall time instead of three)."""
    procs = {key: start_emulate(["--cycle", str(work["cycle"]), "--setting", setting, "--policy", str(work[key]),
                                 "--clock", "lockstep", "--no-record"], new_ros_domain_id())
             for key, setting in LOCKSTEP_CASES}
    return {key: finish(p) for key, p in procs.items()}


@pytest.mark.parametrize("key, setting", LOCKSTEP_CASES)
def test_lockstep_fuel_equals_offline_simulation(work, lockstep_runs, key, setting):
    from mhems.policy import load_policy

    code, s, log = lockstep_runs[key]
    assert code == 0, log
    assert s["finished"] and s["steps"] == s["n_steps"] == 200
    offline = _offline_fuel(work["cycle"], setting, _policy_controller(load_policy(work[key]), _plant(setting)))
    assert s["offline_fuel_g"] == pytest.approx(offline, rel=1e-12)
    assert abs(s["fuel_g"] - offline) / offline < REL_TOL, (s["fuel_g"], offline)
    assert s["deadline_misses"] == 0 and s["fallback_steps"] == 0
    assert s["policy_sha256"] == load_policy(work[key]).sha256
    assert set(s["exit_status"].values()) == {0}, s["exit_status"]
    assert s["latency_ms_p50"] > 0 and s["rtf"] > 0


def test_recorded_run_replays_to_the_same_fuel(work, ros_domain_id, tmp_path):
    """Record a lockstep run, check the bag against the policy, replay the bag's reference."""
    from mhems.bag.reader import read_metadata
    from mhems.policy import load_policy

    pol = load_policy(work["hc_theta"])
    decide = lookahead_decider(pol, _plant("hybrid-cold"))
    bag = tmp_path / "run.mcap"
    common = ["--setting", "hybrid-cold", "--policy", str(work["hc_theta"]), "--clock", "lockstep"]
    code, s, log = run_emulate(["--cycle", str(work["cycle"]), *common, "--record", str(bag)], ros_domain_id)
    assert code == 0, log
    assert s["record"] == str(bag) and bag.exists()
    states = {m.step: m for m in read_topic(bag, "/mhems/state")}
    commands = read_topic(bag, "/mhems/command")
    refs = read_topic(bag, "/mhems/reference")
    assert sorted(states) == list(range(201)), "every state from step 0 is recorded"
    assert [c.step for c in commands] == list(range(200))
    assert [r.step for r in refs] == list(range(200)) and refs[-1].last
    for c in commands:  # the EMS sent exactly the policy's command for the recorded state
        x = states[c.step]
        assert (c.mode, c.sigma, True) == decide(c.step, x.rotor_energy_j, x.mode_prev, x.temp_powertrain_c)
        assert c.policy_sha256 == pol.sha256
    assert states[200].done and states[200].fuel_total_g == s["fuel_g"]
    clock_s = {c.clock.sec for c in read_topic(bag, "/clock")}  # lockstep: every 8 steps and the end
    assert set(range(0, 201, 8)) | {200} <= clock_s <= set(range(201))
    stats = read_topic(bag, "/mhems/stats")
    assert stats[-1].finished and stats[-1].steps == 200
    run = read_metadata(bag)["mhems_run"]
    assert run["cycle_sha256"] == refs[0].cycle_sha256 and run["policy_sha256"] == pol.sha256
    assert run["setting"] == "hybrid-cold" and "params_sha256" in run
    # a second, independent reader: rosbags opens the single .mcap as a ROS 2 bag
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == "/mhems/state"]
        rb_states = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(connections=conns)]
    assert sorted(m.step for m in rb_states) == list(range(201)), "rosbags sees every step's state"
    assert max(rb_states, key=lambda m: m.step).fuel_total_g == s["fuel_g"]

    # the two replays of the bag at once (each its own run id; lockstep: exact whatever the load)
    other = ["--setting", "hybrid-cold", "--policy", str(work["hc_notheta"]), "--clock", "lockstep"]
    replays = [start_emulate(["--replay", str(bag), *args, "--no-record"], ros_domain_id) for args in (common, other)]
    (code, r, log), (code_o, o, log_o) = [finish(p) for p in replays]
    assert code == 0, log
    assert r["cycle"] == s["cycle"] and r["cycle_sha256"] == s["cycle_sha256"]
    assert r["fuel_g"] == s["fuel_g"], "replaying the run's own bag reproduces its fuel exactly"
    assert abs(r["offline_fuel_g"] - s["offline_fuel_g"]) / s["offline_fuel_g"] < REL_TOL

    assert code_o == 0, log_o
    assert o["cycle_sha256"] == s["cycle_sha256"] and o["policy_sha256"] != s["policy_sha256"]
    # another policy drives the recorded reference: its fuel is that policy's own offline run (on
    # this 200 s cold window the comfort constraints keep the engine on, so both may coincide)
    assert abs(o["fuel_g"] - o["offline_fuel_g"]) / o["offline_fuel_g"] < REL_TOL
    assert abs(o["fuel_g"] - o["offline_fuel_g"]) / o["offline_fuel_g"] < REL_TOL


# --- refusals -------------------------------------------------------------------------------
def _node_args(module: str, params: list[str]) -> list[str]:
    args = [sys.executable, "-m", module, "--ros-args"]
    for p in params:
        args += ["-p", p]
    return args


def _run_node(module: str, params: list[str], domain_id: int, timeout_s: float = 60.0):
    return subprocess.run(_node_args(module, params), capture_output=True, text=True, timeout=timeout_s,
                          env=child_env(domain_id))


def _run_nodes(commands: list[list[str]], domain_id: int, timeout_s: float = 60.0) -> list[subprocess.CompletedProcess]:
    """Each command at once (nodes that refuse their parameters at start: each exits on its own
    check, whatever the others do), then their results in order, as ``subprocess.run`` gives."""
    procs = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env(domain_id))
             for c in commands]
    out = []
    try:
        for c, p in zip(commands, procs):
            stdout, stderr = p.communicate(timeout=timeout_s)
            out.append(subprocess.CompletedProcess(c, p.returncode, stdout, stderr))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    return out


def test_ems_refuses_a_policy_of_another_cycle_or_parameter_set(work, ros_domain_id):
    cycle, params, powertrain = _run_nodes([
        _node_args("mhems_ros.nodes.ems", [f"policy_path:={work['other_cycle']}", f"cycle:={work['cycle']}",
                                          "setting:=hybrid-cold"]),
        _node_args("mhems_ros.nodes.ems", [f"policy_path:={work['hc_theta']}", f"params_file:={work['other_params']}",
                                          "setting:=hybrid-cold"]),
        _node_args("mhems_ros.nodes.ems", [f"policy_path:={work['hc_theta']}", "setting:=conventional-cold"])],
        ros_domain_id)
    p = cycle
    assert p.returncode == 2, p.stderr
    assert "solved for cycle 'nedc120'" in p.stderr and "'nedc200'" in p.stderr
    p = params
    assert p.returncode == 2, p.stderr
    assert "plant parameters sha256" in p.stderr
    p = powertrain
    assert p.returncode == 2 and "hybrid powertrain" in p.stderr, p.stderr


def test_emulate_refuses_a_mismatched_policy_before_starting_nodes(work, ros_domain_id):
    code, s, log = run_emulate(["--cycle", "nedc", "--setting", "hybrid-cold", "--policy", str(work["hc_theta"]),
                                "--clock", "lockstep", "--no-record"], ros_domain_id, timeout_s=60)
    assert code == 2 and s is None
    assert "mhems emulate: error:" in log and "solved for cycle 'nedc200'" in log and "'nedc'" in log


def test_replay_of_a_bag_without_reference_is_refused(work, ros_domain_id, tmp_path):
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock

    from mhems.bag.writer import BagWriter

    bag = tmp_path / "clock_only.mcap"
    with BagWriter(bag) as w:
        ch = w.add_topic("/clock", "rosgraph_msgs/msg/Clock")
        w.write(ch, serialize_message(Clock()), 1, 1)
    p = _run_node("mhems_ros.nodes.cycle_player", [f"replay_bag:={bag}"], ros_domain_id)
    assert p.returncode == 2
    assert "/mhems/reference" in p.stderr and "not in the bag" in p.stderr, p.stderr
    code, s, log = run_emulate(["--replay", str(bag), "--setting", "hybrid-cold", "--policy",
                                str(work["hc_theta"]), "--clock", "lockstep", "--no-record"], ros_domain_id)
    assert code == 2 and "not in the bag" in log


def test_plant_refuses_bad_parameters_at_start(ros_domain_id):
    script = Path(sys.prefix) / "lib" / "mhems_ros" / "plant_node"  # the console script (colcon layout)
    assert script.exists(), f"console script {script} not installed"
    clock, fallback, rtf, setting = _run_nodes([
        _node_args("mhems_ros.nodes.plant", ["clock_mode:=sometimes"]),
        [str(script), "--ros-args", "-p", "fallback:=pray"],
        _node_args("mhems_ros.nodes.plant", ["rtf:=-1.0"]),
        _node_args("mhems_ros.nodes.plant", ["setting:=hybrid-lukewarm"])], ros_domain_id)
    p = clock
    assert p.returncode == 2 and "clock_mode" in p.stderr and "sometimes" in p.stderr, p.stderr
    p = fallback
    assert p.returncode == 2 and "fallback" in p.stderr and "pray" in p.stderr, p.stderr
    p = rtf
    assert p.returncode == 2 and "rtf" in p.stderr, p.stderr
    p = setting
    assert p.returncode == 2 and "unknown setting 'hybrid-lukewarm'" in p.stderr, p.stderr


# --- runtime policy swap ------------------------------------------------------------------------
def test_policy_swap_mid_run(work, ros_domain_id, ros_node, tmp_path):
    """Service and parameter: a corrupt and a mismatched file are refused (the running policy
    stays), a good one takes effect at the step the service named; the bag shows it.

    The service/parameter timeouts are generous: under load a DDS reply sent before the
    server's reply writer has matched a new client waits for the next heartbeat (3 s)."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    from mhems.policy import load_policy
    from mhems_ros.launch.policy_client import request_policy_load

    old, new = load_policy(work["hc_theta"]), load_policy(work["hc_notheta"])
    bag = tmp_path / "swap.mcap"
    rid = "swaptest"  # the run's nodes are /mhems/swaptest/mhems_ems, ...
    proc = start_emulate(["--cycle", str(work["cycle"]), "--setting", "hybrid-cold", "--policy",
                          str(work["hc_theta"]), "--clock", "lockstep", "--record", str(bag),
                          "--set", "ems.delay_ms=60"], ros_domain_id, run_id=rid)
    try:
        node = ros_node("swap_test")
        watch = StatsWatcher(node, rid)
        watch.wait_for(lambda m: m.steps >= 5, 90.0, proc)
        # 1. corrupt file through the service: refused, with the reason
        r = request_policy_load(work["corrupt"], domain_id=ros_domain_id, timeout_s=30.0)
        assert not r.success and "corrupt" in r.message
        # 2. the good file through the `mhems policy load` command line
        p = subprocess.run([sys.executable, "-m", "mhems_app.cli", "policy", "load", "--policy", str(work["hc_notheta"]),
                            "--domain-id", str(ros_domain_id), "--timeout", "30"], capture_output=True, text=True,
                           timeout=60, env=child_env(ros_domain_id))
        assert p.returncode == 0, p.stderr
        assert "takes effect at step" in p.stdout
        eff = int(p.stdout.rsplit("step", 1)[1].strip())
        # 3. a policy of another cycle through the parameter: rejected with the reason
        client = AsyncParameterClient(node, f"/mhems/{rid}/mhems_ems")
        assert client.wait_for_services(timeout_sec=30.0)
        fut = client.set_parameters([Parameter("policy_path", value=str(work["other_cycle"]))])
        watch.executor.spin_until_future_complete(fut, timeout_sec=30.0)
        res = fut.result().results[0]
        assert not res.successful and "solved for cycle 'nedc120'" in res.reason
        fut = client.set_parameters([Parameter("delay_ms", value=-5.0)])  # out of range
        watch.executor.spin_until_future_complete(fut, timeout_sec=30.0)
        assert not fut.result().results[0].successful
        fut = client.set_parameters([Parameter("delay_ms", value=0.0)])  # finish quickly
        watch.executor.spin_until_future_complete(fut, timeout_sec=30.0)
        assert fut.result().results[0].successful
        plant = AsyncParameterClient(node, f"/mhems/{rid}/mhems_plant")
        assert plant.wait_for_services(timeout_sec=30.0)
        fut = plant.set_parameters([Parameter("fallback", value="coin-toss")])
        watch.executor.spin_until_future_complete(fut, timeout_sec=30.0)
        res = fut.result().results[0]
        assert not res.successful and "coin-toss" in res.reason
    finally:
        code, s, log = finish(proc)
    assert code == 0, log
    assert s["policy_swaps"] == 1 and s["finished"]
    assert 5 <= eff < 200, f"swap must happen mid-run, got step {eff}"
    states = {m.step: m for m in read_topic(bag, "/mhems/state")}
    plant = _plant("hybrid-cold")
    dec = {old.sha256: lookahead_decider(old, plant), new.sha256: lookahead_decider(new, plant)}
    for c in read_topic(bag, "/mhems/command"):
        pol = new if c.step >= eff else old
        x = states[c.step]
        assert c.policy_sha256 == pol.sha256, c.step
        assert (c.mode, c.sigma, True) == dec[pol.sha256](c.step, x.rotor_energy_j, x.mode_prev, x.temp_powertrain_c)
    events = read_topic(bag, "/mhems/policy_events")
    accepted = [e for e in events if e.accepted]
    refused = [e for e in events if not e.accepted]
    assert [(e.step, e.policy_sha256) for e in accepted] == [(eff, new.sha256)]
    assert any("corrupt" in e.reason for e in refused) and any("nedc120" in e.reason for e in refused)

    # the closed loop equals the offline simulation of the switched controller
    def switched(k, x, v, a):
        return dec[(new if k >= eff else old).sha256](k, x[0], x[1], x[2])[:2]

    offline = _offline_fuel(work["cycle"], "hybrid-cold", switched)
    assert abs(s["fuel_g"] - offline) / offline < REL_TOL


def test_ems_lookahead_is_feasible_where_the_nearest_grid_control_is_not(work, ros_domain_id, tmp_path):
    """On the coarse test policy the nearest-grid rule sends controls that are infeasible at the
    plant's actual state (off the grid): the plant's guard overrides them, counts them, and the
    loop still equals the offline simulation (exit 0: the fuel is a valid figure). The EMS's
    lookahead (the default) sends a feasible control at every step, as the offline simulation."""
    from mhems.policy import load_policy

    path = work["hc_theta"]
    plant = _plant("hybrid-cold")
    near = simulate_with(work["cycle"], plant, _policy_controller(load_policy(path), plant, "nearest"))
    assert near.infeasible_steps, "the test needs a policy whose nearest-grid control is infeasible somewhere"
    common = ["--cycle", str(work["cycle"]), "--setting", "hybrid-cold", "--policy", str(path),
              "--clock", "lockstep", "--no-record"]
    # the nearest-grid run and the lookahead one at once (each its own run id; lockstep: exact)
    runs = [start_emulate(args, ros_domain_id) for args in ([*common, "--lookup", "nearest"], common)]
    (code, s, log), lookahead = [finish(p) for p in runs]
    assert code == 0 and s["finished"], log
    assert s["infeasible_steps"] == len(near.infeasible_steps) and not s["feasible"]
    assert s["overrides"] == near.overrides and sum(s["overrides"].values()) == len(near.infeasible_steps)
    assert s["fuel_valid"] and abs(s["fuel_g"] - near.fuel_g) / near.fuel_g < REL_TOL
    code, s, log = lookahead
    assert code == 0, log
    assert s["infeasible_steps"] == 0 and s["feasible"] and s["lookup"] == "lookahead"
    offline = _offline_fuel(work["cycle"], "hybrid-cold", _policy_controller(load_policy(path), plant))
    assert abs(s["fuel_g"] - offline) / offline < REL_TOL


def simulate_with(cycle: Path, plant, controller):
    from mhems.cycles import load_cycle
    from mhems.settings import get_setting
    from mhems.simulate import simulate

    return simulate(load_cycle(cycle), plant, get_setting("hybrid-cold").initial_state(plant), controller)


# --- real time ----------------------------------------------------------------------------------
@pytest.mark.realtime
def test_realtime_at_high_rtf_reports_statistics(work, ros_domain_id):
    code, s, log = run_emulate(["--cycle", str(work["cycle"]), "--setting", "hybrid-cold", "--policy",
                                str(work["hc_theta"]), "--clock", "realtime", "--rtf", "50", "--no-record",
                                "--max-misses", "199"], ros_domain_id)
    assert code == 0, log
    assert s["finished"] and s["steps"] == 200
    assert 25.0 < s["rtf"] <= 51.0, s["rtf"]  # paced by the wall clock, not as fast as possible
    assert 0 < s["latency_ms_p50"] <= s["latency_ms_p99"] <= s["latency_ms_max"]
    assert s["fallback_steps"] == s["deadline_misses"] < 200
    print(f"\nrealtime rtf 50 on 200 s: rtf {s['rtf']:.1f}, latency p50/p99 {s['latency_ms_p50']:.2f}/"
          f"{s['latency_ms_p99']:.2f} ms, deadline misses {s['deadline_misses']}")


@pytest.mark.realtime
def test_realtime_slow_ems_misses_deadlines_without_hanging(work, ros_domain_id):
    """A 45 ms EMS at a 20 ms period: the run finishes on the fallback, reports the misses and
    the achieved rtf, and fails (exit 1) because the misses exceed --max-misses (default 0)."""
    t0 = time.monotonic()
    args = ["--cycle", str(work["cycle"]), "--setting", "hybrid-cold", "--policy", str(work["hc_theta"]),
            "--clock", "realtime", "--rtf", "50", "--no-record", "--set", "ems.delay_ms=45"]
    code, s, log = run_emulate(args, ros_domain_id)
    assert code == 1, log
    assert s["finished"] and s["steps"] == 200 and s["max_misses"] == 0
    assert s["deadline_misses"] > 100 and s["fallback_steps"] == s["deadline_misses"]
    assert any("deadline misses (more than --max-misses 0; achieved rtf" in p for p in s["problems"]), s["problems"]
    assert s["rtf"] > 0 and not s["failed_nodes"]
    assert time.monotonic() - t0 < 60
    assert s["fuel_g"] != s["offline_fuel_g"]
    code, s, log = run_emulate([*args, "--max-misses", "200"], ros_domain_id)  # a bound it stays within
    assert code == 0 and s["deadline_misses"] <= 200 and s["problems"] == [], log


# --- failures -----------------------------------------------------------------------------------
@pytest.mark.serial  # counts files in /dev/shm: another run beside it would add its own
def test_killed_ems_plant_falls_back_launcher_reports_it(work, ros_domain_id, ros_context, ros_node):
    proc = start_emulate(["--cycle", str(work["cycle"]), "--setting", "hybrid-cold", "--policy",
                          str(work["hc_theta"]), "--clock", "lockstep", "--no-record", "--set", "ems.delay_ms=15",
                          "--max-misses", "200"], ros_domain_id, run_id="killtest")
    from mhems_ros.transport.shm import shm_names as _shm_names

    kids = []
    shm_before = _shm_names()
    try:
        watch_node = ros_node("kill_test")
        watch = StatsWatcher(watch_node, "killtest")
        ems = _wait_for_child(proc, "mhems_ros.nodes.ems")
        watch.wait_for(lambda m: m.steps >= 10, 90.0, proc)
        kids = _children(proc)
        ems.kill()  # SIGKILL: no goodbye to DDS
    finally:
        code, s, log = finish(proc)
    t_end = time.time()
    assert code == 1, log
    assert s["finished"] and s["steps"] == 200, "the plant keeps stepping on the fallback"
    assert s["exit_status"]["mhems_ems"] == -signal.SIGKILL
    assert "mhems_ems" in s["failed_nodes"]
    assert s["fallback_steps"] > 0 and s["deadline_misses"] >= s["fallback_steps"] - 1
    assert s["exit_status"]["mhems_plant"] == 0 and s["exit_status"]["mhems_player"] == 0
    _assert_gone(kids)
    # Nothing of the killed run may be left once the next run has started (issue 26). This
    # test's own participant (the stats watcher) wrote to the run's ports, and a port a live
    # process maps is held: the launcher's end-of-run clean had to keep those. The watcher goes
    # first (a participant lives until its context is destroyed), then the next start's clean,
    # with the launcher's own rule and age guard, must find every one of the run's files stale.
    from mhems_ros.transport.shm import DEFAULT_MIN_AGE_S, clean_stale

    import rclpy

    watch_node.destroy_node()
    rclpy.try_shutdown(context=ros_context)
    ros_context.destroy()
    new = _shm_names() - shm_before
    time.sleep(max(0.0, DEFAULT_MIN_AGE_S - (time.time() - t_end)))
    clean_stale(None, min_age_s=DEFAULT_MIN_AGE_S)
    left = sorted(new & _shm_names())
    assert not left, f"Fast DDS files of the killed run left in /dev/shm after the next start: {left}"


def test_plant_refuses_invalid_commands_and_applies_the_fallback(work, ros_domain_id, ros_node, spawn_peer):
    """NaN sigma, a mode outside 1..3 and sigma > 1 on /mhems/command (the test is the EMS):
    the plant logs each with its step, applies the fallback instead, keeps every state finite
    and runs to the end of the cycle."""
    import math

    from rclpy.executors import SingleThreadedExecutor

    from mhems_interfaces.msg import EmsCommand, PlantState
    from mhems.names import TOPIC_COMMAND, TOPIC_STATE
    from mhems_ros.core.node_config import load_node_config
    from mhems_ros.transport.qos import command_qos, state_qos

    cfg = load_node_config()
    node = ros_node("test_ems")
    bad = {3: (2, math.nan), 4: (7, 0.0), 5: (2, 1.5)}  # step -> (mode, sigma)
    states: dict[int, object] = {}
    pub = node.create_publisher(EmsCommand, TOPIC_COMMAND, command_qos(cfg))

    def on_state(m) -> None:
        states[int(m.step)] = m
        if not m.done:
            mode, sigma = bad.get(int(m.step), (3, 0.0))
            pub.publish(EmsCommand(step=m.step, mode=mode, sigma=sigma))

    node.create_subscription(PlantState, TOPIC_STATE, on_state, state_qos(cfg))
    ex = SingleThreadedExecutor(context=node.context)
    ex.add_node(node)
    env = child_env(ros_domain_id)
    common = ["-p", "exit_when_done:=true", "-p", "start_timeout_s:=30.0"]
    spawn_peer([sys.executable, "-m", "mhems_ros.nodes.cycle_player", "--ros-args", "-p", f"cycle:={work['cycle']}",
                *common], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    plant = spawn_peer([sys.executable, "-m", "mhems_ros.nodes.plant", "--ros-args", "-p", "setting:=hybrid-cold",
                        "-p", "clock_mode:=lockstep", *common], env=env, stdout=subprocess.PIPE,
                       stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 90.0
    while plant.poll() is None and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.05)
    for _ in range(20):  # the last states in flight
        ex.spin_once(timeout_sec=0.05)
    assert plant.poll() is not None, "plant did not finish the cycle"
    log = plant.stdout.read()
    assert plant.returncode == 0, log
    n = max(states)
    assert states[n].done and n == states[n].n_steps == 200, (n, log[-2000:])
    for k, (mode, sigma) in bad.items():
        assert f"step {k}: invalid command on {TOPIC_COMMAND} (mode {mode}, sigma {sigma})" in log, log
        after = states[k + 1]  # the state after step k reports what step k applied
        assert after.fallback and after.mode_applied in (1, 2, 3) and 0.0 <= after.sigma_applied <= 1.0
    good = [states[k] for k in range(1, n + 1) if k - 1 not in bad]
    assert not any(m.fallback for m in good), "valid commands are applied as sent"
    for m in states.values():
        assert all(math.isfinite(getattr(m, f)) for f in ("rotor_energy_j", "temp_powertrain_c", "fuel_total_g"))


def test_sigkill_of_the_launcher_leaves_no_node_running(work, ros_domain_id, ros_node):
    proc = start_emulate(["--cycle", str(work["cycle"]), "--setting", "hybrid-cold", "--policy",
                          str(work["hc_theta"]), "--clock", "lockstep", "--no-record", "--set", "ems.delay_ms=20"],
                         ros_domain_id, run_id="sigkilltest")
    try:
        watch = StatsWatcher(ros_node("sigkill_test"), "sigkilltest")
        watch.wait_for(lambda m: m.steps >= 5, 90.0, proc)
        kids = _children(proc)
        assert len(kids) >= 3
        proc.kill()  # the launcher cannot clean up: the nodes get SIGINT from the kernel (PDEATHSIG)
    finally:
        proc.communicate(timeout=30)
    _assert_gone(kids, timeout_s=15.0)


# No rerun: once in 846 tests the plant exited 1 on SIGINT, its rclpy `take` raising
# "RuntimeError: Unable to convert call argument '0'" as the signal arrived mid-call (pybind11
# turns the pending KeyboardInterrupt into that error); mhems_ros.transport.process now takes such an
# error during a stop signal as the stop (`run_node`).
def test_sigint_to_the_launcher_stops_everything(work, ros_domain_id, ros_node):
    proc = start_emulate(["--cycle", str(work["cycle"]), "--setting", "hybrid-cold", "--policy",
                          str(work["hc_theta"]), "--clock", "lockstep", "--set", "ems.delay_ms=20",
                          "--record", str(work["dir"] / "interrupted.mcap")], ros_domain_id, run_id="siginttest")
    kids = []
    try:
        watch = StatsWatcher(ros_node("sigint_test"), "siginttest")
        watch.wait_for(lambda m: m.steps >= 5, 90.0, proc)
        kids = _children(proc)
        assert len(kids) >= 4
        os.kill(proc.pid, signal.SIGINT)
    finally:
        code, s, log = finish(proc)
    assert code == 130, log
    assert s["outcome"] == "interrupted by SIGINT" and not s["finished"]
    assert set(s["exit_status"].values()) == {0}, s["exit_status"]  # every node stopped cleanly on SIGINT
    _assert_gone(kids)
    from mhems.bag.reader import read_summary

    assert read_summary(work["dir"] / "interrupted.mcap").message_count > 0  # the recorder closed its file
