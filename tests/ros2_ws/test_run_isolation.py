"""Runs that never mix: every run lives under /mhems/<run_id> (mhems_ros.transport.run_id).

Two lockstep runs with different policies started together in one ROS domain each give
their solo fuel exactly and each bag holds only its own run; a chosen run id that is live
in the domain is refused; ``mhems policy load`` names the runs when it cannot tell.
"""
from __future__ import annotations

import subprocess
import sys

import pytest

from emulation_helpers import (
    StatsWatcher, child_env, finish, read_topic, run_emulate, set_ems_delay, solve_policy, start_emulate,
    write_cycle_window,
)

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def two_policies(tmp_path_factory):
    d = tmp_path_factory.mktemp("isolation")
    cyc = write_cycle_window(d, "nedc", 200)
    return cyc, {"a": solve_policy(cyc, "hybrid-warm", True, d / "a.npz"),
                 "b": _coarse_sigma_policy(cyc, d / "b.npz")}


def _coarse_sigma_policy(cyc, out):
    """Another policy of the same problem: the warm model on a coarser grid (10 kJ, sigma 0.5),
    so that its fuel differs from the test grid's (with the comfort constraints, nearby grids
    take the same decisions over this window)."""
    from mhems.cycles import load_cycle
    from mhems.params import load_plant_params
    from mhems.settings import get_setting
    from mhems_offline import DPProblem, load_dp_grids, solve

    res = solve(DPProblem(load_cycle(cyc), get_setting("hybrid-warm"), load_plant_params(),
                          load_dp_grids().with_steps(10000.0, 10.0, 0.5), False), simulate_forward=False)
    res.policy.save(out)
    return out


def test_run_id_names_and_rules():
    from mhems_ros.transport.run_id import RunIdError, check_run_id, new_run_id, remap_args, run_name

    rid = new_run_id()
    assert check_run_id(rid) == rid and rid != new_run_id()
    assert run_name("/mhems/state", "r1") == "/mhems/r1/state"
    assert run_name("/clock", "r1") == "/mhems/r1/clock"
    assert run_name("/mhems/ems/load_policy", "r1") == "/mhems/r1/ems/load_policy"
    assert run_name("/mhems/state", None) == "/mhems/state"
    rules = remap_args("r1")
    assert rules[:2] == ["-r", "__ns:=/mhems/r1"] and "/clock:=/mhems/r1/clock" in rules
    for bad in ("", "1abc", "a/b", "a b", "x" * 64):
        with pytest.raises(RunIdError, match="not a valid run id"):
            check_run_id(bad)


