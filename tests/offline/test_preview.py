"""The SDP with a perfect preview (mhems_offline.preview): known answers on short problems."""

from __future__ import annotations

import pytest

from mhems.errors import ParameterError
from mhems.settings import get_setting
from mhems.simulate import simulate
from mhems.strategies import make_strategy
from mhems_offline.causal import train_sdp
from mhems_offline.preview import PreviewController, evaluate_preview

COARSE = {"energy_step_j": 10000.0, "temp_step_k": 20.0, "sigma_step": 0.5, "max_iter": 60, "gamma": 0.95}


@pytest.fixture(scope="module")
def sdp(nedc, tmp_path_factory):
    sf, _ = train_sdp([nedc.window(0, 200), nedc.window(200, 400)], "hybrid-cold", options=COARSE)
    return sf.save(tmp_path_factory.mktemp("preview") / "sdp.npz")


def _run(sdp, params, cycle, horizon):
    st = get_setting("hybrid-cold")
    plant = st.plant(params)
    strat = make_strategy("sdp", plant, policy=sdp)
    ctl = PreviewController(strat, cycle, st, plant, horizon)
    return simulate(cycle, plant, st.initial_state(plant), ctl), strat


def test_no_preview_is_the_sdp_command_for_command(sdp, params, nedc):
    cyc = nedc.window(40, 200)
    tr, strat = _run(sdp, params, cyc, 0)
    st = get_setting("hybrid-cold")
    plant = st.plant(params)
    ref = simulate(cyc, plant, st.initial_state(plant), lambda k, s, v, a: tuple(strat.command(k, s, v, a))[:2])
    assert (tr.mode == ref.mode).all() and (tr.sigma == ref.sigma).all() and tr.fuel_g == ref.fuel_g


def test_a_preview_of_the_lock_and_more_saves_fuel_and_stays_feasible(sdp, params, nedc):
    """On NEDC's first urban phases a preview of 5 s (longer than the 3 s engine-off lock)
    spends less fuel than the SDP without it, and has no infeasible step."""
    cyc = nedc.window(0, 200)
    base, _ = _run(sdp, params, cyc, 0)
    seen, _ = _run(sdp, params, cyc, 5)
    assert not seen.infeasible.any()
    assert seen.fuel_g < base.fuel_g


def test_bad_horizons(sdp, params, nedc, tmp_path, monkeypatch):
    monkeypatch.setenv("MHEMS_CACHE_DIR", str(tmp_path / "cache"))
    st = get_setting("hybrid-cold")
    plant = st.plant(params)
    with pytest.raises(ParameterError, match=">= 0 steps"):
        PreviewController(make_strategy("sdp", plant, policy=sdp), nedc, st, plant, -1)
    with pytest.raises(ParameterError, match="not a whole number"):
        evaluate_preview(sdp, "nedc", "hybrid-cold", horizons_s=[2.5])
