"""Simulation settings of the paper's Table II: powertrain, initial state, mode space."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mhems.errors import SettingError, short_repr
from mhems.model.plant import State
from mhems.config import field_spec, load_section, read_yaml
from mhems.errors import ParameterError
from mhems.params import POWERTRAINS, TEMP_RANGE_C, PlantParams
from mhems.paths import PARAMS_DIR

DEFAULT_SETTINGS_FILE = PARAMS_DIR / "settings.yaml"


@dataclass(frozen=True)
class Setting:
    """One row of Table II."""

    name: str
    powertrain: str
    mode_initial: int
    rotor_energy_fraction_initial: float
    temp_initial: str | float

    @property
    def modes(self) -> tuple[int, ...]:
        """Admissible modes: 1..3 for the hybrid, engine driving only for the conventional car."""
        return (1, 2, 3) if self.powertrain == "hybrid" else (3,)

    @property
    def cold(self) -> bool:
        return self.temp_initial != "operating"

    def plant(self, params: PlantParams) -> PlantParams:
        """``params`` for this setting's powertrain."""
        return params.with_powertrain(self.powertrain)

    def initial_state(self, params: PlantParams) -> State:
        """x(0) = (E_r, phi_pre, theta_p) of this setting."""
        th = params.thermal
        if self.temp_initial == "ambient":
            temp = th.temp_ambient_c
        elif self.temp_initial == "operating":
            temp = th.temp_operating_c
        else:
            temp = float(self.temp_initial)
        e = self.rotor_energy_fraction_initial * params.flywheel.energy_max_j if self.powertrain == "hybrid" else 0.0
        return State(e, self.mode_initial, temp)


def load_settings(path: str | os.PathLike | None = None) -> dict[str, Setting]:
    """Load and validate the settings file (default ``params/settings.yaml``).

    Raises
    ------
    ParameterError
        Naming the file and key of a wrong or missing value.
    """
    path = Path(path) if path is not None else DEFAULT_SETTINGS_FILE
    raw = read_yaml(path)
    if not isinstance(raw, dict) or not raw:
        raise ParameterError(f"{path}: expected a mapping of setting names")
    return {str(name): parse_setting(name, row, str(path)) for name, row in raw.items()}


@dataclass(frozen=True)
class _SettingRow:
    """One mapping of ``params/settings.yaml`` (checked by ``mhems.config.load_section``)."""

    powertrain: str = field_spec("-", choices=POWERTRAINS)
    mode_initial: int = field_spec("-", ge=1, le=3)
    rotor_energy_fraction_initial: float = field_spec("-", ge=0.0, le=1.0)
    #: "ambient", "operating" or a temperature [degC]
    temp_initial: Any = field_spec("degC")


def parse_setting(name: str, row: object, where: str) -> Setting:
    """Validate one setting's mapping (as in ``params/settings.yaml``) and build it.

    Raises
    ------
    ParameterError
        Naming ``where``, the setting and the key of a wrong or missing value.
    """
    if isinstance(row, dict) and isinstance(row.get("mode_initial"), int) and row["mode_initial"] not in (1, 2, 3) \
            and not isinstance(row["mode_initial"], bool):
        raise ParameterError(f"{where}: {name}.mode_initial: must be 1, 2 or 3, got {short_repr(row['mode_initial'])}")
    r = load_section(where, str(name), _SettingRow, row)
    if r.powertrain == "conventional" and r.mode_initial != 3:
        raise ParameterError(f"{where}: {name}.mode_initial: the conventional car has mode 3 only")
    t = r.temp_initial
    if not (t in ("ambient", "operating") or (isinstance(t, (int, float)) and not isinstance(t, bool)
                                               and TEMP_RANGE_C[0] <= t <= TEMP_RANGE_C[1])):
        raise ParameterError(f"{where}: {name}.temp_initial: 'ambient', 'operating' or degC (a number in "
                             f"{TEMP_RANGE_C[0]:g} .. {TEMP_RANGE_C[1]:g}, mhems.params.TEMP_RANGE_C), "
                             f"got {short_repr(t)}")
    return Setting(str(name), r.powertrain, r.mode_initial, r.rotor_energy_fraction_initial,
                   t if isinstance(t, str) else float(t))


def get_setting(name: str, path: str | os.PathLike | None = None) -> Setting:
    """The setting called ``name``.

    Raises
    ------
    SettingError
        If there is no such setting (the message lists the known ones).
    """
    settings = load_settings(path)
    if name not in settings:
        raise SettingError(f"unknown setting {name!r}; known: {', '.join(settings)}")
    return settings[name]
