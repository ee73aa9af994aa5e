"""EMS strategies in the loop (``mhems emulate --strategy``): a causal strategy fed with the
player's demand equals its offline simulation in lockstep, on a cycle perturbed by a driver
as well, and strategies swap with each other while the loop runs."""
from __future__ import annotations

import re
import subprocess
import sys

import pytest

from emulation_helpers import (
    REPO, StatsWatcher, child_env, finish, read_topic, set_ems_delay, solve_policy, start_emulate,
    write_cycle_window,
)

from mhems.strategies.dp_policy import lookahead_decider

pytestmark = pytest.mark.ros

REL_TOL = 1e-9
RULES = REPO / "params" / "strategies.yaml"
#: EMS delay per step in the swap tests [ms]: 200 steps last 20 s, longer than the service calls
#: take on a loaded machine (at 40 ms, 8 s, a CI run ended before its third call got through).
SWAP_DELAY_MS = 100


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("strategies")
    cyc = write_cycle_window(d, "nedc", 200)
    return {"cycle": cyc, "hc_theta": solve_policy(cyc, "hybrid-cold", True, d / "hc_theta.npz"),
            "hc_notheta": solve_policy(cyc, "hybrid-cold", False, d / "hc_notheta.npz")}


def _plant():
    from mhems.params import load_plant_params
    from mhems.settings import get_setting

    return get_setting("hybrid-cold").plant(load_plant_params())


def _offline(cycle, controller) -> float:
    from mhems.settings import get_setting
    from mhems.simulate import simulate

    p = _plant()
    return simulate(cycle, p, get_setting("hybrid-cold").initial_state(p), controller).fuel_g


@pytest.fixture(scope="module")
def rule_based_runs(work, new_ros_domain_id, tmp_path_factory) -> dict:
    """The two rule-based lockstep runs the next two tests read, started together (each in a
    domain of its own; lockstep runs are exact whatever the load): the clean trace, and the
    driver off the trace (recorded)."""
    bag = tmp_path_factory.mktemp("noisy") / "noisy.mcap"
    common = ["--cycle", str(work["cycle"]), "--setting", "hybrid-cold", "--strategy", "rule-based",
              "--clock", "lockstep"]
    procs = {"clean": start_emulate([*common, "--no-record"], new_ros_domain_id()),
             "noisy": start_emulate([*common, "--speed-noise", "0.5", "--seed", "7", "--record", str(bag)],
                                    new_ros_domain_id())}
    out = {key: finish(p) for key, p in procs.items()}
    out["noisy_bag"] = bag
    return out


def test_rule_based_in_the_loop_equals_its_offline_simulation(work, rule_based_runs):
    from mhems.cycles import load_cycle
    from mhems.strategies import make_strategy

    code, s, log = rule_based_runs["clean"]
    assert code == 0, log
    assert s["strategy"] == "rule-based" and s["policy"] is None and s["infeasible_steps"] == 0
    offline = _offline(load_cycle(work["cycle"]), make_strategy("rule-based", _plant()).controller())
    assert abs(s["fuel_g"] - offline) / offline < REL_TOL
    assert s["offline_fuel_g"] == pytest.approx(offline, rel=1e-12)


def test_a_driver_off_the_trace_is_seeded_and_simulated_alike(work, rule_based_runs):
    from mhems.cycles import load_cycle, perturb_speed
    from mhems.strategies import make_strategy

    bag = rule_based_runs["noisy_bag"]
    code, s, log = rule_based_runs["noisy"]
    assert code == 0, log
    noisy = perturb_speed(load_cycle(work["cycle"]), 0.5, 7)
    refs = read_topic(bag, "/mhems/reference")
    assert [r.speed_m_s for r in refs] == noisy.step_speed_m_s.tolist()  # the player plays the perturbed trace
    assert refs[0].cycle_sha256 == noisy.sha256 != load_cycle(work["cycle"]).sha256
    offline = _offline(noisy, make_strategy("rule-based", _plant()).controller())
    assert abs(s["fuel_g"] - offline) / offline < REL_TOL
    clean = _offline(load_cycle(work["cycle"]), make_strategy("rule-based", _plant()).controller())
    assert s["fuel_g"] != pytest.approx(clean, rel=1e-6)


