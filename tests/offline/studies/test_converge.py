"""Grid convergence: Richardson on known sequences, and ``mhems converge`` on a short cycle."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mhems.settings import get_setting
from mhems_offline.studies.converge import GCI_SAFETY, NOT_ASYMPTOTIC, error_estimate, refine, richardson, run_converge
from mhems_offline.dp.problem import DPProblem


@pytest.mark.parametrize("order", [1.0, 2.0])
def test_richardson_recovers_order_and_limit(order):
    h = np.array([1.0, 0.5, 0.25, 0.125])
    ex = richardson(list(10.0 + 3.0 * h ** order))
    assert ex.order == pytest.approx(order, rel=1e-9) and not ex.order_assumed
    assert ex.extrapolated == pytest.approx(10.0, rel=1e-12)
    assert ex.monotone
    # the GCI of each level brackets the limit with the safety factor
    for v, e in zip(ex.values, ex.errors):
        assert abs(v - 10.0) <= e + 1e-12
    assert ex.errors[-1] == pytest.approx(GCI_SAFETY * abs(ex.values[-1] - 10.0))


def test_richardson_two_levels_assumes_first_order_and_says_so():
    ex = richardson([12.0, 11.0])
    assert ex.order == 1.0 and ex.order_assumed and "first order assumed" in ex.note
    assert ex.extrapolated == pytest.approx(10.0)


def test_richardson_flags_an_oscillating_sequence():
    ex = richardson([10.0, 9.0, 9.5, 9.2])
    assert not ex.monotone and "not monotone" in ex.note


def test_refine_keeps_the_coarse_points(default_grids):
    g = default_grids.with_steps(5000.0, 10.0, 0.25)
    f = refine(g)
    assert f.energy_j.size == 2 * g.energy_j.size - 1 and f.temp_c.size == 2 * g.temp_c.size - 1
    assert np.array_equal(f.energy_j[::2], g.energy_j) and np.array_equal(f.sigma, g.sigma)
    assert f.to_dict()["energy_j"]["step"] == 2500.0


def test_converge_on_a_short_cycle(params, nedc, default_grids):
    """J0 decreases monotonically with refinement (linear interpolation of a convex cost-to-go
    overestimates it, less on finer grids), and the extrapolation lies within the reported
    error of the finest level."""
    prob = DPProblem(nedc.window(0, 200), get_setting("hybrid-cold"), params,
                     default_grids.with_steps(5000.0, 10.0, 0.25), True)
    out = run_converge(prob, 3).to_json()
    j0 = [lv["dp_objective_g"] for lv in out["levels"]]
    for lv in out["levels"]:  # the names: fuel apart from the penalties, the objective their sum
        assert lv["objective_g"] == pytest.approx(lv["fuel_g"] + lv["penalty_g"], abs=2e-4)
        assert lv["interpolation_gap_g"] == pytest.approx(lv["objective_g"] - lv["dp_objective_g"], abs=2e-4)
        assert lv["dp_fuel_g"] == lv["dp_objective_g"]  # the deprecated alias
    print("J0 per level", j0, "forward", [lv["fuel_g"] for lv in out["levels"]])
    assert all(b < a for a, b in zip(j0, j0[1:]))
    assert [lv["energy_step_j"] for lv in out["levels"]] == [5000.0, 2500.0, 1250.0]
    assert [lv["temp_step_k"] for lv in out["levels"]] == [10.0, 5.0, 2.5]
    assert all(lv["infeasible_steps"] == 0 for lv in out["levels"]) and not out["infeasible"]
    dp = out["dp_objective_g"]
    assert dp["monotone"] and out["dp_fuel_g"] == dp
    for e, finest in ((dp, j0[-1]), (out["fuel_g"], out["levels"][-1]["fuel_g"])):
        if e["asymptotic"]:  # the extrapolation lies within the finest level's GCI
            assert abs(e["extrapolated"] - finest) <= e["error_estimate"][-1]
        else:  # not asymptotic: nothing extrapolated, the finest difference instead
            assert e["extrapolated"] is None and e["finest_difference"] is not None
    if dp["asymptotic"]:
        assert dp["extrapolated"] < j0[-1]


@pytest.mark.slow
def test_converge_cli_json(tmp_path, capsys):
    from mhems_offline.cli.dp import converge_main

    rc = converge_main(["--cycle", "nedc", "--setting", "conventional-cold", "--levels", "2", "--grid",
                        "5000,10,0.25", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and len(out["levels"]) == 2 and out["fuel_g"]["order_assumed"]
    assert out["levels"][1]["temp_step_k"] == 5.0
    assert converge_main(["--cycle", "nedc", "--setting", "hybrid-cold", "--levels", "0"]) == 2
    assert "argument --levels: 0 is below the lower limit 1 (allowed 1 .. 8)" in capsys.readouterr().err


def test_richardson_outside_the_asymptotic_range_gives_no_extrapolation():
    """JC08 hybrid-cold's J_0 had an observed order of -0.51: the differences grow. Such a
    sequence is reported as not asymptotic: no extrapolated value, no GCI, the finest
    difference instead."""
    v = [100.0, 99.0, 97.6]  # differences 1.0 then 1.4: order log2(1 / 1.4) = -0.49
    ex = richardson(v)
    assert ex.asymptotic is False and ex.extrapolated is None and ex.errors == [None] * 3
    assert ex.order == pytest.approx(math.log2(1.0 / 1.4))
    assert ex.finest_difference == pytest.approx(1.4)
    assert "not in the asymptotic range" in ex.note
    d = ex.to_dict()
    assert d["asymptotic"] is False and d["extrapolated"] is None and d["finest_difference"] == pytest.approx(1.4)
    # too fast (order > 4) is outside too; a stalled finest level (order +inf) as well
    assert richardson([10.0, 9.0, 8.99]).asymptotic is False
    assert richardson([10.0, 9.0, 9.0]).extrapolated is None


@pytest.mark.parametrize("order,asym", [(0.49, False), (0.51, True), (3.9, True), (4.1, False)])
def test_richardson_range_edges(order, asym):
    h = np.array([1.0, 0.5, 0.25])
    ex = richardson(list(10.0 + h ** order))
    assert ex.asymptotic is asym and (ex.extrapolated is not None) is asym


def test_error_estimate_uses_the_same_rule():
    # two levels: first order assumed, |f_h - f_2h|
    assert error_estimate([10.0, 10.5]) == (pytest.approx(0.5), "first order assumed")
    # three levels of a first-order sequence (finest first): |f_h - f_2h| / (2 - 1)
    err, basis = error_estimate([10.25, 10.5, 11.0])
    assert err == pytest.approx(0.25) and basis == "order 1.00"
    # second order: |f_h - f_2h| / 3
    err, basis = error_estimate([10.0625, 10.25, 11.0])
    assert err == pytest.approx(0.1875 / 3.0) and basis == "order 2.00"
    # growing differences: not asymptotic, the finest difference itself
    err, basis = error_estimate([10.0, 11.4, 12.4])
    assert err == pytest.approx(1.4) and basis == NOT_ASYMPTOTIC
    assert error_estimate([10.0, None]) == (None, "")
    assert error_estimate([10.0, 10.5, None]) == (pytest.approx(0.5), "first order assumed")
