"""``mhems preview`` (mhems_offline.causal.preview): the mpc over perfect and noisy previews, on
short problems with known answers."""

from __future__ import annotations

import pytest

from mhems.errors import ParameterError
from mhems.params import DEFAULT_PLANT_FILE
from mhems_offline.causal.preview import evaluate_preview, plot_noise
from mhems_offline.causal.train import train_sdp


@pytest.fixture(scope="module")
def urban(nedc, tmp_path_factory):
    """NEDC's first two urban phases as a user cycle (its DP solves in seconds)."""
    c = nedc.window(0, 200)
    path = tmp_path_factory.mktemp("cyc") / "urban.csv"
    path.write_text("time_s,speed_kmh\n" + "".join(f"{int(t)},{v!r}\n" for t, v in zip(c.time_s, c.speed_kmh.tolist())))
    return str(path)


@pytest.fixture(scope="module")
def rule_free(nedc, tmp_path_factory, coarse_sdp_options):
    """(parameter files, SDP file) without the Fig. 7 rule (an overlay on params/plant.yaml).
    With the rule (30 kJ by default) this coarse SDP's cold car keeps its engine on over NEDC's
    first 200 .. 800 s and no preview changes a decision (measured: the same fuel at H = 0, 1,
    5 and 10 s), so there would be nothing to compare."""
    d = tmp_path_factory.mktemp("rule_free")
    (d / "overlay.yaml").write_text("modes:\n  flywheel_engage_min_j: 0.0\n")
    params = [str(DEFAULT_PLANT_FILE), str(d / "overlay.yaml")]
    sf, _ = train_sdp([nedc.window(0, 200), nedc.window(200, 400)], "hybrid-cold", params, options=coarse_sdp_options)
    return params, sf.save(d / "sdp.npz")


@pytest.mark.slow
def test_horizons_and_noise(rule_free, urban, tmp_path, monkeypatch):
    """H = 0 and H = 1 are the SDP; 5 s of perfect preview saves fuel; the noisy preview's
    RMSE grows with its sigma, at 0 it is the perfect preview's run; the plot is written."""
    monkeypatch.setenv("MHEMS_CACHE_DIR", str(tmp_path / "cache"))
    params, sdp = rule_free
    out = evaluate_preview(sdp, urban, "hybrid-cold", params, horizons_s=[0, 1, 5], noise_kmh=[0, 4],
                           noise_horizon_s=5)
    by = {r["horizon_s"]: r for r in out["rows"]}
    assert by[0.0]["fuel_g"] == by[1.0]["fuel_g"]
    assert by[5.0]["fuel_g"] < by[0.0]["fuel_g"] and by[5.0]["preview_fallbacks"] == 0
    n0, n4 = out["noise_rows"]
    assert n0["rmse_kmh_15s"] == 0.0 and n0["fuel_g"] == by[5.0]["fuel_g"]
    assert n4["rmse_kmh_15s"] > 1.0 and out["invalid_runs"] == 0
    png = plot_noise(tmp_path / "noise.png", out)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_bad_horizons_and_noise(sdp, urban, tmp_path, monkeypatch):
    monkeypatch.setenv("MHEMS_CACHE_DIR", str(tmp_path / "cache"))
    with pytest.raises(ParameterError, match="whole number"):
        evaluate_preview(sdp, urban, "hybrid-cold", horizons_s=[2.5])
    with pytest.raises(ParameterError, match="noise-kmh"):
        evaluate_preview(sdp, urban, "hybrid-cold", horizons_s=[0], noise_kmh=[-1])