def test_strategies_swap_with_each_other_mid_run(work, ros_domain_id, ros_node, tmp_path):
    """dp-policy -> rule-based (the command line, no file) -> dp-policy with another policy
    (the service); each takes effect at the step its reply named, the bag shows every command
    of each, and the run equals the offline simulation of the switched controller."""
    from mhems.policy import load_policy
    from mhems.strategies import file_sha256, make_strategy
    from mhems_ros.launch.policy_client import request_policy_load

    first, last = load_policy(work["hc_theta"]), load_policy(work["hc_notheta"])
    rule = make_strategy("rule-based", _plant())
    bag = tmp_path / "swap.mcap"
    rid = "strategyswap"
    # SWAP_DELAY_MS per step keeps the 200-step run going while three service calls are made
    proc = start_emulate(["--cycle", str(work["cycle"]), "--setting", "hybrid-cold", "--policy", str(work["hc_theta"]),
                          "--clock", "lockstep", "--record", str(bag), "--set", f"ems.delay_ms={SWAP_DELAY_MS}"],
                         ros_domain_id, run_id=rid)
    try:
        watch = StatsWatcher(ros_node("strategy_swap_test"), rid)
        watch.wait_for(lambda m: m.steps >= 5, 90.0, proc)
        p = subprocess.run([sys.executable, "-m", "mhems_app.cli", "policy", "load", "--strategy", "rule-based",
                            "--run-id", rid, "--domain-id", str(ros_domain_id), "--timeout", "30"],
                           capture_output=True, text=True, timeout=60, env=child_env(ros_domain_id))
        assert p.returncode == 0, p.stderr
        assert p.stdout.startswith("rule-based (defaults)") and "takes effect at step" in p.stdout
        eff1 = int(p.stdout.rsplit("step", 1)[1].strip())
        bad = request_policy_load("", strategy="psychic", domain_id=ros_domain_id, run_id=rid, timeout_s=30.0)
        assert not bad.success and re.search(r"unknown strategy 'psychic'; known: dp-policy, .*rule-based", bad.message)
        watch.wait_for(lambda m: m.steps >= eff1 + 3, 90.0, proc)
        r = request_policy_load(work["hc_notheta"], strategy="dp-policy", domain_id=ros_domain_id, run_id=rid,
                                timeout_s=30.0)
        assert r.success, r.message
        eff2 = r.effective_step
        watch.executor.spin_once(timeout_sec=0.1)
        set_ems_delay(watch, rid, 0.0, proc)  # every call made: the rest of the run at full speed
    finally:
        code, s, log = finish(proc)
    assert code == 0, log
    assert s["policy_swaps"] == 2 and 5 <= eff1 < eff2 < 200
    plant = _plant()
    dec = {first.sha256: lookahead_decider(first, plant), last.sha256: lookahead_decider(last, plant)}
    rules_sha = file_sha256(RULES)
    states = {m.step: m for m in read_topic(bag, "/mhems/state")}
    refs = {m.step: m for m in read_topic(bag, "/mhems/reference")}
    for c in read_topic(bag, "/mhems/command"):
        x = states[c.step]
        if c.step < eff1 or c.step >= eff2:
            pol = first if c.step < eff1 else last
            assert c.policy_sha256 == pol.sha256, c.step
            assert (c.mode, c.sigma, True) == dec[pol.sha256](c.step, x.rotor_energy_j, x.mode_prev,
                                                                x.temp_powertrain_c)
        else:
            assert c.policy_sha256 == rules_sha, c.step
            ref = refs[c.step]
            want = rule.command(c.step, (x.rotor_energy_j, x.mode_prev, x.temp_powertrain_c), ref.speed_m_s,
                                ref.accel_m_s2)
            assert (c.mode, c.sigma) == want[:2], c.step
    events = [e for e in read_topic(bag, "/mhems/policy_events") if e.accepted]
    assert [(e.step, e.strategy) for e in events] == [(eff1, "rule-based"), (eff2, "dp-policy")]
    assert [(e["step"], e["strategy"], e["accepted"]) for e in s["policy_events"]].count(
        (eff1, "rule-based", True)) == 1

    def switched(k, x, v, a):
        if eff1 <= k < eff2:
            return rule.command(k, x, v, a)[:2]
        return dec[(first if k < eff1 else last).sha256](k, x[0], x[1], x[2])[:2]

    from mhems.cycles import load_cycle

    offline = _offline(load_cycle(work["cycle"]), switched)
    assert abs(s["fuel_g"] - offline) / offline < REL_TOL


def test_an_unknown_strategy_or_a_missing_policy_is_refused_before_any_node_starts(work, ros_domain_id):
    common = ["--cycle", str(work["cycle"]), "--setting", "hybrid-cold", "--clock", "lockstep", "--no-record"]
    # the three refusals at once: none of them starts a node
    procs = [start_emulate([*common, *args], ros_domain_id) for args in
             (["--strategy", "psychic"], [], ["--strategy", "rule-based", "--policy", str(work["hc_theta"])])]
    unknown, missing, extra = [finish(p, timeout_s=60) for p in procs]
    code, s, log = unknown
    assert code == 2 and s is None and re.search(r"unknown strategy 'psychic'; known: dp-policy, .*rule-based", log)
    code, s, log = missing
    assert code == 2 and "the dp-policy strategy needs a policy file" in log
    code, s, log = extra
    assert code == 2 and "rule-based takes no policy file" in log


