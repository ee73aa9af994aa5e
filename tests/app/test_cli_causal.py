"""``mhems train``, ``mhems evaluate`` and ``mhems causal``: exit codes, one-line errors, JSON keys."""

from __future__ import annotations

import json

import pytest

from mhems.cycles import load_cycle
from mhems_app.cli import main

SDP = ["--set", "energy_step_j=10000", "--set", "temp_step_k=20", "--set", "sigma_step=0.5", "--set", "max_iter=40"]


def _csv(path, cycle):
    lines = ["time_s,speed_kmh"] + [f"{int(t)},{v!r}" for t, v in zip(cycle.time_s, cycle.speed_kmh.tolist())]
    path.write_text("\n".join(lines) + "\n")
    return str(path)


@pytest.fixture
def short(tmp_path, monkeypatch):
    """Three short user cycles (NEDC windows) and a private cache."""
    monkeypatch.setenv("MHEMS_CACHE_DIR", str(tmp_path / "cache"))
    n = load_cycle("nedc")
    return [_csv(tmp_path / f"c{i}.csv", n.window(a, b)) for i, (a, b) in enumerate([(40, 120), (150, 230),
                                                                                    (400, 500)])]


@pytest.fixture
def sdp_file(short, tmp_path, capsys):
    out = tmp_path / "sdp.npz"
    assert main(["train", "--strategy", "sdp", "--cycles", f"{short[0]},{short[1]}", "--setting", "hybrid-cold",
                 *SDP, "--out", str(out), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    for key in ("strategy", "training_cycles", "solve_s", "bins", "states", "states_per_bin", "iterations",
                "converged", "strategy_file", "strategy_sha256"):
        assert key in d, key
    assert d["strategy"] == "sdp" and d["training_cycles"] == ["c0", "c1"] and d["iterations"] <= 40
    return out


def test_train_and_evaluate(sdp_file, short, capsys):
    rc = main(["evaluate", "--strategy-file", str(sdp_file), "--cycle", short[2], "--setting", "hybrid-cold",
               "--json"])
    cap = capsys.readouterr()
    d = json.loads(cap.out)
    for key in ("fuel_g", "dp_fuel_g", "gap_pct", "infeasible_steps", "warmup_s", "engine_starts",
                "decision_us_median", "decision_us_p99", "training_cycles", "with_theta"):
        assert key in d, key
    assert d["strategy"] == "sdp" and d["cycle"] == "c2"
    assert d["gap_pct"] == pytest.approx(100 * (d["fuel_g"] / d["dp_fuel_g"] - 1), abs=1e-2)
    # overridden steps leave the fuel valid (exit 0); only a trace miss beyond the tolerance fails
    assert d["infeasible_steps"] == sum(d["overrides"].values()) and set(d["overrides"]) == {
        "sigma", "engine", "starter", "trace_miss"}
    assert rc == (0 if d["fuel_valid"] else 1) == 0 and d["trace_miss"]["seconds"] == 0.0


@pytest.mark.slow
def test_evaluate_rule_based_and_noise(short, capsys):
    rc = main(["evaluate", "--strategy", "rule-based", "--cycle", short[2], "--setting", "hybrid-cold", "--json",
               "--speed-noise", "0.5", "--seed", "2"])
    d = json.loads(capsys.readouterr().out)
    assert rc == (0 if d["fuel_valid"] and d["without_noise"]["fuel_valid"] else 1)
    assert set(d["without_noise"]) >= {"overrides", "trace_miss", "fuel_valid"}
    assert d["strategy"] == "rule-based" and d["speed_noise_m_s"] == 0.5 and d["seed"] == 2
    assert d["cycle"].endswith("~noise0.5s2") and set(d["without_noise"]) >= {"fuel_g", "dp_fuel_g", "gap_pct"}
    assert d["fuel_g"] != d["without_noise"]["fuel_g"] and d["dp_fuel_g"] != d["without_noise"]["dp_fuel_g"]


def test_train_ecms_text(short, tmp_path, capsys):
    out = tmp_path / "ecms.npz"
    assert main(["train", "--strategy", "ecms", "--cycles", short[0], "--setting", "hybrid-warm", "--no-theta",
                 "--set", "kp_grid=[1.0]", "--set", "scale_grid=[1.0]", "--set", "reserve_quantile_grid=[1.0]",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.startswith("ecms (no theta) on c0: s = [") and str(out) in text


@pytest.mark.parametrize("argv,match", [
    (["train", "--strategy", "sdp", "--cycles", "nope", "--setting", "hybrid-cold", "--out", "x.npz"],
     "unknown cycle 'nope'"),
    (["train", "--strategy", "sdp", "--cycles", "nedc", "--setting", "conventional-cold", "--out", "x.npz"],
     "is conventional"),
    (["train", "--strategy", "sdp", "--cycles", "nedc", "--setting", "hybrid-cold", "--set", "gama=1",
      "--out", "x.npz"], "unknown option 'gama'"),
    (["train", "--strategy", "ecms", "--cycles", "nedc", "--setting", "hybrid-cold", "--set", "accel_margin_m_s2=-0.1",
      "--out", "x.npz"], "accel_margin_m_s2 must be a number in [0, 10)"),
    (["evaluate", "--cycle", "nedc", "--setting", "hybrid-cold"], "--strategy-file FILE is required"),
    (["evaluate", "--strategy-file", "missing.npz", "--cycle", "nedc", "--setting", "hybrid-cold"],
     "missing.npz: no such strategy file"),
    (["evaluate", "--strategy", "rule-based", "--cycle", "nedc", "--setting", "hybrid-cold", "--speed-noise", "-1"],
     "--speed-noise"),
    (["causal", "--out", "d", "--cycles", "nedc"], "at least two cycles"),
])
def test_bad_input_exits_2_with_one_line(argv, match, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("mhems: error: ") and match in err and err.count("\n") == 1


def test_evaluate_refuses_a_damaged_or_other_file(sdp_file, tmp_path, capsys):
    cut = tmp_path / "cut.npz"
    cut.write_bytes(sdp_file.read_bytes()[:300])
    assert main(["evaluate", "--strategy-file", str(cut), "--cycle", "nedc", "--setting", "hybrid-cold"]) == 2
    assert f"{cut}: truncated or corrupt" in capsys.readouterr().err
    assert main(["evaluate", "--strategy", "ecms", "--strategy-file", str(sdp_file), "--cycle", "nedc", "--setting",
                 "hybrid-cold"]) == 2
    assert "of kind 'sdp', expected 'ecms'" in capsys.readouterr().err


_SMALL = ["--settings", "hybrid-cold", "--set-sdp", "energy_step_j=10000", "--set-sdp", "temp_step_k=20",
          "--set-sdp", "sigma_step=0.5", "--set-sdp", "max_iter=20", "--set-ecms", "kp_grid=[1.0]",
          "--set-ecms", "scale_grid=[1.0]", "--set-ecms", "reserve_quantile_grid=[1.0]", "--json"]


@pytest.mark.slow
def test_causal_table(short, tmp_path, capsys):
    """The leave-one-out folds of two cycles, then the third cycle unseen (trained on both)."""
    out = tmp_path / "causal"
    rc = main(["causal", "--out", str(out), "--cycles", f"{short[0]},{short[1]}", "--unseen", short[2], *_SMALL])
    d = json.loads(capsys.readouterr().out)
    assert rc == (1 if d["invalid_runs"] else 0) == 0  # overrides alone leave every figure valid
    assert all(r["overrides"] == sum((r["overrides_by_kind"] or {}).values()) for r in d["rows"])
    assert d["override_runs"] == sum(1 for r in d["rows"] if r["overrides"])
    for f in ("causal.md", "causal.csv", "causal.json", "causal_gaps.png"):
        assert (out / f).stat().st_size > 0, f
    strategies = {r["strategy"] for r in d["rows"]}
    assert strategies == {"dp", "rule-based", "sdp", "sdp-notheta", "ecms", "ecms-notheta", "mpc-perfect",
                          "mpc-route", "mpc-markov"}
    assert len(d["rows"]) == 3 * 9 and d["cycles"] == ["c0", "c1"] and d["unseen"] == ["c2"]
    mpc = [r for r in d["rows"] if r["strategy"].startswith("mpc-")]
    assert all(r["preview_fallbacks"] == 0 and set(r["preview_rmse_kmh"]) == {"1", "5", "10", "15", "20"}
               for r in mpc)
    assert all(r["preview_rmse_kmh"]["5"] == 0.0 for r in mpc if r["strategy"] == "mpc-perfect")
    for r in d["rows"]:
        if r["strategy"] not in ("dp", "rule-based"):
            want = ["c0", "c1"] if r["group"] == "unseen" else [c for c in ("c0", "c1") if c != r["cycle"]]
            assert r["training_cycles"] == want, r
    assert {r["cycle"] for r in d["rows"] if r["group"] == "unseen"} == {"c2"}
    md = (out / "causal.md").read_text()
    assert "## hybrid-cold\n" in md and "# Cycles outside every training set" in md
    assert "| overrides | warm-up DP / sdp / ecms [s] |" in md and "| mpc-route |" in md.split("\n## ")[1]
    assert "## The route previews of the mpc columns" in md
    loo, unseen = md.split("# Cycles outside every training set")
    assert "| c0 | " in loo and "| c2 | " in unseen and "| - |" not in md.split("## Decision time")[0]
    assert "group,cycle,setting" in (out / "causal.csv").read_text()
    # a rerun takes every training from the cache
    main(["causal", "--out", str(out), "--cycles", f"{short[0]},{short[1]}", "--unseen", "none", *_SMALL, "--no-plots"])
    d = json.loads(capsys.readouterr().out)
    assert all(t["cached"] for t in d["trainings"]) and d["unseen"] == [] and len(d["rows"]) == 2 * 9
    assert "# Cycles outside every training set" not in (out / "causal.md").read_text()


def test_causal_refuses_an_unseen_cycle_that_is_trained_on(short, tmp_path, capsys):
    assert main(["causal", "--out", str(tmp_path / "c"), "--cycles", f"{short[0]},{short[1]}",
                 "--unseen", short[1], *_SMALL]) == 2
    assert "--unseen: c1 is also a training cycle" in capsys.readouterr().err


def test_preview(sdp_file, short, capsys):
    rc = main(["preview", "--strategy-file", str(sdp_file), "--cycle", short[2], "--setting", "hybrid-cold",
               "--horizons", "0,4", "--json"])
    cap = capsys.readouterr()
    d = json.loads(cap.out)
    assert [r["horizon_s"] for r in d["rows"]] == [0.0, 4.0] and d["dp_fuel_g"] > 0
    for r in d["rows"]:
        assert r["gap_pct"] == pytest.approx(100 * (r["fuel_g"] / d["dp_fuel_g"] - 1), abs=1e-2)
    assert rc == (1 if d["invalid_runs"] else 0)
    assert main(["preview", "--strategy-file", str(sdp_file), "--cycle", short[2], "--setting", "hybrid-cold",
                 "--horizons", "3,x"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mhems: error: argument --horizons: 'x' is not a number") and err.count("\n") == 1


@pytest.mark.parametrize("preview", ["perfect", "route", "markov", "noisy"])
def test_evaluate_mpc_with_each_preview(sdp_file, short, capsys, preview):
    """``evaluate --strategy mpc`` runs the sdp file over a preview: the gap, the overrides,
    the preview's forecast error per look-ahead and no fallback; perfect's error is 0."""
    rc = main(["evaluate", "--strategy", "mpc", "--strategy-file", str(sdp_file), "--preview", preview,
               "--horizon", "5", "--cycle", short[2], "--setting", "hybrid-cold", "--json"])
    d = json.loads(capsys.readouterr().out)
    assert rc == 0 and d["strategy"] == "mpc" and d["preview"] == preview and d["horizon_s"] == 5.0
    assert d["preview_fallbacks"] == 0 and "gap_pct" in d and "overrides" in d
    assert set(d["preview_rmse_kmh"]) == {"1", "5", "10", "15", "20"}
    if preview == "perfect":
        assert all(v == 0.0 for v in d["preview_rmse_kmh"].values() if v is not None)
    else:
        assert d["preview_rmse_kmh"]["5"] > 0.0


def test_evaluate_mpc_needs_a_preview_and_a_whole_horizon(sdp_file, short, capsys):
    assert main(["evaluate", "--strategy", "mpc", "--strategy-file", str(sdp_file), "--cycle", short[2],
                 "--setting", "hybrid-cold"]) == 2
    assert "needs a route preview" in capsys.readouterr().err
    assert main(["evaluate", "--strategy", "mpc", "--strategy-file", str(sdp_file), "--preview", "perfect",
                 "--horizon", "2.5", "--cycle", short[2], "--setting", "hybrid-cold"]) == 2
    assert "whole number" in capsys.readouterr().err
