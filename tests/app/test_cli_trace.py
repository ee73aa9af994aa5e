"""``mhems simulate --trace FILE.csv`` and repeated ``--params`` (plant file + overlays)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from mhems_app.cli import main
from mhems.model import SIGNALS
from mhems.params import DEFAULT_PLANT_FILE, load_plant_params
from mhems.simulate import TRACE_STATE_COLUMNS, TRACE_STEP_COLUMNS

SIM = ["simulate", "--cycle", "nedc", "--powertrain", "conventional", "--start", "cold"]


def _read(path) -> tuple[list[str], dict[str, np.ndarray]]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    head, body = rows[0], rows[1:]
    cols = {h: np.array([float(r[i]) if r[i] != "" else np.nan for r in body]) for i, h in enumerate(head)}
    return head, cols


def test_trace_has_every_step_and_closes_on_the_summary(tmp_path, capsys):
    path = tmp_path / "sub" / "trace.csv"
    assert main([*SIM, "--trace", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["trace_file"] == str(path)
    head, c = _read(path)
    assert head == [*TRACE_STATE_COLUMNS, *SIGNALS, *TRACE_STEP_COLUMNS] and TRACE_STEP_COLUMNS == ("override",)
    assert np.all(c["override"][:-1] == 0) and np.isnan(c["override"][-1])  # no override on this run
    assert c["time_s"].size == 1181  # samples 0..1180: x(0..n); the last row has no step
    assert np.all(np.isnan([c[s][-1] for s in ("mode", "sigma", *SIGNALS)]))
    assert np.nansum(c["fuel_g"]) == pytest.approx(out["fuel_g"], abs=1e-3)
    assert np.all(c["mode"][:-1] == 3) and np.all(c["infeasible"][:-1] == 0)
    hit = np.flatnonzero(c["temp_powertrain_c"] >= 80.0)
    assert c["time_s"][hit[0]] == out["warmup_s"] == 913.0
    # the heat balance of every step, from the file (docs/MODEL.md)
    k = slice(0, -1)
    heat = (c["p_fuel_w"][k] - c["p_engine_w"][k] - c["p_exhaust_w"][k] + c["p_cvt_loss_w"][k]
            + c["p_clutch_loss_w"][k] + c["p_start_w"][k] - c["p_ambient_w"][k])
    assert np.allclose(heat, c["p_heat_w"][k], rtol=1e-12, atol=1e-6)
    assert not list(path.parent.glob(".*tmp*"))  # written under a temp name, then renamed


def test_trace_to_an_unwritable_place_is_one_clear_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main([*SIM, "--trace", str(blocker / "trace.csv")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mhems: error: ") and "trace.csv" in err and err.count("\n") == 1


def test_repeated_params_later_wins(tmp_path, capsys):
    ov = tmp_path / "ov.yaml"
    ov.write_text("thermal: {heating_coefficient: 0.31}\nprovenance: {tool: hand}\n")
    assert main([*SIM, "--params", str(DEFAULT_PLANT_FILE), "--params", str(ov), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    p = load_plant_params(overrides={"thermal.heating_coefficient": 0.31})
    assert out["params_sha256"] == p.sha256
    assert out["warmup_s"] < 913.0 * 0.6  # half the heat capacity, about half the warm-up


def test_overlay_alone_is_refused_with_a_hint(tmp_path, capsys):
    ov = tmp_path / "ov.yaml"
    ov.write_text("thermal: {heating_coefficient: 0.31}\n")
    assert main([*SIM, "--params", str(ov)]) == 2
    err = capsys.readouterr().err
    assert "ov.yaml: vehicle: missing section" in err and "--params plant.yaml --params overlay.yaml" in err
