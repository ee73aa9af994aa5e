"""Validated, frozen parameter dataclasses loaded from ``params/*.yaml``.

Every physical parameter of the plant lives in a YAML file with its unit in the key. The
loader rejects unknown or missing keys, wrong types, out-of-range values and non-monotonic
tables, naming the file and the dotted key. Nothing in the physics has a hidden default.
The generic section loader (``field_spec``, ``load_sections``, ``read_yaml``) is
:mod:`mhems.config`; the folders are :mod:`mhems.paths`.

Example
-------
>>> from mhems.params import load_plant_params
>>> p = load_plant_params()                       # params/plant.yaml
>>> p.vehicle.mass_hybrid_kg
1120.0
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import typing
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from mhems.config import check_sections, field_spec, load_sections, read_yaml
from mhems.errors import ParameterError, short_repr
from mhems.paths import PARAMS_DIR
from mhems.textfiles import read_text_file

DEFAULT_PLANT_FILE = PARAMS_DIR / "plant.yaml"
RPM = 2.0 * math.pi / 60.0  # rad/s per rpm


@dataclass(frozen=True)
class VehicleParams:
    mass_hybrid_kg: float = field_spec("kg", gt=0)
    flywheel_system_mass_kg: float = field_spec("kg", ge=0)
    rotating_mass_factor: float = field_spec("-", ge=1.0, le=2.0)
    drag_area_m2: float = field_spec("m2", ge=0)
    rolling_coefficient: float = field_spec("-", ge=0, lt=1)
    air_density_kg_m3: float = field_spec("kg/m3", gt=0)
    wheel_radius_m: float = field_spec("m", gt=0)
    gravity_m_s2: float = field_spec("m/s2", gt=0)
    final_drive_ratio: float = field_spec("-", gt=0)
    final_drive_efficiency: float = field_spec("-", gt=0, le=1)


@dataclass(frozen=True)
class CvtParams:
    ratio_min: float = field_spec("-", gt=0)
    ratio_max: float = field_spec("-", gt=0)
    drag_torque_nm: float = field_spec("N m", ge=0)
    load_loss_fraction: float = field_spec("-", ge=0, lt=1)
    ratio_loss_factor: float = field_spec("-", ge=0)


@dataclass(frozen=True)
class EngineParams:
    fuel_model: str = field_spec(choices=("willans", "map"))
    fuel_map_csv: str | None = field_spec()
    displacement_m3: float = field_spec("m3", gt=0)
    willans_efficiency: float = field_spec("-", gt=0, le=1)
    friction_mean_pressure_pa: float = field_spec("Pa", ge=0)
    idle_speed_rpm: float = field_spec("rpm", gt=0)
    min_load_speed_rpm: float = field_spec("rpm", gt=0)
    max_speed_rpm: float = field_spec("rpm", gt=0)
    max_torque_speed_rpm: tuple[float, ...] = field_spec("rpm", gt=0, increasing=True)
    max_torque_nm: tuple[float, ...] = field_spec("N m", gt=0)
    lower_heating_value_j_kg: float = field_spec("J/kg", gt=0)
    fuel_density_kg_l: float = field_spec("kg/l", gt=0)
    inertia_kg_m2: float = field_spec("kg m2", ge=0)
    start_speed_rpm: float = field_spec("rpm", ge=0)
    start_fuel_efficiency: float = field_spec("-", gt=0, le=1)
    restart_source: str = field_spec(choices=("flywheel", "starter"))
    restart_margin_j: float = field_spec("J", ge=0)
    operating_point_candidates: int = field_spec("-", ge=4, le=256)

    @property
    def friction_torque_nm(self) -> float:
        """Willans friction torque p_me0 V_d / (4 pi) of a four-stroke engine [N m]."""
        return self.friction_mean_pressure_pa * self.displacement_m3 / (4.0 * math.pi)

    @property
    def start_energy_j(self) -> float:
        """Engine start energy 0.5 J_e w_start^2 [J]."""
        return 0.5 * self.inertia_kg_m2 * (self.start_speed_rpm * RPM) ** 2

    @property
    def restart_energy_j(self) -> float:
        """Rotor energy that mode 1 (engine off) needs with ``restart_source: flywheel``:
        the start work plus the margin [J]."""
        return self.start_energy_j + self.restart_margin_j


@dataclass(frozen=True)
class FlywheelParams:
    energy_max_j: float = field_spec("J", gt=0)
    speed_max_rpm: float = field_spec("rpm", gt=0)
    spin_loss_linear_w_s_rad: float = field_spec("W s/rad", ge=0)
    spin_loss_quadratic_w_s2_rad2: float = field_spec("W s2/rad2", ge=0)
    gear_ratio: float = field_spec("-", gt=0)

    @property
    def inertia_kg_m2(self) -> float:
        """Rotor inertia from E_max = 0.5 J w_max^2 [kg m2]."""
        return 2.0 * self.energy_max_j / (self.speed_max_rpm * RPM) ** 2


@dataclass(frozen=True)
class ThermalParams:
    temp_ambient_c: float = field_spec("degC", source="Table I")
    temp_operating_c: float = field_spec("degC", source="Table I")
    mass_kg: float = field_spec("kg", gt=0, source="Table I")
    area_m2: float = field_spec("m2", ge=0, source="Table I")
    heat_transfer_w_m2k: float = field_spec("W/m2K", ge=0, source="Table I")
    specific_heat_j_kgk: float = field_spec("J/kgK", gt=0, source="Table I")
    heating_coefficient: float = field_spec("-", gt=0, le=1, source="Table I")
    fuel_coeff1_per_kk: float = field_spec("1/kK", ge=0, source="Table I")
    fuel_coeff2_per_kk: float = field_spec("1/kK", source="Table I")
    cvt_coeff1_per_kk: float = field_spec("1/kK", ge=0, source="Table I")
    cvt_coeff2_per_kk: float = field_spec("1/kK", source="Table I")
    exhaust_fraction_base: float = field_spec("-", ge=0, lt=1, source="Table I")
    exhaust_fraction_slope_s_rad: float = field_spec("s/rad", ge=0, source="Table I, read as 0.20 s/krad")

    @property
    def heat_capacity_j_k(self) -> float:
        """Lumped heat capacity C_p = m_p c_p c_h [J/K]."""
        return self.mass_kg * self.specific_heat_j_kgk * self.heating_coefficient


#: Longest minimum dwell time [s]: its lock must fit the uint8 state code (mhems.model.comfort).
DWELL_MAX_S = 60.0


@dataclass(frozen=True)
class ModeParams:
    """Comfort constraints on the driving modes (paper Sec. III; docs/MODEL.md).

    ``switch_penalty_g[phi_pre - 1][phi - 1]``: fuel-equivalent cost of a switch [g]
    (``.inf`` forbids it). ``engine_on_min_s`` / ``engine_off_min_s``: once started (left
    mode 1) the engine stays on, once stopped (entered mode 1) it stays off, for at least
    this long [s] (0: no constraint). ``mode1_speed_max_kmh``: no flywheel driving above
    this step-mean speed; ``switch_accel_max_m_s2``: no mode switch while the car
    accelerates harder than this (``.inf`` or null: no rule). ``flywheel_engage_min_j``: the
    flywheel clutch engages the rotor for driving (a switch from mode 3 to mode 1 or 2) only
    while the rotor holds at least this energy at the start of the step [J] (0: no rule;
    assumed, to match the paper's Fig. 7).
    """

    switch_penalty_g: tuple[tuple[float, ...], ...] = field_spec("g", ge=0)
    engine_on_min_s: float = field_spec("s", ge=0, le=DWELL_MAX_S)
    engine_off_min_s: float = field_spec("s", ge=0, le=DWELL_MAX_S)
    mode1_speed_max_kmh: float | None = field_spec("km/h", ge=0, allow_inf=True)
    switch_accel_max_m_s2: float | None = field_spec("m/s2", ge=0, allow_inf=True)
    flywheel_engage_min_j: float = field_spec("J", ge=0, source="assumed, to match the paper's Fig. 7")


@dataclass(frozen=True)
class SimulationParams:
    time_step_s: float = field_spec("s", gt=0)


@dataclass(frozen=True)
class PlantParams:
    """Every parameter of the plant; ``powertrain`` is set by the setting, not the file."""

    vehicle: VehicleParams
    cvt: CvtParams
    engine: EngineParams
    flywheel: FlywheelParams
    thermal: ThermalParams
    modes: ModeParams
    simulation: SimulationParams
    source: str = ""
    fuel_map: tuple[tuple[float, ...], tuple[float, ...], tuple[tuple[float, ...], ...]] | None = None
    powertrain: str = "hybrid"

    def with_powertrain(self, powertrain: str) -> "PlantParams":
        """Return a copy for the ``hybrid`` or ``conventional`` powertrain."""
        if powertrain not in POWERTRAINS:
            raise ParameterError(f"unknown powertrain {powertrain!r}; expected one of {POWERTRAINS}")
        return dataclasses.replace(self, powertrain=powertrain)

    @property
    def mass_kg(self) -> float:
        """Vehicle mass of this powertrain (the conventional car has no flywheel system)."""
        m = self.vehicle.mass_hybrid_kg
        return m if self.powertrain == "hybrid" else m - self.vehicle.flywheel_system_mass_kg

    @functools.cached_property
    def sha256(self) -> str:
        """Hash of every physical value (file path and powertrain excluded)."""
        d = dataclasses.asdict(self)
        d.pop("source")
        d.pop("powertrain")
        # keys added after files were hashed are left out at their neutral value: a policy,
        # strategy or cache entry made before the key existed describes the same plant
        for section, key in NEUTRAL_WHEN_ZERO:
            if d[section][key] == 0.0:
                del d[section][key]
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


#: Parameters left out of ``PlantParams.sha256`` while they are 0 (their neutral value: the
#: rule is off), so that the hash of every file made before they existed stays valid.
NEUTRAL_WHEN_ZERO = (("modes", "flywheel_engage_min_j"),)

#: Absolute zero [degC]: no temperature of the model may be at or below it.
ABSOLUTE_ZERO_C = -273.15
#: Plausible temperatures of the powertrain and its surroundings [degC]: the coldest and the
#: hottest air a car starts in (-60 .. 60 degC) up to an engine's coolant limit (150 degC).
TEMP_RANGE_C = (-60.0, 150.0)

#: Plausible ranges of the plant's parameters, checked at load after the sign and type rules
#: of each field (``field_spec``): "section.key" -> (lowest, highest), both inclusive (a list
#: is checked item by item; ``.inf`` where a key allows it is not checked). A value outside
#: is not a car: 1e308 kg, a 1 TJ flywheel, a 5 m wheel. The bounds are wide on purpose:
#: from a 100 kg quadricycle to a 10 t van, from a 1 kJ to a 10 MJ flywheel.
PLAUSIBLE: dict[str, tuple[float, float]] = {
    "vehicle.mass_hybrid_kg": (100.0, 10_000.0),
    "vehicle.flywheel_system_mass_kg": (0.0, 1_000.0),
    "vehicle.drag_area_m2": (0.0, 10.0),
    "vehicle.rolling_coefficient": (0.0, 0.1),
    "vehicle.air_density_kg_m3": (0.5, 2.0),
    "vehicle.wheel_radius_m": (0.1, 1.5),
    "vehicle.gravity_m_s2": (9.0, 10.5),
    "vehicle.final_drive_ratio": (0.5, 20.0),
    "cvt.ratio_min": (0.05, 20.0),
    "cvt.ratio_max": (0.05, 20.0),
    "cvt.drag_torque_nm": (0.0, 100.0),
    "cvt.ratio_loss_factor": (0.0, 10.0),
    "engine.displacement_m3": (1e-4, 0.02),
    "engine.friction_mean_pressure_pa": (0.0, 1e6),
    "engine.idle_speed_rpm": (100.0, 3_000.0),
    "engine.min_load_speed_rpm": (100.0, 5_000.0),
    "engine.max_speed_rpm": (1_000.0, 20_000.0),
    "engine.max_torque_speed_rpm": (100.0, 20_000.0),
    "engine.max_torque_nm": (1.0, 5_000.0),
    "engine.lower_heating_value_j_kg": (1e7, 1.5e8),
    "engine.fuel_density_kg_l": (0.05, 1.5),
    "engine.inertia_kg_m2": (0.0, 10.0),
    "engine.start_speed_rpm": (0.0, 3_000.0),
    "engine.restart_margin_j": (0.0, 1e6),
    "flywheel.energy_max_j": (1e3, 1e7),
    "flywheel.speed_max_rpm": (100.0, 1e5),
    "flywheel.spin_loss_linear_w_s_rad": (0.0, 100.0),
    "flywheel.spin_loss_quadratic_w_s2_rad2": (0.0, 1.0),
    "flywheel.gear_ratio": (0.01, 100.0),
    "thermal.temp_ambient_c": TEMP_RANGE_C,
    "thermal.temp_operating_c": TEMP_RANGE_C,
    "thermal.mass_kg": (1.0, 5_000.0),
    "thermal.area_m2": (0.0, 100.0),
    "thermal.heat_transfer_w_m2k": (0.0, 1e4),
    "thermal.specific_heat_j_kgk": (100.0, 5_000.0),
    "thermal.fuel_coeff1_per_kk": (0.0, 1e3),
    "thermal.fuel_coeff2_per_kk": (-1e3, 1e3),
    "thermal.cvt_coeff1_per_kk": (0.0, 1e3),
    "thermal.cvt_coeff2_per_kk": (-1e3, 1e3),
    "thermal.exhaust_fraction_slope_s_rad": (0.0, 0.01),
    "modes.switch_penalty_g": (0.0, 1e4),
    "modes.mode1_speed_max_kmh": (0.0, 250.0),
    "modes.switch_accel_max_m_s2": (0.0, 10.0),
    "simulation.time_step_s": (1e-3, 10.0),
}


def check_plausible(where: str | Path, sections: typing.Mapping[str, Any]) -> None:
    """Check the loaded sections against :data:`PLAUSIBLE` (and temperatures against
    absolute zero).

    Raises
    ------
    ParameterError
        ``"<where>: <section>.<key>: ..."`` with the value and the plausible range.
    """
    for dotted, (lo, hi) in PLAUSIBLE.items():
        name, _, key = dotted.partition(".")
        value = getattr(sections[name], key)
        items = value if isinstance(value, tuple) else (value,)
        flat = [x for row in items for x in (row if isinstance(row, tuple) else (row,))]
        for x in flat:
            if x is None or x == math.inf:  # "no rule" / a forbidden switch, where the field allows it
                continue
            if key.endswith("_c") and x <= ABSOLUTE_ZERO_C:
                raise ParameterError(f"{where}: {dotted}: {x!r} degC is at or below absolute zero "
                                     f"({ABSOLUTE_ZERO_C} degC)")
            if not lo <= x <= hi:
                raise ParameterError(f"{where}: {dotted}: {x!r} is outside the plausible range {lo:g} .. {hi:g} "
                                     f"(mhems.params.PLAUSIBLE)")


POWERTRAINS = ("hybrid", "conventional")
SECTIONS: dict[str, type] = {
    "vehicle": VehicleParams, "cvt": CvtParams, "engine": EngineParams,
    "flywheel": FlywheelParams, "thermal": ThermalParams, "modes": ModeParams,
    "simulation": SimulationParams,
}


class PackedParams(typing.NamedTuple):
    scalars: np.ndarray
    torque_speed_rad_s: np.ndarray
    torque_max_nm: np.ndarray
    map_speed_rad_s: np.ndarray
    map_torque_nm: np.ndarray
    map_fuel_w: np.ndarray
    switch_penalty_g: np.ndarray


def load_fuel_map(path: Path) -> tuple[tuple[float, ...], tuple[float, ...], tuple[tuple[float, ...], ...]]:
    """Load a tabulated nominal fuel map (CSV, long form on a full rectangular grid).

    Header ``speed_rpm,torque_nm,fuel_power_w``; one row per grid point. Returns the speed
    axis [rad/s], the torque axis [N m] and the fuel power grid [W] (speed x torque).

    Raises
    ------
    ParameterError
        If the file is missing, not UTF-8 (a byte-order mark is accepted), malformed, not a
        full grid, has a grid point twice, or has negative/non-finite values.
    """
    lines = read_text_file(path, what="fuel map", error=ParameterError).splitlines()
    if not lines or [h.strip() for h in lines[0].split(",")] != ["speed_rpm", "torque_nm", "fuel_power_w"]:
        got = short_repr(lines[0]) if lines else "(empty file)"
        raise ParameterError(f"{path}:1: header must be 'speed_rpm,torque_nm,fuel_power_w', got {got}")
    table: dict[tuple[float, float], float] = {}
    first_line: dict[tuple[float, float], int] = {}
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        parts = line.split(",")
        try:
            s, t, f = (float(p) for p in parts)
        except ValueError:
            raise ParameterError(f"{path}:{n}: expected three numbers, got {short_repr(line)}") from None
        if not all(math.isfinite(x) for x in (s, t, f)) or s <= 0 or t < 0 or f < 0:
            raise ParameterError(f"{path}:{n}: values must be finite, speed > 0, torque and fuel >= 0")
        if (s, t) in table:
            raise ParameterError(f"{path}:{n}: duplicate grid point speed_rpm={s:g}, torque_nm={t:g} "
                                 f"(first on line {first_line[(s, t)]})")
        table[(s, t)] = f
        first_line[(s, t)] = n
    speeds = sorted({k[0] for k in table})
    torques = sorted({k[1] for k in table})
    if len(speeds) < 2 or len(torques) < 2 or len(table) != len(speeds) * len(torques):
        raise ParameterError(f"{path}: fuel map must be a full speed x torque grid with >= 2 points per axis")
    grid = tuple(tuple(table[(s, t)] for t in torques) for s in speeds)
    return tuple(s * RPM for s in speeds), tuple(torques), grid


ParamsPaths = typing.Union[str, os.PathLike, typing.Sequence[typing.Union[str, os.PathLike]], None]

#: Top-level key of an overlay file that documents where its values came from (not a parameter).
PROVENANCE_KEY = "provenance"


def _merge_overlay(base: dict, raw: Any, path: Path, origin: dict[str, Path]) -> None:
    """Merge an overlay's ``section: {key: value}`` into ``base`` (later wins), checking names."""
    if not isinstance(raw, dict):
        raise ParameterError(f"{path}: expected a mapping of sections {list(SECTIONS)}")
    for name, sec in raw.items():
        if name == PROVENANCE_KEY:
            continue
        if name not in SECTIONS:
            raise ParameterError(f"{path}: {name}: unknown section (known: {', '.join(SECTIONS)})")
        if not isinstance(sec, dict):
            raise ParameterError(f"{path}: {name}: expected a mapping, got {type(sec).__name__}")
        known = [f.name for f in fields(SECTIONS[name])]
        for key, value in sec.items():
            if key not in known:
                raise ParameterError(f"{path}: {name}.{key}: unknown key (known: {', '.join(known)})")
            base.setdefault(name, {})[key] = value
            origin[f"{name}.{key}"] = path


def apply_overrides(raw: dict, overrides: typing.Mapping[str, Any], where: str = "override") -> None:
    """Set dotted keys (``flywheel.energy_max_j``) of a raw parameter mapping in place.

    Raises
    ------
    ParameterError
        Naming the dotted key if its section or key does not exist.
    """
    for dotted, value in overrides.items():
        name, _, key = str(dotted).partition(".")
        if name not in SECTIONS:
            raise ParameterError(f"{where}: {dotted}: unknown section {name!r} (known: {', '.join(SECTIONS)})")
        known = [f.name for f in fields(SECTIONS[name])]
        if key not in known:
            raise ParameterError(f"{where}: {dotted}: unknown key (known in {name}: {', '.join(known)})")
        raw.setdefault(name, {})[key] = value


def load_plant_params(path: ParamsPaths = None, *,
                      overrides: typing.Mapping[str, Any] | None = None) -> PlantParams:
    """Load and validate a plant parameter file, optionally with overlays and overrides.

    Parameters
    ----------
    path
        YAML file; ``params/plant.yaml`` of the repository when omitted. A sequence of
        files is a complete file followed by overlays (only the keys they change, plus an
        optional ``provenance`` block that is not a parameter); later files win.
    overrides
        Dotted keys -> values applied after every file (``{"flywheel.energy_max_j": 3e5}``).

    Returns
    -------
    PlantParams
        Frozen parameters with ``powertrain='hybrid'`` (use ``with_powertrain``). The merged
        result is validated as one file would be.

    Raises
    ------
    ParameterError
        Naming the file and the dotted key of the first problem found.
    """
    if path is None:
        paths = [DEFAULT_PLANT_FILE]
    elif isinstance(path, (str, os.PathLike)):
        paths = [Path(path)]
    else:
        paths = [Path(p) for p in path] or [DEFAULT_PLANT_FILE]
    first = paths[0]
    raw = read_yaml(first)
    hint = " (an overlay goes after a complete file: --params plant.yaml --params overlay.yaml)" \
        if isinstance(raw, dict) and (PROVENANCE_KEY in raw or len(raw) < len(SECTIONS)) else ""
    check_sections(first, raw, SECTIONS, missing_hint=hint)
    raw = {name: dict(sec) if isinstance(sec, dict) else sec for name, sec in raw.items()}
    origin: dict[str, Path] = {}
    for p in paths[1:]:
        _merge_overlay(raw, read_yaml(p), p, origin)
    label = " + ".join(str(p) for p in paths)
    if overrides:
        apply_overrides(raw, overrides)
        label += " + overrides"
    where = Path(label)
    sec = load_sections(where, raw, SECTIONS)
    _check_cross(where, sec)  # first: its messages are the more specific ones (c_x2 of Table I)
    check_plausible(where, sec)
    fuel_map = None
    eng: EngineParams = sec["engine"]
    if eng.fuel_model == "map":
        if not eng.fuel_map_csv:
            raise ParameterError(f"{label}: engine.fuel_map_csv: required when engine.fuel_model is 'map'")
        base_dir = origin.get("engine.fuel_map_csv", first).parent  # relative to the file that set it
        fuel_map = load_fuel_map((base_dir / eng.fuel_map_csv).resolve())
    return PlantParams(**sec, source=label, fuel_map=fuel_map)


def _check_cross(path: Path, s: dict[str, Any]) -> None:
    """Relations between keys that one field alone cannot check."""
    cvt: CvtParams = s["cvt"]
    eng: EngineParams = s["engine"]
    th: ThermalParams = s["thermal"]
    if cvt.ratio_max <= cvt.ratio_min:
        raise ParameterError(f"{path}: cvt.ratio_max: must be > cvt.ratio_min ({cvt.ratio_min})")
    if not eng.idle_speed_rpm <= eng.min_load_speed_rpm < eng.max_speed_rpm:
        raise ParameterError(f"{path}: engine.min_load_speed_rpm: need idle <= min_load < max speed")
    if len(eng.max_torque_nm) != len(eng.max_torque_speed_rpm):
        raise ParameterError(f"{path}: engine.max_torque_nm: length must equal engine.max_torque_speed_rpm")
    if eng.max_torque_speed_rpm[0] > eng.min_load_speed_rpm or eng.max_torque_speed_rpm[-1] < eng.max_speed_rpm:
        raise ParameterError(f"{path}: engine.max_torque_speed_rpm: must cover min_load_speed_rpm..max_speed_rpm")
    if th.temp_operating_c <= th.temp_ambient_c:
        raise ParameterError(f"{path}: thermal.temp_operating_c: must be > thermal.temp_ambient_c")
    w_max = eng.max_speed_rpm * RPM
    frac = th.exhaust_fraction_base - th.exhaust_fraction_slope_s_rad * w_max
    if frac <= 0:
        raise ParameterError(
            f"{path}: thermal.exhaust_fraction_slope_s_rad: exhaust fraction c_x1 - c_x2 w_e = {frac:.3f} "
            f"at max engine speed; must stay > 0 (Table I's '20 s/krad' read as 0.02 s/rad fails here)")
    pen = s["modes"].switch_penalty_g
    if len(pen) != 3 or any(len(r) != 3 for r in pen):
        raise ParameterError(f"{path}: modes.switch_penalty_g: must be a 3 x 3 table (rows phi_pre, cols phi)")
    dt = s["simulation"].time_step_s
    for key in ("engine_on_min_s", "engine_off_min_s"):
        n = math.ceil(getattr(s["modes"], key) / dt - 1e-9)
        if 3 * n > 255:  # the lock is carried in a uint8 state code (mhems.model.comfort)
            raise ParameterError(f"{path}: modes.{key}: at most 85 steps of simulation.time_step_s ({dt:g} s)")
