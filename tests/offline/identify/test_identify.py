"""``mhems identify``: coefficient fits to rig data (paper Sec. II.D) with known answers.

Synthetic rig data from a known parameter set must give that set back: within each fit's
95 % interval and within 2 % (the synthetic defaults are sized so that 2 % is about three
standard errors at 1 % noise), for Table I and for another set. The overlay a fit writes
must be what every command then simulates with; bad CSVs are refused naming file and line.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from mhems.baseline import baseline
from mhems_app.cli import main as mhems_main
from mhems.cycles import load_cycle
from mhems.params import DEFAULT_PLANT_FILE, load_plant_params
from mhems_offline.identify import fit as id_fit
from mhems_offline.identify import overlay as id_overlay
from mhems_offline.identify import rig as id_rig
from mhems_offline.identify import synth as id_synth
from mhems_offline.errors import IdentificationError, MhemsError
from mhems_offline.cli.identify import main

TABLE_I = {"fuel_coeff1_per_kk": 3.4, "fuel_coeff2_per_kk": 16.0, "cvt_coeff1_per_kk": 4.2,
           "cvt_coeff2_per_kk": 7.5, "heating_coefficient": 0.62}
OTHER = {"fuel_coeff1_per_kk": 5.0, "fuel_coeff2_per_kk": 12.0, "cvt_coeff1_per_kk": 3.0,
         "cvt_coeff2_per_kk": 10.0, "heating_coefficient": 0.5}
PLANT = str(DEFAULT_PLANT_FILE)


def _run(capsys, argv: list[str]) -> dict:
    assert main(argv) == 0, capsys.readouterr().err
    return json.loads(capsys.readouterr().out)


def _assert_recovered(fit: dict, truth: dict[str, float], rel: float = 0.02) -> None:
    for key, value in fit["coefficients"].items():
        lo, hi = fit["ci95"][key]
        assert lo <= truth[key] <= hi, (key, value, lo, hi)
        assert value == pytest.approx(truth[key], rel=rel), key


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """Table I rig data, 1 % noise, seed 1 (the defaults of ``identify synth``)."""
    out = tmp_path_factory.mktemp("rig")
    assert main(["synth", "--out", str(out), "--noise", "0.01", "--seed", "1"]) == 0
    return out


@pytest.fixture(scope="module")
def other_rig(tmp_path_factory):
    """Rig data of another parameter set (c_h = 0.5, ...), given to synth as an overlay."""
    out = tmp_path_factory.mktemp("other")
    truth = out / "truth.yaml"
    truth.write_text(yaml.safe_dump({"thermal": OTHER}))
    assert main(["synth", "--out", str(out), "--noise", "0.01", "--seed", "2",
                 "--params", PLANT, "--params", str(truth)]) == 0
    return out


# --- known answers --------------------------------------------------------------------------
@pytest.mark.parametrize("what", ["engine", "transmission"])
def test_table_one_multipliers_recovered(rig, capsys, tmp_path, what):
    png = tmp_path / f"{what}.png"
    fit = _run(capsys, [what, "--data", str(rig / f"{what}.csv"), "--json", "--plot", str(png)])
    _assert_recovered(fit, TABLE_I)
    assert fit["rms_residual"] == pytest.approx(0.01, rel=0.1)  # the relative noise itself
    assert fit["points_used"] == (2500 if what == "engine" else 4 * 6000)
    assert fit["points_dropped"] == fit["dropped_because"]["above_temp_operating"] == (125 if what == "engine" else 0)
    assert fit["data_sha256"] == hashlib.sha256((rig / f"{what}.csv").read_bytes()).hexdigest()
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert fit["fit_s"] < 5.0


def test_table_one_heating_coefficient_recovered(rig, capsys, tmp_path):
    fit = _run(capsys, ["thermal", "--data", str(rig / "thermal.csv"), "--cycle", "nedc",
                        "--powertrain", "conventional", "--json", "--plot", str(tmp_path / "fig4.png")])
    _assert_recovered(fit, TABLE_I)
    assert fit["rms_residual"] == pytest.approx(0.01 * 60.0, rel=0.1)  # 1 % of 20..80 C, in K
    assert fit["warmup_s_fitted"] == 913.0  # docs/MODEL.md's known answer
    assert fit["points_used"] == fit["warmup_s_measured"]  # 1 Hz from t = 0, up to the first >= theta_op
    assert fit["dropped_because"]["at_or_after_temp_operating"] == 1181 - fit["points_used"]
    assert fit["fit_s"] < 10.0


def test_another_parameter_set_comes_back_through_the_overlay_workflow(other_rig, capsys):
    """Engine and CVT fits first; their overlays feed the thermal fit (the documented workflow)."""
    d = other_rig
    e = _run(capsys, ["engine", "--data", str(d / "engine.csv"), "--json", "--out", str(d / "e.yaml")])
    t = _run(capsys, ["transmission", "--data", str(d / "transmission.csv"), "--json", "--out", str(d / "t.yaml")])
    h = _run(capsys, ["thermal", "--data", str(d / "thermal.csv"), "--cycle", "nedc", "--powertrain",
                      "conventional", "--params", PLANT, "--params", str(d / "e.yaml"), "--params",
                      str(d / "t.yaml"), "--json"])
    for fit in (e, t, h):
        _assert_recovered(fit, OTHER)
    assert h["params_values"] == {"heating_coefficient": 0.62}  # the start: Table I, not the truth


@pytest.mark.slow
def test_hybrid_trace_gives_c_h_within_two_percent(tmp_path):
    """The hybrid's rule-based controller switches on thresholds, so its simulated trace jumps
    with c_h; the estimate is still within 2 % (its interval does not cover those jumps)."""
    truth = load_plant_params(overrides={"thermal.heating_coefficient": 0.5})
    files = id_synth.synthesize(tmp_path, truth, seed=3, powertrain="hybrid", engine_points=10,
                                transmission_points_per_speed=10)
    fit = id_fit.fit_thermal(id_rig.read_rig_csv(files["thermal"], "thermal"), load_plant_params(),
                               load_cycle("nedc"), "hybrid")
    assert fit.coefficients["heating_coefficient"] == pytest.approx(0.5, rel=0.02)
    assert fit.extra["infeasible_steps"] == 0


def test_ci95_covers_the_truth_95_percent_of_the_time(params):
    """400 small engine data sets (25 points, 1 % noise): the interval is calibrated."""
    temp = np.linspace(20.0, 80.0, 25)
    mu = id_fit.multiplier_values(temp, params, "engine")
    rng = np.random.default_rng(0)
    hits = np.zeros(2)
    n = 400
    for _ in range(n):
        y = mu * (1.0 + 0.01 * rng.standard_normal(temp.size))
        data = id_rig.RigData("engine", Path("sim.csv"), "", {"temp_c": temp, "mu_e": y},
                                np.arange(temp.size) + 2)
        fit = id_fit.fit_engine(data, params)
        hits += [fit.ci95[k][0] <= TABLE_I[k] <= fit.ci95[k][1] for k in id_rig.KEYS["engine"]]
    # binomial(400, 0.95): sd 1.1 %; measured 0.95 / 0.95 with relative residuals
    assert np.all((hits / n > 0.92) & (hits / n < 0.98)), hits / n


def test_operating_temperature_option_and_its_overlay(tmp_path, capsys):
    truth = load_plant_params(overrides={"thermal.temp_operating_c": 90.0})
    files = id_synth.synthesize(tmp_path, truth, seed=4, engine_points=2500, transmission_points_per_speed=10)
    fit = _run(capsys, ["engine", "--data", str(files["engine"]), "--temp-operating-c", "90", "--json",
                        "--out", str(tmp_path / "o.yaml")])
    _assert_recovered(fit, TABLE_I)
    assert fit["temp_operating_c"] == 90.0
    doc = yaml.safe_load((tmp_path / "o.yaml").read_text())
    assert doc["thermal"]["temp_operating_c"] == 90.0  # the coefficients mean nothing without it


# --- the overlay round trip -----------------------------------------------------------------
def test_overlay_round_trip_into_simulate(tmp_path, capsys):
    """identify --out, then simulate --params plant.yaml --params overlay.yaml uses the fit."""
    truth = tmp_path / "truth.yaml"
    truth.write_text(yaml.safe_dump({"thermal": {"fuel_coeff1_per_kk": 6.8}}))  # twice Table I
    assert main(["synth", "--out", str(tmp_path), "--seed", "5", "--params", PLANT, "--params", str(truth),
                 "--transmission-points", "10"]) == 0
    assert "engine.csv" in capsys.readouterr().out
    ov = tmp_path / "overlay.yaml"
    fit = _run(capsys, ["engine", "--data", str(tmp_path / "engine.csv"), "--json", "--out", str(ov)])
    assert fit["overlay_file"] == str(ov)
    doc = yaml.safe_load(ov.read_text())
    assert set(doc) == {"thermal", "provenance"}
    assert doc["thermal"] == fit["coefficients"]  # only the fitted keys, at full precision
    prov = doc["provenance"]
    assert prov["data_sha256"] == hashlib.sha256((tmp_path / "engine.csv").read_bytes()).hexdigest()
    assert prov["tool"] == "mhems identify engine" and prov["fit"]["points_used"] == 2500
    assert prov["created_utc"].endswith("Z")

    plain = baseline("nedc", "conventional", "cold", [PLANT])
    assert mhems_main(["simulate", "--cycle", "nedc", "--powertrain", "conventional", "--start", "cold",
                       "--params", PLANT, "--params", str(ov), "--json"]) == 0
    fitted = json.loads(capsys.readouterr().out)
    overrides = {f"thermal.{k}": v for k, v in fit["coefficients"].items()}
    assert fitted["params_sha256"] == load_plant_params(overrides=overrides).sha256  # the fit, nothing else
    # the fuel of the truth that made the data (the fit is within its noise of it), well above
    # Table I's: the excess fuel while cold grows ~1.5x (not 2x: the engine also warms sooner)
    assert fitted["fuel_g"] == pytest.approx(baseline("nedc", "conventional", "cold", [PLANT, str(truth)])["fuel_g"],
                                             rel=1e-3)
    warm = baseline("nedc", "conventional", "warm", [PLANT])["fuel_g"]
    assert 1.4 < (fitted["fuel_g"] - warm) / (plain["fuel_g"] - warm) < 1.7


def test_overlay_is_checked_before_it_replaces_the_file(tmp_path, params):
    temp = np.linspace(20.0, 80.0, 30)
    data = id_rig.RigData("engine", tmp_path / "e.csv", "0" * 64,
                            {"temp_c": temp, "mu_e": id_fit.multiplier_values(temp, params, "engine")},
                            np.arange(30) + 2)
    fit = id_fit.fit_engine(data, params)
    bad = tmp_path / "bad.yaml"
    bad.write_text("thermal: {heating_coefficient: 2.0}\n")  # c_h <= 1: the merge fails to validate
    out = tmp_path / "ov.yaml"
    out.write_text("old\n")
    with pytest.raises(MhemsError, match="heating_coefficient: must be <= 1"):
        id_overlay.write_overlay(out, fit, tool="test", params_files=[PLANT, str(bad)])
    assert out.read_text() == "old\n" and sorted(p.name for p in tmp_path.iterdir()) == ["bad.yaml", "ov.yaml"]


def test_solve_accepts_the_overlay(tmp_path, capsys):
    """`mhems solve --params plant.yaml --params overlay.yaml` (repeated --params)."""
    from mhems_offline.cli.dp import solve_main

    nedc = load_cycle("nedc").window(40, 100)
    cyc = tmp_path / "short.csv"
    cyc.write_text("time_s,speed_kmh\n" + "".join(f"{int(t)},{v}\n" for t, v in zip(nedc.time_s, nedc.speed_kmh)))
    ov = tmp_path / "ov.yaml"
    ov.write_text("thermal: {heating_coefficient: 0.3}\n")
    runs = []
    for extra in ([], ["--params", PLANT, "--params", str(ov)]):
        assert solve_main(["--cycle", str(cyc), "--setting", "conventional-cold", "--grid", "10000,10,0.5",
                           "--out", str(tmp_path / "p.npz"), "--json", *extra]) == 0
        runs.append(json.loads(capsys.readouterr().out))
    assert runs[1]["fuel_g"] < runs[0]["fuel_g"]  # a lighter heat capacity warms up sooner


# --- bad data ---------------------------------------------------------------------------------
@pytest.mark.parametrize("kind,text,match", [
    ("engine", "temp_c,mu\n20,1.5\n", r"e\.csv:1: header must be 'temp_c,mu_e\[,speed_rpm\]\[,torque_nm\]'.*"
                                      r"unknown column 'mu'"),
    ("engine", "# rig 7\n\ntemp_c\n20\n", r"e\.csv:3: .*missing column 'mu_e'"),
    ("engine", "temp_c,mu_e,temp_c\n", r"e\.csv:1: .*duplicate column 'temp_c'"),
    ("engine", "temp_c,mu_e\n20,1.5\n30,1.4,7\n", r"e\.csv:3: expected 2 fields \(temp_c,mu_e\), got 3"),
    ("engine", "temp_c,mu_e\n20,1.5\n30,abc\n", r"e\.csv:3: mu_e: not a number: 'abc'"),
    ("engine", "temp_c,mu_e\n20,1.5\n30,-1\n", r"e\.csv:3: mu_e: a multiplier must be > 0"),
    ("transmission", "temp_c,mu_t,speed_kmh\n", r"e\.csv: no data rows"),
    ("thermal", "", r"e\.csv:1: empty file"),
    ("thermal", "time_s,temp_c\n0,20\n1,20.1\n1,20.2\n", r"e\.csv:4: time_s must be strictly increasing"),
])
def test_bad_csv_names_file_and_line(tmp_path, capsys, kind, text, match):
    p = tmp_path / "e.csv"
    p.write_text(text)
    with pytest.raises(IdentificationError, match=match):
        id_rig.read_rig_csv(p, kind)
    argv = [kind, "--data", str(p)] + (["--cycle", "nedc", "--powertrain", "conventional"] if kind == "thermal" else [])
    assert mhems_main(["identify", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mhems: error: ") and err.count("\n") == 1 and str(p) in err


def _csv(tmp_path, header: str, rows) -> str:
    p = tmp_path / "d.csv"
    p.write_text(header + "\n" + "".join(",".join(f"{v:g}" for v in r) + "\n" for r in rows))
    return str(p)


@pytest.mark.parametrize("rows,match", [
    ([(85.0, 1.0), (90.0, 1.0), (95.0, 1.0)], "no point below the operating temperature 80 C"),
    ([(20.0, 1.5), (30.0, 1.4), (math.nan, 1.0), (90.0, 1.0)], "too few points: 2 usable, need at least 4"),
    ([(40.0, 1.2)] * 10, "not identifiable"),                       # one temperature: c1, c2 collinear
    ([(t, 1.0) for t in range(20, 80, 5)], "not identifiable"),     # no excess at all: c_e1 -> 0
])
def test_unusable_engine_data_is_a_clear_error(tmp_path, capsys, rows, match):
    path = _csv(tmp_path, "temp_c,mu_e", rows)
    assert main(["engine", "--data", path]) == 2
    err = capsys.readouterr().err
    assert match in err and path in err


def test_thermal_trace_that_never_heats_is_refused(tmp_path, capsys):
    path = _csv(tmp_path, "time_s,temp_c", [(t, 20.0) for t in range(0, 600, 10)])
    assert main(["thermal", "--data", path, "--cycle", "nedc", "--powertrain", "conventional"]) == 2
    assert "heating_coefficient (c_h) ends on its bound 1" in capsys.readouterr().err


def test_thermal_drops_and_reports(tmp_path, params):
    """Non-finite rows, times beyond the cycle and everything from the first >= theta_op."""
    tr = id_fit.warmup_trace(load_cycle("nedc"), params, "conventional")
    rows = [(t, tr.temp_powertrain_c[t]) for t in range(0, 1181, 5)] + [(1190.0, 80.0), (1200.0, 80.0)]
    rows[3] = (15.0, math.nan)
    fit = id_fit.fit_thermal(id_rig.read_rig_csv(_csv(tmp_path, "time_s,temp_c", rows), "thermal"), params,
                               load_cycle("nedc"), "conventional")
    assert fit.dropped_because == {"non_finite": 1, "outside_cycle": 2,
                                   "at_or_after_temp_operating": len(range(915, 1181, 5))}
    assert fit.coefficients["heating_coefficient"] == pytest.approx(0.62, rel=1e-3)  # noise-free


def test_synth_refuses_negative_noise(tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path), "--noise", "-0.1"]) == 2
    assert "argument --noise: -0.1 is below the lower limit 0 (allowed 0 .. 1)" in capsys.readouterr().err


def test_synth_refuses_a_row_count_beyond_its_bound_before_any_work(tmp_path, capsys):
    """Regression (issue 26, item 2): --engine-points 1000000000 grew to 16 GB in 75 s."""
    import time

    t0 = time.monotonic()
    for flag in ("--engine-points", "--transmission-points"):
        assert main(["synth", "--out", str(tmp_path / "o"), flag, "1000000000"]) == 2
        assert (f"argument {flag}: 1000000000 is above the limit 1000000 "
                "(mhems_offline.identify.synth.MAX_SYNTH_POINTS)") in capsys.readouterr().err
    out = tmp_path / "o"
    assert time.monotonic() - t0 < 10 and not (out.exists() and any(out.iterdir()))  # nothing written


def test_unwritable_outputs_are_one_clear_line(rig, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    for opt in ("--plot", "--out"):
        target = blocker / "x.out"
        assert main(["engine", "--data", str(rig / "engine.csv"), opt, str(target)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("mhems: error: ") and f"{target}: cannot write" in err and err.count("\n") == 1
