"""The ecms strategy (mhems.strategies.ecms): brute force over the control table with ``step``."""

from __future__ import annotations

import numpy as np
import pytest

from mhems.cycles import load_cycle
from mhems.errors import StrategyError
from mhems.model import step
from mhems.model.comfort import mode_of
from mhems.settings import get_setting
from mhems.simulate import simulate
from mhems.strategies import STRATEGIES, make_strategy

from causal_cases import CASES, CONTROLS


def brute_force(plant, reserve, e, pre, th, v, a, s_eq, theta_cost=None):
    best = np.inf
    for m, sg in CONTROLS:
        if m == 1 and mode_of(pre) != 1 and not reserve.holds((e, pre, th), v, a):
            continue
        (e1, _p, _t), g, bad, _s = step((e, pre, th), (m, sg), (v, a), plant)
        if bad:
            continue
        if theta_cost is not None:
            _x, gw, badw, _s = step((e, pre, theta_cost), (m, sg), (v, a), plant)
            g = g if badw else gw
        best = min(best, float(g) - s_eq * (float(e1) - e))
    return best


def test_registered(plant, ecms_file):
    assert STRATEGIES["ecms"] == "mhems.strategies.ecms:make"
    assert make_strategy("ecms", plant, policy=ecms_file).name == "ecms"


@pytest.mark.parametrize("case", CASES)
def test_lambda_zero_is_the_least_fuel_feasible_control(plant, ecms_file, case):
    s = make_strategy("ecms", plant, policy=ecms_file, lambda_g_per_j=0.0, reserve_power_w=0.0)
    e, pre, th, v, a = case
    c = s.command(0, (e, pre, th), v, a)
    (_x, g, bad, _s) = step((e, pre, th), (c.mode, c.sigma), (v, a), plant)
    assert c.feasible and not bad
    assert float(g) == pytest.approx(brute_force(plant, s.reserve, e, pre, th, v, a, 0.0), abs=1e-12)


@pytest.mark.parametrize("case", CASES)
def test_equivalent_cost_with_feedback(plant, ecms_file, case):
    s = make_strategy("ecms", plant, policy=ecms_file)
    e, pre, th, v, a = case
    s_eq = s.equivalence(e, th)
    c = s.command(0, (e, pre, th), v, a)
    (e1, _p, _t), g, bad, _s = step((e, pre, th), (c.mode, c.sigma), (v, a), plant)
    assert not bad
    got = float(g) - s_eq * (float(e1) - e)
    assert got == pytest.approx(brute_force(plant, s.reserve, e, pre, th, v, a, s_eq), abs=1e-12)


def test_feedback_and_bands(plant, ecms_file):
    s = make_strategy("ecms", plant, policy=ecms_file)
    # the band of theta, then the feedback: a fuller rotor is worth less (kp 1, target 60 kJ)
    assert s.equivalence(60_000.0, 20.0) == pytest.approx(9e-5)
    assert s.equivalence(60_000.0, 80.0) == pytest.approx(7e-5)
    assert s.equivalence(0.0, 80.0) == pytest.approx(7e-5 * 1.4)
    assert s.equivalence(150_000.0, 80.0) == pytest.approx(7e-5 * 0.4)


def test_no_theta_uses_the_warm_cost(plant, ecms_file):
    from mhems.strategy_file import StrategyFile

    md = dict(ecms_file.metadata, with_theta=False)
    arrays = dict(ecms_file.arrays, band_edges_c=np.array([]), band_lambda_g_per_j=np.array([7e-5]))
    s = make_strategy("ecms", plant, policy=StrategyFile(md, arrays))
    for e, pre, th, v, a in CASES:
        c = s.command(0, (e, pre, th), v, a)
        (e1, _p, _t), _g, bad, _s = step((e, pre, th), (c.mode, c.sigma), (v, a), plant)
        _x, gw, badw, _s = step((e, pre, 80.0), (c.mode, c.sigma), (v, a), plant)
        got = float(gw if not badw else _g) - s.equivalence(e, th) * (float(e1) - e)
        assert not bad
        assert got == pytest.approx(brute_force(plant, s.reserve, e, pre, th, v, a, s.equivalence(e, th), 80.0),
                                    abs=1e-12)


def test_causal_and_feasible_on_a_cycle(plant, ecms_file):
    s = make_strategy("ecms", plant, policy=ecms_file)
    first = [s.command(0, c[:3], c[3], c[4]) for c in CASES]
    assert first == [s.command(999 + i, c[:3], c[3], c[4]) for i, c in enumerate(CASES)]
    cyc = load_cycle("nedc").window(0, 200)
    tr = simulate(cyc, plant, get_setting("hybrid-cold").initial_state(plant), s.controller())
    assert not tr.infeasible.any()
    # the controller never sees k: shifting the step index changes nothing
    shifted = simulate(cyc, plant, get_setting("hybrid-cold").initial_state(plant),
                       lambda k, x, v, a: s.controller()(k + 5000, x, v, a))
    assert shifted.fuel_g == tr.fuel_g


def test_options(plant, ecms_file):
    with pytest.raises(StrategyError, match="unknown option 'gain'"):
        make_strategy("ecms", plant, policy=ecms_file, gain=1)
    with pytest.raises(StrategyError, match="ecms needs a strategy file"):
        make_strategy("ecms", plant)