def test_two_runs_in_one_domain_give_their_solo_results(two_policies, ros_domain_id, new_ros_domain_id, tmp_path):
    from mhems.bag.reader import read_metadata
    from mhems.policy import load_policy

    cyc, pols = two_policies
    common = ["--cycle", str(cyc), "--setting", "hybrid-warm", "--clock", "lockstep"]
    # each solo run alone in a domain of its own, started with the pair: no participant of the
    # pair's domain can reach it, and lockstep runs are exact whatever the load (one run's wall
    # time instead of three)
    solo_procs = {key: start_emulate([*common, "--policy", str(pol), "--no-record"], new_ros_domain_id())
                  for key, pol in pols.items()}
    # together, in the same domain; 25 ms per command (5 s a run) so that the two loops overlap even
    # when one starts seconds after the other on a loaded machine
    procs = {key: start_emulate([*common, "--policy", str(pol), "--record", str(tmp_path / f"{key}.mcap"),
                                 "--set", "ems.delay_ms=25"], ros_domain_id) for key, pol in pols.items()}
    solo_runs = {key: finish(p) for key, p in solo_procs.items()}
    runs = {key: finish(p) for key, p in procs.items()}
    solo = {}
    for key, (code, s, log) in solo_runs.items():
        assert code == 0, log
        solo[key] = s["fuel_g"]
    assert solo["a"] != solo["b"], "the test needs two policies with different fuels"
    windows = {}
    for key, (code, s, log) in runs.items():
        assert code == 0, log
        assert s["fuel_g"] == solo[key], f"run {key}: {s['fuel_g']} together, {solo[key]} alone"
        assert s["record_complete"], s["record_problem"]
        bag = tmp_path / f"{key}.mcap"
        sha = load_policy(pols[key]).sha256
        refs = read_topic(bag, "/mhems/reference")
        states = read_topic(bag, "/mhems/state")
        commands = read_topic(bag, "/mhems/command")
        assert [r.step for r in refs] == list(range(200)), "only this run's references, once each"
        assert sorted(m.step for m in states) == list(range(201))
        assert [c.step for c in commands] == list(range(200))
        assert {c.policy_sha256 for c in commands} == {sha}, "only this run's EMS"
        assert max(states, key=lambda m: m.step).fuel_total_g == s["fuel_g"]
        run_md = read_metadata(bag)["mhems_run"]
        assert run_md["run_id"] == s["run_id"]
        from mhems.bag.reader import read_messages

        logs = [log_ns for log_ns, _pub, _m in read_messages(bag, "/mhems/state")]
        windows[key] = (min(logs), max(logs))
    assert runs["a"][1]["run_id"] != runs["b"][1]["run_id"]
    (a0, a1), (b0, b1) = windows["a"], windows["b"]
    assert a0 < b1 and b0 < a1, f"the two loops did not overlap: {windows}"


def test_a_live_run_id_is_refused_and_policy_load_names_the_runs(two_policies, ros_domain_id, ros_node):
    cyc, pols = two_policies
    args = ["--cycle", str(cyc), "--setting", "hybrid-warm", "--policy", str(pols["a"]), "--clock", "lockstep",
            "--no-record"]
    first = start_emulate([*args, "--set", "ems.delay_ms=200"], ros_domain_id, run_id="dup")  # 40 s of loop: still live under load
    second = None
    try:
        watch_first = StatsWatcher(ros_node("dup_watch"), "dup")
        watch_first.wait_for(lambda m: m.steps >= 3, 90.0, first)
        code, s, log = run_emulate([*args, "--run-id", "dup"], ros_domain_id)
        assert code == 2 and s is None, log
        assert "--run-id dup: another run with this id is live on ROS domain" in log, log
        # a second run under another id: `mhems policy load` without --run-id cannot tell them apart
        second = start_emulate([*args, "--set", "ems.delay_ms=100"], ros_domain_id, run_id="other")
        watch_second = StatsWatcher(ros_node("other_watch"), "other")
        watch_second.wait_for(lambda m: m.steps >= 3, 90.0, second)
        p = subprocess.run([sys.executable, "-m", "mhems_app.cli", "policy", "load", "--policy", str(pols["a"]),
                            "--domain-id", str(ros_domain_id), "--timeout", "20"], capture_output=True, text=True,
                           timeout=60, env=child_env(ros_domain_id))
        assert p.returncode != 0 and "/mhems/dup/ems/load_policy" in p.stderr \
            and "/mhems/other/ems/load_policy" in p.stderr and "--run-id" in p.stderr, p.stderr
        p = subprocess.run([sys.executable, "-m", "mhems_app.cli", "policy", "load", "--policy", str(pols["b"]),
                            "--domain-id", str(ros_domain_id), "--run-id", "other", "--timeout", "30"],
                           capture_output=True, text=True, timeout=90, env=child_env(ros_domain_id))
        assert p.returncode == 0 and "takes effect at step" in p.stdout, p.stderr
        # every call made: the rest of both runs at full speed (their delays only kept them live)
        set_ems_delay(watch_first, "dup", 0.0, first)
        set_ems_delay(watch_second, "other", 0.0, second)
    finally:
        code, s, log = finish(first)
        if second is not None:
            code2, s2, log2 = finish(second)
    assert code == 0 and s["policy_swaps"] == 0, log
    assert code2 == 0 and s2["policy_swaps"] == 1, log2
