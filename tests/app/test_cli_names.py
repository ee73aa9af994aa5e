"""Figures say what they are: a figure labelled fuel never includes a comfort penalty
(checked from ``mhems simulate --trace``), and the demo prints fuel, penalties and J_0 apart."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from mhems_app.cli import main
from mhems_app.demo import objective_lines


def test_fuel_in_the_json_is_the_trace_fuel_without_penalties(tmp_path, capsys):
    path = tmp_path / "trace.csv"
    assert main(["simulate", "--cycle", "nedc", "--powertrain", "hybrid", "--start", "cold", "--trace", str(path),
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    col = lambda k: np.array([float(r[k]) for r in rows if r[k] != ""])  # noqa: E731 - the last row has no step
    fuel, penalty = col("fuel_g").sum(), col("penalty_g").sum()
    assert penalty >= 1.0  # the rule-based hybrid starts its engine: 0.5 g per start by default
    assert penalty == pytest.approx(0.5 * out["engine_starts"], abs=1e-9)
    assert out["fuel_g"] == pytest.approx(fuel, abs=1e-3)  # fuel is the fuel column...
    assert abs(out["fuel_g"] - (fuel + penalty)) > 0.9 * penalty  # ...and not fuel + penalties
    if "penalty_g" in out:
        assert out["penalty_g"] == pytest.approx(penalty, abs=1e-3)


def test_demo_prints_fuel_then_penalties_then_j0():
    dp = {"fuel_g": 356.99, "penalty_g": 12.0, "objective_g": 368.99, "dp_objective_g": 370.98,
          "interpolation_gap_g": -1.99, "interpolation_gap_pct": -0.54, "engine_starts": 24}
    lines = objective_lines(dp)
    assert [ln.split()[0] for ln in lines] == ["fuel", "comfort", "objective", "DP"]
    assert "356.99 g" in lines[0] and "12.00 g (24 engine starts)" in lines[1]
    assert "368.99 g" in lines[2] and "370.98 g" in lines[3] and "-1.99 g" in lines[3]
    assert "penalt" not in lines[0] and "J_0" not in lines[0]
    # a summary cached before the names (dp_fuel_g, forward_minus_dp_g) prints the same figures
    old = {"fuel_g": 356.99, "dp_fuel_g": 370.98, "forward_minus_dp_g": -1.99, "forward_minus_dp_pct": -0.54,
           "engine_starts": 24}
    assert objective_lines(old) == lines
