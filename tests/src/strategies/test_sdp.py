"""The sdp strategy (mhems.strategies.sdp): known answers on a synthetic file, causality, refusals."""

from __future__ import annotations

import numpy as np
import pytest

from mhems.errors import StrategyError, StrategyFileError
from mhems.model import step
from mhems.model.comfort import mode_of
from mhems.strategies import STRATEGIES, make_strategy

from causal_cases import CASES, CONTROLS


def brute_force(plant, reserve, e, pre, th, v, a):
    """Least stage cost over the control table with ``step``, stops the reserve refuses excluded."""
    best = np.inf
    for m, s in CONTROLS:
        if m == 1 and mode_of(pre) != 1 and not reserve.holds((e, pre, th), v, a):
            continue
        _x, g, bad, _s = step((e, pre, th), (m, s), (v, a), plant)
        if not bad and float(g) < best:
            best = float(g)
    return best


def test_registered(plant, flat_sdp):
    assert STRATEGIES["sdp"] == "mhems.strategies.sdp:make"
    s = make_strategy("sdp", plant, policy=flat_sdp)
    assert s.name == "sdp" and callable(s.controller())


@pytest.mark.parametrize("case", CASES)
def test_zero_cost_to_go_gives_the_least_stage_cost(plant, flat_sdp, case):
    s = make_strategy("sdp", plant, policy=flat_sdp)
    e, pre, th, v, a = case
    c = s.command(0, (e, pre, th), v, a)
    want = brute_force(plant, s.reserve, e, pre, th, v, a)
    _x, g, bad, _s = step((e, pre, th), (c.mode, c.sigma), (v, a), plant)
    assert c.feasible and not bad
    assert float(g) == pytest.approx(want, rel=0, abs=1e-12)


def test_causal_the_step_index_does_not_matter(plant, flat_sdp):
    s = make_strategy("sdp", plant, policy=flat_sdp)
    first = [s.command(0, c[:3], c[3], c[4]) for c in CASES]
    again = [s.command(10_000 + 7 * i, c[:3], c[3], c[4]) for i, c in enumerate(reversed(CASES))][::-1]
    assert first == again  # no k, no memory of earlier calls


def test_bins(plant, flat_sdp):
    s = make_strategy("sdp", plant, policy=flat_sdp)
    assert s.bin_of(0.0, 0.0) == 0 and s.bin_of(0.04, 0.5) == 0
    assert s.bin_of(10.0, -1.0) == 1 and s.bin_of(40.0, 3.0) == 1  # beyond the training: nearest occupied


def test_refusals(plant, flat_sdp, ecms_file, tmp_path):
    with pytest.raises(StrategyError, match="sdp needs a strategy file"):
        make_strategy("sdp", plant)
    with pytest.raises(StrategyError, match="unknown option 'horizon'"):
        make_strategy("sdp", plant, policy=flat_sdp, horizon=3)
    p = ecms_file.save(tmp_path / "e.npz")
    with pytest.raises(StrategyFileError, match="of kind 'ecms', expected 'sdp'"):
        make_strategy("sdp", plant, policy=p)
    with pytest.raises(StrategyFileError, match="conventional"):
        make_strategy("sdp", plant.with_powertrain("conventional"), policy=flat_sdp.save(tmp_path / "s.npz"))
