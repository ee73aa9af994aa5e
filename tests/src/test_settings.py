"""mhems.settings: Table II as params/settings.yaml holds it, and the checks of a settings file."""

from __future__ import annotations

from pathlib import Path

import pytest

from mhems.errors import ParameterError, SettingError
from mhems.params import load_plant_params
from mhems.settings import DEFAULT_SETTINGS_FILE, get_setting, load_settings


def test_table_ii_and_its_initial_states():
    s = load_settings()
    assert list(s) == ["conventional-cold", "conventional-warm", "hybrid-cold", "hybrid-warm"]
    plant = load_plant_params()
    cold, warm = s["hybrid-cold"], s["hybrid-warm"]
    assert (cold.powertrain, cold.modes, cold.cold, warm.cold) == ("hybrid", (1, 2, 3), True, False)
    assert s["conventional-cold"].modes == (3,)
    # x(0): empty rotor at ambient; warm: E_max / 2 in the rotor at theta_op, flywheel driving
    assert tuple(cold.initial_state(plant)) == (0.0, 3, plant.thermal.temp_ambient_c)
    assert tuple(warm.initial_state(plant)) == (0.5 * plant.flywheel.energy_max_j, 1, plant.thermal.temp_operating_c)
    # the conventional car has no rotor energy whatever the fraction
    assert s["conventional-warm"].initial_state(plant).rotor_energy_j == 0.0
    assert cold.plant(plant).powertrain == "hybrid" and s["conventional-cold"].plant(plant).powertrain == "conventional"


def test_a_temperature_in_degrees_is_a_start_temperature(tmp_path: Path):
    p = tmp_path / "s.yaml"
    p.write_text("x: {powertrain: hybrid, mode_initial: 2, rotor_energy_fraction_initial: 0.25, temp_initial: 45}\n")
    x = load_settings(p)["x"]
    plant = load_plant_params()
    assert x.temp_initial == 45.0 and x.cold
    assert tuple(x.initial_state(plant)) == (0.25 * plant.flywheel.energy_max_j, 2, 45.0)


@pytest.mark.parametrize("row, message", [
    ("{powertrain: diesel, mode_initial: 3, rotor_energy_fraction_initial: 0.0, temp_initial: ambient}",
     r"x\.powertrain: unknown value 'diesel'"),
    ("{powertrain: hybrid, mode_initial: 4, rotor_energy_fraction_initial: 0.0, temp_initial: ambient}",
     r"x\.mode_initial: must be 1, 2 or 3"),
    ("{powertrain: conventional, mode_initial: 1, rotor_energy_fraction_initial: 0.0, temp_initial: ambient}",
     r"x\.mode_initial: the conventional car has mode 3 only"),
    ("{powertrain: hybrid, mode_initial: 3, rotor_energy_fraction_initial: 1.5, temp_initial: ambient}",
     r"x\.rotor_energy_fraction_initial: must be <= 1\.0"),
    ("{powertrain: hybrid, mode_initial: 3, rotor_energy_fraction_initial: 0.0, temp_initial: warm}",
     r"x\.temp_initial: 'ambient', 'operating' or degC"),
    ("{powertrain: hybrid, mode_initial: 3, rotor_energy_fraction_initial: 0.0}", r"x\.temp_initial: missing key"),
    ("{powertrain: hybrid, mode_initial: 3, rotor_energy_fraction_initial: 0.0, temp_initial: ambient, extra: 1}",
     r"x\.extra: unknown key"),
    ("[1, 2]", r"x: expected a mapping"),
])
def test_a_bad_row_names_the_file_the_setting_and_the_key(tmp_path: Path, row: str, message: str):
    p = tmp_path / "s.yaml"
    p.write_text(f"x: {row}\n")
    with pytest.raises(ParameterError, match=message) as err:
        load_settings(p)
    assert str(p) in str(err.value)


def test_unknown_setting_lists_the_known_ones():
    with pytest.raises(SettingError, match="unknown setting 'lukewarm'; known: conventional-cold, "):
        get_setting("lukewarm")
    assert get_setting("hybrid-warm", DEFAULT_SETTINGS_FILE).rotor_energy_fraction_initial == 0.5
