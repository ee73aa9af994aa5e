"""The EMS strategy seam: the registry, the rule-based strategy's parameters, dp-policy."""

from __future__ import annotations

import pytest

from mhems.cycles import load_cycle
from mhems.errors import ParameterError, StrategyError
from mhems.params import load_plant_params
from mhems.settings import get_setting
from mhems.simulate import simulate
from mhems.strategies import STRATEGIES, Command, make_strategy, strategy_names
from mhems.strategies.rule_based import DEFAULT_STRATEGIES_FILE, RuleBased, load_rule_based_params


@pytest.fixture(scope="module")
def plant():
    return get_setting("hybrid-cold").plant(load_plant_params())


def test_unknown_name_lists_the_known_ones(plant):
    assert strategy_names() == tuple(STRATEGIES) and {"dp-policy", "rule-based", "sdp", "ecms", "mpc"} <= set(STRATEGIES)
    with pytest.raises(StrategyError, match="unknown strategy 'mpd'; known: dp-policy, ecms, mpc, rule-based, sdp"):
        make_strategy("mpd", plant)


def test_mpc_needs_an_sdp_file(plant):
    with pytest.raises(StrategyError, match="mpc needs a strategy file|sdp needs a strategy file"):
        make_strategy("mpc", plant)


def test_rule_based_reads_its_thresholds_from_params(plant, tmp_path):
    rules = load_rule_based_params()
    assert rules.rotor_target_j == 90_000.0 and rules.sigma_charge == 0.3
    s = make_strategy("rule-based", plant)
    assert s.name == "rule-based" and s.rules == rules
    c = load_cycle("nedc").window(0, 300)
    x0 = get_setting("hybrid-cold").initial_state(plant)
    base = simulate(c, plant, x0, s.controller())
    assert simulate(c, plant, x0, RuleBased(plant)).fuel_g == base.fuel_g
    # other thresholds: another run
    text = DEFAULT_STRATEGIES_FILE.read_text().replace("sigma_charge: 0.3", "sigma_charge: 0.8")
    (tmp_path / "s.yaml").write_text(text)
    other = make_strategy("rule-based", plant, rules_file=tmp_path / "s.yaml")
    assert other.rules.sigma_charge == 0.8
    assert simulate(c, plant, x0, other.controller()).fuel_g != base.fuel_g
    cmd = other.command(0, x0, 0.0, 0.0)
    assert isinstance(cmd, Command) and cmd.feasible
    (tmp_path / "bad.yaml").write_text(text.replace("sigma_charge: 0.8", "sigma_charge: 1.8"))
    with pytest.raises(ParameterError, match=r"bad.yaml: rule-based.sigma_charge: must be <= 1.0"):
        make_strategy("rule-based", plant, rules_file=tmp_path / "bad.yaml")
    with pytest.raises(StrategyError, match="rule-based takes no policy file"):
        make_strategy("rule-based", plant, policy="x.npz")


def test_dp_policy_needs_a_policy_and_runs_its_lookahead(plant, tmp_path):
    from mhems_offline import DPProblem, load_dp_grids, solve

    with pytest.raises(StrategyError, match="dp-policy needs a policy file"):
        make_strategy("dp-policy", plant)
    c = load_cycle("nedc").window(0, 120)
    res = solve(DPProblem(c, get_setting("hybrid-cold"), load_plant_params(), load_dp_grids().with_steps(10000.0, 10.0, 0.25), True))
    path = res.policy.save(tmp_path / "p.npz")
    s = make_strategy("dp-policy", plant, policy=path)
    assert s.name == "dp-policy" and s.source == str(path)
    x0 = get_setting("hybrid-cold").initial_state(plant)
    tr = simulate(c, plant, x0, s.controller())
    assert tr.fuel_g == pytest.approx(res.fuel_g, rel=1e-12)
    near = make_strategy("dp-policy", plant, policy=path, lookup="nearest")
    assert near.command(0, x0, 0.0, 0.0)[:2] == res.policy.lookup(0, *x0)
    with pytest.raises(StrategyError, match="unknown lookup"):
        make_strategy("dp-policy", plant, policy=path, lookup="psychic")
