"""``mhems tradeoff``: the Pareto front, the sweep on a short cycle, the plot, bad input."""

from __future__ import annotations

import json

import pytest

from mhems.params import DEFAULT_PLANT_FILE
from mhems_offline.cli.dp import tradeoff_main
from mhems_offline.dp.comfort import with_start_penalty, without_comfort
from mhems_offline.studies.tradeoff import pareto_front

COARSE = "5000,5,0.25"


@pytest.fixture
def short_csv(tmp_path, nedc):
    """NEDC samples 40..200 (two launches, cruises, two stops) as a user cycle CSV."""
    p = tmp_path / "short.csv"
    w = nedc.window(40, 200)
    p.write_text("time_s,speed_kmh\n" + "".join(f"{int(t)},{v}\n" for t, v in zip(w.time_s, w.speed_kmh)))
    return p


def test_pareto_front_known_points():
    pts = [(10.0, 5), (11.0, 3), (10.5, 6), (12.0, 3), (13.0, 1), (float("nan"), 0), (11.0, 3)]
    # (10.5, 6) is beaten by (10, 5); (12, 3) by (11, 3); the duplicate (11, 3) stays (neither beats the other)
    assert pareto_front(pts) == [0, 1, 6, 4]
    assert pareto_front([]) == []


def test_start_penalty_and_free_params(params):
    p = with_start_penalty(params, 2.5, engine_off_min_s=4.0)
    assert p.modes.switch_penalty_g[0] == (params.modes.switch_penalty_g[0][0], 2.5, 2.5)
    assert p.modes.switch_penalty_g[1:] == params.modes.switch_penalty_g[1:]
    assert p.modes.engine_off_min_s == 4.0 and p.modes.engine_on_min_s == params.modes.engine_on_min_s
    f = without_comfort(params).modes
    assert f.switch_penalty_g == ((0.0,) * 3,) * 3 and f.engine_on_min_s == f.engine_off_min_s == 0.0
    assert f.mode1_speed_max_kmh == float("inf") and f.switch_accel_max_m_s2 == float("inf")


def test_tradeoff_cli_on_a_short_cycle(short_csv, tmp_path, capsys):
    png = tmp_path / "out" / "tradeoff.png"
    # without the Fig. 7 rule (an overlay): with it, the cold car drives these 160 s on its engine
    # alone (the rotor fills to 30 kJ only at about 160 s) and there is no engine start to trade
    overlay = tmp_path / "no_fig7_rule.yaml"
    overlay.write_text("modes:\n  flywheel_engage_min_j: 0.0\n")
    rc = tradeoff_main(["--cycle", str(short_csv), "--setting", "hybrid-cold", "--grid", COARSE,
                        "--params", str(DEFAULT_PLANT_FILE), "--params", str(overlay),
                        "--penalties", "0,0.5,3", "--off-dwells", "0,5", "--json", "--plot", str(png)])
    assert rc == 0
    d = json.loads(capsys.readouterr().out)
    assert len(d["points"]) == 6 and not d["infeasible"]
    assert not any(p["default"] for p in d["points"])  # the sweep's dwell times are not the parameters' 3 s
    ref = d["reference"]
    assert ref["label"] == "no comfort constraint" and ref["engine_starts"] > 0
    by = {(p["penalty_g"], p["engine_off_min_s"]): p for p in d["points"]}
    for p in d["points"]:
        for k in ("fuel_g", "fuel_cost_g", "engine_starts", "engine_starts_per_km", "mode_switches",
                  "min_engine_on_s", "min_engine_off_s", "pareto"):
            assert k in p, k
        assert p["fuel_g"] >= ref["fuel_g"] - 0.5  # constraints cost fuel (up to the grid's noise)
        if p["engine_off_min_s"] == 5.0 and p["min_engine_off_s"] is not None:
            assert p["min_engine_off_s"] >= 5.0  # the dwell holds in the forward simulation
    assert by[(3.0, 0.0)]["engine_starts"] < ref["engine_starts"]  # a high penalty buys drivability
    front = [d["points"][i] for i in d["pareto"]]
    assert front and all(p["pareto"] for p in front)
    assert [p["fuel_g"] for p in front] == sorted(p["fuel_g"] for p in front)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and d["plot_file"] == str(png)
    assert [f.name for f in png.parent.iterdir()] == ["tradeoff.png"]  # no temporary file left


def test_tradeoff_text_table(short_csv, capsys):
    rc = tradeoff_main(["--cycle", str(short_csv), "--setting", "hybrid-warm", "--grid", COARSE,
                        "--penalties", "1"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "no comfort constraint" in out and "1 g/start" in out and "pareto" in out
    assert "0.5 g/start, off >= 3 s, on >= 3 s (default)" in out  # the defaults join the sweep


@pytest.mark.parametrize("args,match", [
    (["--penalties", "a,b"], "argument --penalties: 'a' is not a number"),
    (["--penalties", "-1"], "argument --penalties: -1 is below the lower limit 0 (allowed 0 .. 1000)"),
    (["--off-dwells", "90"], "argument --off-dwells: 90 is above the limit 60 (mhems.limits.MAX_DWELL_S)"),
    (["--setting", "conventional-cold"], "conventional: it never switches modes"),
])
def test_tradeoff_bad_input_exit_2(short_csv, capsys, args, match):
    base = {"--cycle": str(short_csv), "--setting": "hybrid-cold", "--grid": COARSE}
    for k, v in zip(args[::2], args[1::2]):
        base[k] = v
    rc = tradeoff_main([x for kv in base.items() for x in kv])
    assert rc == 2
    assert match in capsys.readouterr().err