# --- the causal EMS of mhems train in the loop ---------------------------------------------
@pytest.fixture(scope="module")
def causal_files(work, tmp_path_factory) -> dict:
    """An sdp and an ecms file trained (coarse) on the 200 s window of NEDC and the first
    200 s of JC08, to be run on the NEDC window: a cycle of the training set is enough to
    check the loop; docs/CAUSAL.md has the figures on unseen cycles. Cheap on purpose (the loop
    is checked, not the strategies' figures): the sdp discounts more (gamma 0.9, 23 iterations
    instead of ~600 at 0.995: 16 s of CPU to 1 s), the ecms is fitted on the DPs of the test
    grids, not the default ones, and tunes over 2 x 1 x 2 instead of 3 x 3 x 4 candidates."""
    from mhems_offline import load_dp_grids
    from mhems_offline.causal.train import train_ecms, train_sdp

    from emulation_helpers import TEST_GRID_STEPS

    d = tmp_path_factory.mktemp("causal")
    jc = write_cycle_window(d, "jc08", 200)
    cycles = [str(work["cycle"]), str(jc)]
    sdp, _ = train_sdp(cycles, "hybrid-cold", options={"energy_step_j": 10_000.0, "temp_step_k": 10.0,
                                                       "sigma_step": 0.25, "gamma": 0.9, "tol_g": 0.05})
    ecms, _ = train_ecms(cycles, "hybrid-cold", grids=load_dp_grids().with_steps(**TEST_GRID_STEPS),
                         options={"kp_grid": [0.0, 1.0], "scale_grid": [1.0], "reserve_quantile_grid": [1.0, 0.95]})
    return {"sdp": sdp.save(d / "sdp.npz"), "ecms": ecms.save(d / "ecms.npz")}


def test_causal_strategies_in_the_loop_equal_evaluate_and_swap_with_each_other(work, causal_files, ros_domain_id,
                                                                                ros_node, tmp_path):
    """sdp runs as evaluate does; a file of the wrong kind is refused with the reason, and the
    ecms file swaps in at the step the reply named."""
    from mhems.cycles import load_cycle
    from mhems.strategies import make_strategy
    from mhems_ros.launch.policy_client import request_policy_load

    sdp, ecms = (make_strategy(k, _plant(), policy=causal_files[k]) for k in ("sdp", "ecms"))
    bag = tmp_path / "causal.mcap"
    rid = "causalswap"
    proc = start_emulate(["--cycle", str(work["cycle"]), "--setting", "hybrid-cold", "--strategy", "sdp",
                          "--policy", str(causal_files["sdp"]), "--clock", "lockstep", "--record", str(bag),
                          "--set", f"ems.delay_ms={SWAP_DELAY_MS}"], ros_domain_id, run_id=rid)
    # and without a swap (below), started now beside it: its own run id, exact whatever the load
    plain = start_emulate(["--cycle", str(work["cycle"]), "--setting", "hybrid-cold", "--strategy", "sdp",
                           "--policy", str(causal_files["sdp"]), "--clock", "lockstep", "--no-record"], ros_domain_id)
    try:
        watch = StatsWatcher(ros_node("causal_swap_test"), rid)
        watch.wait_for(lambda m: m.steps >= 5, 90.0, proc)
        wrong = request_policy_load(causal_files["ecms"], strategy="sdp", domain_id=ros_domain_id, run_id=rid,
                                    timeout_s=30.0)
        assert not wrong.success and "ecms" in wrong.message and "sdp" in wrong.message, wrong.message
        r = request_policy_load(causal_files["ecms"], strategy="ecms", domain_id=ros_domain_id, run_id=rid,
                                timeout_s=30.0)
        assert r.success, r.message
        eff = r.effective_step
        set_ems_delay(watch, rid, 0.0, proc)  # every call made: the rest of the run at full speed
    finally:
        try:
            code, s, log = finish(proc)
        finally:
            plain_result = finish(plain)
    assert code == 0, log
    assert s["strategy"] == "sdp" and s["policy_swaps"] == 1 and 5 <= eff < 200
    assert s["ems_decision_ms_p99"] is not None and s["ems_decision_ms_p99"] < 50.0
    cmds = {c.step: c for c in read_topic(bag, "/mhems/command")}
    assert {c.policy_sha256 for k, c in cmds.items() if k < eff} == {sdp.sha256}
    assert {c.policy_sha256 for k, c in cmds.items() if k >= eff} == {ecms.sha256}

    def switched(k, x, v, a):
        return (ecms if k >= eff else sdp).command(k, x, v, a)[:2]

    offline = _offline(load_cycle(work["cycle"]), switched)
    assert abs(s["fuel_g"] - offline) / offline < REL_TOL
    # and without a swap, the loop equals `mhems evaluate`'s forward simulation
    code, s2, log = plain_result
    assert code == 0, log
    assert abs(s2["fuel_g"] - _offline(load_cycle(work["cycle"]), sdp.controller())) / s2["fuel_g"] < REL_TOL
