"""Grid convergence: Richardson on known sequences, and ``mhems converge`` on a short cycle."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mhems.settings import get_setting
from mhems_offline.converge import GCI_SAFETY, refine, richardson, run_converge
from mhems_offline.problem import DPProblem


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
    j0 = [lv["dp_fuel_g"] for lv in out["levels"]]
    print("J0 per level", j0, "forward", [lv["fuel_g"] for lv in out["levels"]])
    assert all(b < a for a, b in zip(j0, j0[1:]))
    assert [lv["energy_step_j"] for lv in out["levels"]] == [5000.0, 2500.0, 1250.0]
    assert [lv["temp_step_k"] for lv in out["levels"]] == [10.0, 5.0, 2.5]
    assert all(lv["infeasible_steps"] == 0 for lv in out["levels"]) and not out["infeasible"]
    dp = out["dp_fuel_g"]
    assert dp["monotone"] and dp["extrapolated"] < j0[-1]
    assert abs(dp["extrapolated"] - j0[-1]) <= dp["error_estimate"][-1]
    fu = out["fuel_g"]
    assert abs(fu["extrapolated"] - out["levels"][-1]["fuel_g"]) <= fu["error_estimate"][-1]


def test_converge_cli_json(tmp_path, capsys):
    from mhems_offline.cli import converge_main

    rc = converge_main(["--cycle", "nedc", "--setting", "conventional-cold", "--levels", "2", "--grid",
                        "5000,10,0.25", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and len(out["levels"]) == 2 and out["fuel_g"]["order_assumed"]
    assert out["levels"][1]["temp_step_k"] == 5.0
    assert converge_main(["--cycle", "nedc", "--setting", "hybrid-cold", "--levels", "0"]) == 2
    assert "--levels: must be 1..8" in capsys.readouterr().err
