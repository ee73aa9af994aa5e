"""Parameter files: Table I values, validation errors naming file and key."""

import math

import pytest

from mhems.errors import ParameterError
from mhems.model.layout import packed
from mhems.params import load_plant_params
from mhems.settings import get_setting, load_settings


def test_table_one_exact(params):
    t = params.thermal
    assert (t.temp_ambient_c, t.temp_operating_c, t.mass_kg, t.area_m2) == (20.0, 80.0, 180.0, 2.60)
    assert (t.heat_transfer_w_m2k, t.specific_heat_j_kgk, t.heating_coefficient) == (10.0, 630.0, 0.62)
    assert (t.fuel_coeff1_per_kk, t.fuel_coeff2_per_kk) == (3.4, 16.0)
    assert (t.cvt_coeff1_per_kk, t.cvt_coeff2_per_kk) == (4.2, 7.5)
    assert t.exhaust_fraction_base == 0.42
    assert t.exhaust_fraction_slope_s_rad == 2.0e-4  # Table I "20 s/krad" read as 0.20 s/krad
    assert t.heat_capacity_j_k == pytest.approx(180 * 630 * 0.62)


def test_derived_values(params):
    assert params.flywheel.inertia_kg_m2 == pytest.approx(2 * 150e3 / (20000 * 2 * math.pi / 60) ** 2)
    assert params.engine.friction_torque_nm == pytest.approx(1.6e5 * 1.5e-3 / (4 * math.pi))
    assert params.engine.start_energy_j == pytest.approx(0.5 * 0.15 * (1000 * 2 * math.pi / 60) ** 2)
    assert params.with_powertrain("conventional").mass_kg == 1093.0
    assert params.mass_kg == 1120.0


def _write(tmp_path, text):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("old,new,match", [
    ("  drag_area_m2: 0.63", "  drag_area_m3: 0.63", r"bad\.yaml: vehicle\.drag_area_m3: unknown key"),
    ("  wheel_radius_m: 0.282", "  wheel_radius_m: fast", r"vehicle\.wheel_radius_m: expected a number"),
    ("  wheel_radius_m: 0.282", "  wheel_radius_m: -0.282", r"vehicle\.wheel_radius_m: must be > 0"),
    ("  ratio_max: 2.33", "  ratio_max: 0.3", r"cvt\.ratio_max: must be > cvt\.ratio_min"),
    ("  max_torque_speed_rpm: [1000.0, 2000.0, 4500.0, 6000.0]",
     "  max_torque_speed_rpm: [1000.0, 4500.0, 2000.0, 6000.0]",
     r"engine\.max_torque_speed_rpm: must be strictly increasing"),
    ("  exhaust_fraction_slope_s_rad: 2.0e-4", "  exhaust_fraction_slope_s_rad: 0.02",
     r"thermal\.exhaust_fraction_slope_s_rad: exhaust fraction"),
    ("  fuel_model: willans", "  fuel_model: diesel", r"engine\.fuel_model: unknown value 'diesel'"),
    ("  operating_point_candidates: 24", "  operating_point_candidates: 2.5",
     r"engine\.operating_point_candidates: expected an integer"),
    ("  gear_ratio: 3.33", "  # gear_ratio removed", r"flywheel\.gear_ratio: missing key"),
    ("simulation:", "simulaton:", r"simulaton: unknown section"),
    ("    - [0.0, 0.0, 0.0]\n  # Minimum dwell", "  # Minimum dwell", r"modes\.switch_penalty_g: must be a 3 x 3"),
    ("  engine_off_min_s: 3.0", "  engine_off_min_s: -1.0", r"modes\.engine_off_min_s: must be >= 0"),
    ("  engine_on_min_s: 3.0", "  engine_on_min_s: 61.0", r"modes\.engine_on_min_s: must be <= 60"),
    ("  engine_on_min_s: 3.0", "  engine_on_min_s: .inf", r"modes\.engine_on_min_s: must be finite"),
    ("  mode1_speed_max_kmh: .inf", "  mode1_speed_max_kmh: -5.0", r"modes\.mode1_speed_max_kmh: must be >= 0"),
    ("  engine_off_min_s: 3.0", "  # engine_off_min_s removed", r"modes\.engine_off_min_s: missing key"),
])
def test_bad_yaml_names_file_and_key(tmp_path, plant_yaml_text, old, new, match):
    assert old in plant_yaml_text
    p = _write(tmp_path, plant_yaml_text.replace(old, new, 1))
    with pytest.raises(ParameterError, match=match):
        load_plant_params(p)


