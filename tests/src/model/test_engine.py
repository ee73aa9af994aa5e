"""Engine: Willans line, best operating point, and a tabulated map in place of the line."""

import math

import numpy as np
import pytest

from mhems.cycles import load_cycle
from mhems.model import State, engine
from mhems.params import load_plant_params
from mhems.simulate import simulate
from mhems.strategies.rule_based import RuleBased
from mhems.model.layout import packed

RPM = math.pi / 30


def test_peak_efficiency_about_035(params):
    P = packed(params).scalars
    pk = packed(params)
    w = 3000 * RPM
    pe = 140.0 * w
    pf = engine.fuel_power_nominal_w(pe, w, P, pk.map_speed_rad_s, pk.map_torque_nm, pk.map_fuel_w)
    assert pe / pf == pytest.approx(0.4 * 140 / (140 + params.engine.friction_torque_nm))
    assert 0.34 < pe / pf < 0.36


def test_torque_curve(params):
    pk = packed(params)
    assert engine.max_torque_nm(1000 * RPM, pk.torque_speed_rad_s, pk.torque_max_nm) == pytest.approx(110)
    assert engine.max_torque_nm(1500 * RPM, pk.torque_speed_rad_s, pk.torque_max_nm) == pytest.approx(125)
    assert engine.max_torque_nm(6000 * RPM, pk.torque_speed_rad_s, pk.torque_max_nm) * 6000 * RPM == pytest.approx(80e3, rel=1e-4)


def test_best_point_is_lowest_feasible_speed(params):
    """Willans: fuel rises with speed at fixed output power, so the optimum sits on the torque limit."""
    pk = packed(params)
    args = (pk.scalars, pk.torque_speed_rad_s, pk.torque_max_nm, pk.map_speed_rad_s, pk.map_torque_nm, pk.map_fuel_w)
    w_out = 60 / 3.6 / 0.282 * 5.5
    ok, w, p_e, *_ = engine.best_operating_point(w_out, 30e3, 1.0, *args)
    assert ok
    assert p_e / w == pytest.approx(engine.max_torque_nm(w, pk.torque_speed_rad_s, pk.torque_max_nm), rel=1e-5)
    # brute force over a fine speed grid
    best = min(engine._drive_cost(x, w_out, 30e3, 1.0, pk.scalars, *args[1:])[0]
               for x in np.linspace(1000 * RPM, 6000 * RPM, 5001))
    f = engine._drive_cost(w, w_out, 30e3, 1.0, pk.scalars, *args[1:])[0]
    assert f <= best * (1 + 1e-6)


def write_willans_map(path, params):
    """A tabulated map sampled from the Willans line (what a user would supply from a test bench)."""
    e = params.engine
    lines = ["speed_rpm,torque_nm,fuel_power_w"]
    for rpm in np.arange(600, 6001, 200):
        for t in np.arange(0, 151, 5):
            w = rpm * RPM
            lines.append(f"{rpm},{t},{(t * w + e.friction_torque_nm * w) / e.willans_efficiency:.6f}")
    path.write_text("\n".join(lines) + "\n")


def test_tabulated_map_reproduces_willans(tmp_path, plant_yaml_text):
    write_willans_map(tmp_path / "map.csv", load_plant_params())
    text = plant_yaml_text.replace("fuel_model: willans", "fuel_model: map").replace(
        "fuel_map_csv: null", "fuel_map_csv: map.csv")
    (tmp_path / "p.yaml").write_text(text)
    pm = load_plant_params(tmp_path / "p.yaml").with_powertrain("conventional")
    pw = load_plant_params().with_powertrain("conventional")
    c = load_cycle("nedc").window(0, 400)
    fm = simulate(c, pm, State(0.0, 3, 20.0), RuleBased(pm)).fuel_g
    fw = simulate(c, pw, State(0.0, 3, 20.0), RuleBased(pw)).fuel_g
    assert fm == pytest.approx(fw, rel=2e-3)
    assert pm.sha256 != pw.sha256


def test_bad_map_rejected(tmp_path, plant_yaml_text):
    from mhems.errors import ParameterError

    (tmp_path / "map.csv").write_text("speed_rpm,torque_nm,fuel_power_w\n1000,0,5\n1000,10,7\n2000,0,9\n")
    text = plant_yaml_text.replace("fuel_model: willans", "fuel_model: map").replace(
        "fuel_map_csv: null", "fuel_map_csv: map.csv")
    (tmp_path / "p.yaml").write_text(text)
    with pytest.raises(ParameterError, match=r"map\.csv: fuel map must be a full speed x torque grid"):
        load_plant_params(tmp_path / "p.yaml")
