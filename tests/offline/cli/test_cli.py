"""``mhems solve`` / ``mhems paper`` (the offline half of the CLI) and the policy cache."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from mhems.cli_support import Progress
from mhems.policy import load_policy
from mhems_offline.dp import cache
from mhems_offline.cli.dp import paper_main, solve_main

COARSE = "10000,10,0.5"


@pytest.fixture
def short_csv(tmp_path, nedc):
    """NEDC samples 40..100 as a user cycle CSV."""
    p = tmp_path / "short.csv"
    w = nedc.window(40, 100)
    lines = ["time_s,speed_kmh"] + [f"{int(t)},{v}" for t, v in zip(w.time_s, w.speed_kmh)]
    p.write_text("\n".join(lines) + "\n")
    return p


def test_solve_json(short_csv, tmp_path, capsys):
    out = tmp_path / "pol.npz"
    rc = solve_main(["--cycle", str(short_csv), "--setting", "hybrid-cold", "--grid", COARSE,
                     "--out", str(out), "--json"])
    assert rc == 0
    d = json.loads(capsys.readouterr().out)
    for key in ("fuel_g", "fuel_l_per_100km", "solve_s", "states_per_stage", "controls", "infeasible_steps",
                "warmup_s", "dp_fuel_g", "policy_file", "policy_bytes", "engine_starts", "engine_starts_per_km",
                "mode_switches", "min_engine_on_s", "min_engine_off_s", "comfort"):
        assert key in d, key
    # phi_pre codes: modes 1..3 and, with the default 3 s dwell times, locks 1 and 2 of each; the
    # Fig. 7 rule (30 kJ by default) tells modes 2 and 3 apart (only mode 3 is held below it), so
    # no two codes share a class
    assert d["states_per_stage"] == 16 * 9 * 7 and d["controls"] == 5 and d["phi_pre_classes"] == 9
    assert d["min_engine_on_s"] is None or d["min_engine_on_s"] >= 3.0
    assert d["policy_bytes"] == out.stat().st_size
    # the names: fuel without penalties (0.5 g per engine start by default), the objective their
    # sum, J_0 the DP's objective, the gap between them; dp_fuel_g is J_0's deprecated alias
    assert d["penalty_g"] == pytest.approx(0.5 * d["engine_starts"], abs=1e-9)
    assert d["objective_g"] == pytest.approx(d["fuel_g"] + d["penalty_g"], abs=2e-4)
    assert d["interpolation_gap_g"] == pytest.approx(d["objective_g"] - d["dp_objective_g"], abs=2e-4)
    assert d["dp_fuel_g"] == d["dp_objective_g"]
    pol = load_policy(out)
    assert pol.with_theta and pol.setting == "hybrid-cold" and pol.cycle_name == "short"


def test_solve_no_theta_and_separate_steps(short_csv, tmp_path, capsys):
    out = tmp_path / "pol.npz"
    rc = solve_main(["--cycle", str(short_csv), "--setting", "hybrid-cold", "--no-theta", "--e-step", "10000",
                     "--sigma-step", "0.5", "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "(no theta)" in text and "policy" in text
    pol = load_policy(out)
    assert not pol.with_theta and pol.control_map.shape == (60, 16, int(pol.mode_prev_class.max()) + 1)


@pytest.mark.parametrize("args,match", [
    (["--cycle", "nope", "--setting", "hybrid-cold"], "unknown cycle 'nope'"),
    (["--cycle", "ehv", "--setting", "hybrid-cold"], "cycle 'ehv' is not available"),
    (["--cycle", "nedc", "--setting", "hybrid-hot"], "unknown setting 'hybrid-hot'"),
    (["--cycle", "nedc", "--setting", "hybrid-cold", "--grid", "1000,2"], "--grid: expected"),
    (["--cycle", "nedc", "--setting", "hybrid-cold", "--e-step", "7000"], "not a whole number of steps"),
    (["--cycle", "nedc", "--setting", "hybrid-cold", "--params", "/nonexistent/plant.yaml"],
     "cannot read parameter file"),
])
def test_solve_bad_input_exit_2(tmp_path, capsys, args, match):
    rc = solve_main(args + ["--out", str(tmp_path / "x.npz")])
    err = capsys.readouterr().err
    assert rc == 2
    assert match in err and "Traceback" not in err
    assert not (tmp_path / "x.npz").exists()


def test_solve_bad_params_file(tmp_path, capsys):
    from mhems.params import DEFAULT_PLANT_FILE

    bad = tmp_path / "plant.yaml"
    bad.write_text(DEFAULT_PLANT_FILE.read_text().replace("mass_hybrid_kg: 1120.0", "mass_hybrid_kg: -5"))
    rc = solve_main(["--cycle", "nedc", "--setting", "hybrid-cold", "--params", str(bad), "--out",
                     str(tmp_path / "x.npz")])
    err = capsys.readouterr().err
    assert rc == 2 and "vehicle.mass_hybrid_kg: must be > 0" in err


def test_missing_required_argument_exit_2(capsys):
    assert solve_main(["--setting", "hybrid-cold"]) == 2
    assert "--cycle" in capsys.readouterr().err


def test_progress_bar_only_on_a_terminal():
    import io

    s = io.StringIO()
    Progress("x", stream=s)(5, 10)
    assert s.getvalue() == ""  # StringIO is not a terminal
    s = io.StringIO()
    bar = Progress("solve", stream=s, enabled=True)
    bar(10, 10)
    assert "100.0%" in s.getvalue() and s.getvalue().endswith("\n")


@pytest.mark.slow
def test_paper_coarse(tmp_path, capsys, monkeypatch):
    """The whole pipeline on two cycles at coarse grids, two processes."""
    monkeypatch.setenv("MHEMS_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "paper"
    rc = paper_main(["--out", str(out), "--json", "--jobs", "2", "--cycles", "nedc,jc08", "--grid", COARSE])
    assert rc == 0
    d = json.loads(capsys.readouterr().out)
    for f in ("results.csv", "results.md", "fig6.png", "fig7.png"):
        assert (out / f).stat().st_size > 0, f
    runs = d["runs"]
    assert {(r["cycle"], r["setting"], r["with_theta"]) for r in runs} == {
        (c, s, True) for c in ("nedc", "jc08") for s in ("conventional-cold", "conventional-warm", "hybrid-cold",
                                                          "hybrid-warm", "hybrid-warm-empty")} | {
        ("nedc", "hybrid-cold", False), ("jc08", "hybrid-cold", False)}
    rows = {r["cycle"]: r for r in d["per_cycle"]}
    for r in rows.values():
        assert r["cold_increase_conventional_pct"] > 0 and r["cold_increase_hybrid_pct"] > 0
        assert r["saving_warm_pct"] > 0 and r["saving_cold_pct"] > 0
    md = (out / "results.md").read_text()
    assert "EHV" in md and "not public" in md and "5.0 - 12.0 %" in md
    with (out / "results.csv").open() as f:
        rows_csv = list(csv.DictReader(f))
    # 12 runs (the empty-rotor warm start included), the 4 hybrid runs without comfort constraints,
    # the 6 hybrid runs with the Fig. 7 rule toggled, the EHV row
    assert len(rows_csv) == 12 + 4 + 6 + 1
    assert sorted(r["comfort"] for r in rows_csv if r["comfort"]) == ["default"] * 18 + ["none"] * 4
    assert sorted(r["engage_min_j"] for r in rows_csv if r["engage_min_j"]) == ["0.0"] * 6 + ["30000.0"] * 16
    for r in rows.values():  # like with like, and the saving lost split into two parts that add up
        assert r["saving_lost_rotor_points"] + r["saving_lost_temperature_points"] == pytest.approx(
            r["saving_lost_points"])
        assert r["no_theta_extra_objective_pct"] is not None and r["no_theta_extra_pct"] is not None
    assert {r["cycle"] for r in d["rule_per_cycle"]} == {"nedc", "jc08"}
    assert "## The Fig. 7 start: the flywheel engagement rule on and off" in md
    assert "## EMS without theta on the cold plant: in fuel and in objective" in md
    assert "## Comfort constraints and drivability" in md and "engine start (phi_pre 1 -> 2, 3) 0.5 g" in md
    for r in rows.values():  # the constraints cost fuel and buy drivability
        assert r["engine_starts[hybrid-cold]"] <= r["engine_starts[hybrid-cold, free]"]
        assert r["saving_cold_pct_free"] >= r["saving_cold_pct"] - 0.5
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 10  # the empty-rotor warm start is not cached


def test_paper_bad_cycle(tmp_path, capsys):
    assert paper_main(["--out", str(tmp_path), "--cycles", "nedc,nope"]) == 2
    assert "unknown cycle 'nope'" in capsys.readouterr().err


def test_get_or_solve_caches(tmp_path, short_csv, monkeypatch, coarse_grids):
    monkeypatch.setenv("MHEMS_CACHE_DIR", str(tmp_path / "cache"))
    p1, s1 = cache.get_or_solve(str(short_csv), "hybrid-cold", grids=coarse_grids)
    assert s1["cached"] is False and p1.exists() and p1.parent == tmp_path / "cache"
    p2, s2 = cache.get_or_solve(str(short_csv), "hybrid-cold", grids=coarse_grids)
    assert s2["cached"] is True and p2 == p1 and s2["fuel_g"] == s1["fuel_g"]
    assert s2["policy_sha256"] == s1["policy_sha256"]
    # another key: without theta, other grids
    p3, _ = cache.get_or_solve(str(short_csv), "hybrid-cold", with_theta=False, grids=coarse_grids)
    p4, _ = cache.get_or_solve(str(short_csv), "hybrid-cold", grids=coarse_grids.with_steps(10_000.0))
    assert len({p1, p3, p4}) == 3
    # a damaged entry is solved again
    p1.write_bytes(p1.read_bytes()[:100])
    p5, s5 = cache.get_or_solve(str(short_csv), "hybrid-cold", grids=coarse_grids)
    assert p5 == p1 and s5["cached"] is False and load_policy(p5).sha256 == s5["policy_sha256"]
    assert np.isfinite(s5["fuel_g"])


@pytest.fixture
def impossible_csv(tmp_path):
    """0 -> 140 km/h in 4 s (9.7 m/s2, inside the cycle bounds of mhems.cycles): no powertrain of
    the parameters has the 500 kW it takes."""
    p = tmp_path / "impossible.csv"
    p.write_text("time_s,speed_kmh\n0,0\n1,0\n2,35\n3,70\n4,105\n5,140\n6,140\n7,105\n8,70\n9,35\n10,0\n11,0\n")
    return p


def test_failed_solve_keeps_the_policy_at_out(short_csv, impossible_csv, tmp_path, capsys):
    out = tmp_path / "pol.npz"
    assert solve_main(["--cycle", str(short_csv), "--setting", "hybrid-cold", "--grid", COARSE, "--out", str(out)]) == 0
    good = out.read_bytes()
    rc = solve_main(["--cycle", str(impossible_csv), "--setting", "hybrid-cold", "--grid", COARSE,
                     "--out", str(out), "--json"])
    captured = capsys.readouterr()
    d = json.loads(captured.out.split("\n", 1)[1] if captured.out.startswith("short") else captured.out)
    assert rc == 1 and out.read_bytes() == good
    assert d["policy_file"] is None and "not written" in d["policy_not_written"]
    assert d["infeasible_steps"] > 0 and d["feasible"] is False
    assert "FAILED" in captured.err


@pytest.mark.slow
def test_paper_exits_1_on_an_infeasible_run(impossible_csv, tmp_path, capsys):
    args = ["--out", str(tmp_path / "p"), "--cycles", f"nedc,{impossible_csv}", "--grid", COARSE, "--no-cache",
            "--jobs", "1"]
    assert paper_main(args) == 1
    err = capsys.readouterr().err
    assert "run(s) with infeasible steps: impossible" in err
    md = (tmp_path / "p" / "results.md").read_text()
    assert "INFEASIBLE" in md and "do not meet the cycle's demand" in md
    assert paper_main([*args, "--allow-infeasible"]) == 0
    assert "allowed by --allow-infeasible" in capsys.readouterr().err


def test_solve_of_a_cycle_that_does_not_move(tmp_path, capsys):
    """Found by the fuzz suite: the text summary crashed on l/100 km = None."""
    still = tmp_path / "still.csv"
    still.write_text("time_s,speed_kmh\n0,0\n1,0\n2,0\n")
    assert solve_main(["--cycle", str(still), "--setting", "hybrid-cold", "--grid", "50000,30,0.5",
                       "--out", str(tmp_path / "p.npz")]) == 0
    assert "= - l/100 km" in capsys.readouterr().out