def test_unparsable_and_missing_file(tmp_path):
    with pytest.raises(ParameterError, match=r"bad\.yaml:\d+:\d+: not valid YAML"):
        load_plant_params(_write(tmp_path, "vehicle: [unclosed"))
    with pytest.raises(ParameterError, match=r"nope\.yaml: cannot read"):
        load_plant_params(tmp_path / "nope.yaml")


def test_forbidden_switch_is_allowed_value(tmp_path, plant_yaml_text):
    text = plant_yaml_text.replace("    - [0.0, 0.5, 0.5]\n", "    - [0.0, .inf, 0.5]\n", 1)
    p = load_plant_params(_write(tmp_path, text))
    assert p.modes.switch_penalty_g[0] == (0.0, math.inf, 0.5)
    assert p.sha256 != load_plant_params().sha256


def test_settings_table_two(params):
    s = load_settings()
    assert set(s) == {"conventional-cold", "conventional-warm", "hybrid-cold", "hybrid-warm"}
    assert s["hybrid-warm"].initial_state(params) == (75e3, 1, 80.0)
    assert s["hybrid-cold"].initial_state(params) == (0.0, 3, 20.0)  # the text: phi(0) = 3
    assert s["conventional-cold"].modes == (3,)


def test_bad_settings(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text("x: {powertrain: hybrid, mode_initial: 4, rotor_energy_fraction_initial: 0, temp_initial: ambient}")
    with pytest.raises(ParameterError, match=r"s\.yaml: x\.mode_initial: must be 1, 2 or 3"):
        load_settings(p)
    with pytest.raises(Exception, match="unknown setting 'tepid'"):
        get_setting("tepid")


@pytest.mark.parametrize(
    ("section", "field", "value", "match"),
    [
        ("engine", "max_torque_nm", (100.0, 120.0), "max_torque_nm: length"),
        ("modes", "switch_penalty_g", ((0.0, 0.0), (0.0, 0.0)), "3 x 3"),
    ],
)
def test_packing_refuses_inconsistent_shapes_built_in_code(params, section, field, value, match):
    """The compiled model indexes the packed arrays without bounds checks: a PlantParams made
    with dataclasses.replace (not through the loader) is checked when it is packed."""
    import dataclasses

    bad = dataclasses.replace(params, **{section: dataclasses.replace(getattr(params, section), **{field: value})})
    from mhems.model.layout import packed

    with pytest.raises(ParameterError, match=match):
        packed(bad)


def test_comfort_rules_off_by_inf_or_null(tmp_path, plant_yaml_text):
    import re

    text = re.sub(r"(?m)^  mode1_speed_max_kmh: .*$", "  mode1_speed_max_kmh: null", plant_yaml_text)
    text = re.sub(r"(?m)^  switch_accel_max_m_s2: .*$", "  switch_accel_max_m_s2: .inf", text)
    p = load_plant_params(_write(tmp_path, text))
    assert p.modes.mode1_speed_max_kmh is None and p.modes.switch_accel_max_m_s2 == math.inf
    assert packed(p).scalars[list(__import__("mhems.model.layout", fromlist=["SCALARS"]).SCALARS).index(
        "mode1_speed_max_m_s")] == math.inf
    text = re.sub(r"(?m)^  engine_off_min_s: .*$", "  engine_off_min_s: 2.5", text)
    p = load_plant_params(_write(tmp_path, text))
    assert p.modes.engine_off_min_s == 2.5  # 3 steps of 1 s (rounded up)


def test_dwell_must_fit_the_state_code(tmp_path, plant_yaml_text):
    import re

    text = re.sub(r"(?m)^  time_step_s: .*$", "  time_step_s: 0.5", plant_yaml_text)
    text = re.sub(r"(?m)^  engine_on_min_s: .*$", "  engine_on_min_s: 50.0", text)
    with pytest.raises(ParameterError, match=r"modes\.engine_on_min_s: at most 85 steps"):
        load_plant_params(_write(tmp_path, text))
