"""The DP problem: cycle, setting, plant parameters, grids, and whether theta is a state.

``DPGrids`` holds the three grid axes (rotor energy, powertrain temperature, power split);
``load_dp_grids`` reads them from ``params/dp.yaml`` and validates them the way
``mhems.params`` validates the plant (errors name the file and the key). ``DPProblem``
puts a cycle, a Table II setting, the plant parameters and the grids together and derives
what the solver needs: the state axes, the control list and the initial state.

State space per stage: rotor energy grid x phi_pre codes (exact) x temperature grid. The
phi_pre codes are the previous mode 1, 2, 3 and, with minimum engine-on / engine-off times
(``modes.engine_on_min_s``, ``engine_off_min_s``), the same modes with a dwell lock
(``mhems.model.comfort``). The conventional car has a one-point energy grid (E_r = 0) and
phi_pre = 3 only; without theta as a state the temperature axis is the single point
theta_op (the warm model).
Controls: mode 1 (sigma irrelevant), mode 2 x every sigma of the grid, mode 3; the
conventional car has mode 3 only.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from mhems.cycles import Cycle, check_time_step
from mhems.errors import MhemsError, ParameterError
from mhems.model import comfort
from mhems.model.classes import ClassTables, class_tables
from mhems.model.plant import State
from mhems.config import field_spec, load_sections, read_yaml
from mhems.params import PlantParams
from mhems.paths import PARAMS_DIR
from mhems.policy import NO_CONTROL  # uint8 control index: "no feasible control" in the map
from mhems.settings import Setting
from mhems_offline.errors import ProblemError

DEFAULT_DP_FILE = PARAMS_DIR / "dp.yaml"


@dataclass(frozen=True)
class GridParams:
    """The ``grids`` section of ``params/dp.yaml``: range and step of each axis."""

    rotor_energy_min_j: float = field_spec("J", ge=0.0)
    rotor_energy_max_j: float = field_spec("J", ge=0.0)
    rotor_energy_step_j: float = field_spec("J", gt=0.0)
    temp_min_c: float = field_spec("degC")
    temp_max_c: float = field_spec("degC")
    temp_step_k: float = field_spec("K", gt=0.0)
    sigma_min: float = field_spec("-", ge=0.0, le=1.0)
    sigma_max: float = field_spec("-", ge=0.0, le=1.0)
    sigma_step: float = field_spec("-", gt=0.0)


def _uniform_axis(where: str, lo: float, hi: float, step: float) -> np.ndarray:
    """lo, lo + step, ..., hi; (hi - lo) must be a whole number of steps."""
    if hi < lo:
        raise ParameterError(f"{where}: maximum {hi!r} is below the minimum {lo!r}")
    n = (hi - lo) / step
    if abs(n - round(n)) > 1e-9 * max(1.0, n):
        raise ParameterError(f"{where}: range {lo!r}..{hi!r} is not a whole number of steps of {step!r}")
    n = int(round(n))
    if n + 1 > 100_000:
        raise ParameterError(f"{where}: {n + 1} grid points is more than 100000")
    axis = lo + step * np.arange(n + 1, dtype=np.float64)
    axis[-1] = hi
    return axis


@dataclass(frozen=True, eq=False)
class DPGrids:
    """Grid axes of the DP (strictly increasing float64 arrays).

    Attributes
    ----------
    energy_j : ndarray
        Rotor-energy grid [J] (the conventional car uses the single point 0 instead).
    temp_c : ndarray
        Powertrain-temperature grid [degC] (without theta: the single point theta_op).
    sigma : ndarray
        Power-split values [-] of mode 2, each one control.
    source : str
        Where the grids came from (file or "code").
    """

    energy_j: np.ndarray
    temp_c: np.ndarray
    sigma: np.ndarray
    source: str = "code"

    def __post_init__(self) -> None:
        for name in ("energy_j", "temp_c", "sigma"):
            a = np.array(getattr(self, name), dtype=np.float64).ravel()
            if a.size < 1 or not np.all(np.isfinite(a)):
                raise ProblemError(f"grid {name}: must be a non-empty array of finite numbers")
            if np.any(np.diff(a) <= 0.0):
                raise ProblemError(f"grid {name}: must be strictly increasing")
            a.flags.writeable = False
            object.__setattr__(self, name, a)
        if self.sigma[0] < 0.0 or self.sigma[-1] > 1.0:
            raise ProblemError(f"grid sigma: values must lie in [0, 1], got {self.sigma[0]}..{self.sigma[-1]}")

    @classmethod
    def from_steps(cls, energy_step_j: float, temp_step_k: float, sigma_step: float,
                   *, energy_max_j: float, temp_min_c: float, temp_max_c: float,
                   energy_min_j: float = 0.0, sigma_min: float = 0.0, sigma_max: float = 1.0,
                   source: str = "code") -> "DPGrids":
        """Uniform grids from ranges and steps (the ranges of a plant: E_r 0..E_max, theta
        from the ambient to theta_op; ``load_dp_grids`` takes them from ``params/``).

        Raises
        ------
        ParameterError
            If a range is not a whole number of steps or a step is not positive.
        """
        for name, v in (("energy_step_j", energy_step_j), ("temp_step_k", temp_step_k),
                        ("sigma_step", sigma_step)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"grid {name}: must be a positive number, got {v!r}")
        return cls(_uniform_axis(f"{source}: rotor energy grid", energy_min_j, energy_max_j, energy_step_j),
                   _uniform_axis(f"{source}: temperature grid", temp_min_c, temp_max_c, temp_step_k),
                   _uniform_axis(f"{source}: sigma grid", sigma_min, sigma_max, sigma_step), source)

    def with_steps(self, energy_step_j: float | None = None, temp_step_k: float | None = None,
                   sigma_step: float | None = None) -> "DPGrids":
        """Same ranges, other steps (``None`` keeps an axis)."""
        def axis(a: np.ndarray, step: float | None, name: str) -> np.ndarray:
            if step is None:
                return a
            if not (isinstance(step, (int, float)) and math.isfinite(step) and step > 0):
                raise ParameterError(f"grid {name}: must be a positive number, got {step!r}")
            return _uniform_axis(f"grid {name}", float(a[0]), float(a[-1]), float(step))
        return DPGrids(axis(self.energy_j, energy_step_j, "energy_step_j"),
                       axis(self.temp_c, temp_step_k, "temp_step_k"),
                       axis(self.sigma, sigma_step, "sigma_step"), self.source)

    @staticmethod
    def axis_dict(a: np.ndarray) -> dict[str, Any]:
        """{min, max, step, n} of a uniform axis, else {values}."""
        a = np.asarray(a)
        if a.size == 1:
            return {"min": float(a[0]), "max": float(a[0]), "step": None, "n": 1}
        d = np.diff(a)
        if np.allclose(d, d[0], rtol=1e-9, atol=0.0):
            return {"min": float(a[0]), "max": float(a[-1]), "step": float(d[0]), "n": int(a.size)}
        return {"values": [float(x) for x in a], "n": int(a.size)}

    def to_dict(self) -> dict[str, Any]:
        return {"energy_j": self.axis_dict(self.energy_j), "temp_c": self.axis_dict(self.temp_c),
                "sigma": self.axis_dict(self.sigma)}


def load_dp_grids(path: str | os.PathLike | None = None) -> DPGrids:
    """Load and validate the DP grids (default ``params/dp.yaml``).

    Raises
    ------
    ParameterError
        Naming the file and the dotted key of the first problem found.
    """
    path = Path(path) if path is not None else DEFAULT_DP_FILE
    g = load_sections(path, read_yaml(path), {"grids": GridParams})["grids"]
    return DPGrids(
        _uniform_axis(f"{path}: grids.rotor_energy_step_j", g.rotor_energy_min_j, g.rotor_energy_max_j,
                      g.rotor_energy_step_j),
        _uniform_axis(f"{path}: grids.temp_step_k", g.temp_min_c, g.temp_max_c, g.temp_step_k),
        _uniform_axis(f"{path}: grids.sigma_step", g.sigma_min, g.sigma_max, g.sigma_step),
        str(path),
    )


@dataclass(frozen=True, eq=False)
class DPProblem:
    """One DP: a cycle, a Table II setting, plant parameters, grids, theta as a state or not.

    Parameters
    ----------
    cycle : Cycle
        The driving cycle (``mhems.cycles.load_cycle``; ``.window`` for short problems).
    setting : Setting
        Table II setting: powertrain, initial state and mode space.
    params : PlantParams
        Plant parameters (any powertrain; the setting's is applied).
    grids : DPGrids
        Grid axes (``load_dp_grids()`` for the defaults).
    with_theta : bool
        True: theta_p is a DP state. False: the warm model (theta fixed at theta_op, mu = 1)
        is solved over (E_r, phi_pre) and its policy is run on the setting's real plant.

    Raises
    ------
    ProblemError
        Wrong argument types, grids outside the plant's state range, an initial state
        outside the grids, or more controls than a uint8 map can index.
    """

    cycle: Cycle
    setting: Setting
    params: PlantParams
    grids: DPGrids
    with_theta: bool = True

    def __post_init__(self) -> None:
        for name, tp in (("cycle", Cycle), ("setting", Setting), ("params", PlantParams), ("grids", DPGrids)):
            if not isinstance(getattr(self, name), tp):
                raise ProblemError(f"DPProblem.{name}: expected {tp.__name__}, got {type(getattr(self, name)).__name__}")
        if not isinstance(self.with_theta, bool):
            raise ProblemError(f"DPProblem.with_theta: expected bool, got {self.with_theta!r}")
        check_time_step(self.cycle, self.params)
        p = self.plant
        e, t = self.grids.energy_j, self.grids.temp_c
        e_max = p.flywheel.energy_max_j
        th = p.thermal
        if self.hybrid and (e[0] < 0.0 or e[-1] > e_max * (1 + 1e-12)):
            raise ProblemError(f"energy grid {e[0]:g}..{e[-1]:g} J lies outside the rotor's range "
                               f"0..{e_max:g} J (flywheel.energy_max_j of {p.source or 'the parameters'})")
        if self.with_theta and (t[0] < th.temp_ambient_c - 1e-9 or t[-1] > th.temp_operating_c + 1e-9):
            raise ProblemError(f"temperature grid {t[0]:g}..{t[-1]:g} C lies outside "
                               f"{th.temp_ambient_c:g}..{th.temp_operating_c:g} C (thermal.temp_ambient_c, "
                               f"thermal.temp_operating_c)")
        if self.n_controls >= NO_CONTROL:
            raise ProblemError(f"{self.n_controls} controls: at most {NO_CONTROL - 1} fit the uint8 control map "
                               f"(coarsen the sigma grid)")
        x0 = self.initial_state
        ea, ta = self.energy_axis_j, self.temp_axis_c
        if not ea[0] - 1e-9 <= x0.rotor_energy_j <= ea[-1] + 1e-9:
            raise ProblemError(f"initial rotor energy {x0.rotor_energy_j:g} J of setting {self.setting.name!r} "
                               f"is outside the energy grid {ea[0]:g}..{ea[-1]:g} J")
        if self.with_theta and not ta[0] - 1e-9 <= x0.temp_powertrain_c <= ta[-1] + 1e-9:
            raise ProblemError(f"initial temperature {x0.temp_powertrain_c:g} C of setting {self.setting.name!r} "
                               f"is outside the temperature grid {ta[0]:g}..{ta[-1]:g} C")
        if x0.mode_prev not in self.mode_prev_axis:
            raise ProblemError(f"initial mode {x0.mode_prev} of setting {self.setting.name!r} is not one of "
                               f"{self.mode_prev_axis}")

    # --- derived -------------------------------------------------------------------
    @cached_property
    def plant(self) -> PlantParams:
        """The parameters with the setting's powertrain (the plant the policy runs on)."""
        return self.setting.plant(self.params)

    @property
    def hybrid(self) -> bool:
        return self.setting.powertrain == "hybrid"

    @property
    def n_steps(self) -> int:
        return self.cycle.n_steps

    @cached_property
    def energy_axis_j(self) -> np.ndarray:
        """Rotor-energy axis of the DP: the grid (hybrid) or the single point 0 (conventional)."""
        return self.grids.energy_j if self.hybrid else np.zeros(1)

    @cached_property
    def temp_axis_c(self) -> np.ndarray:
        """Temperature axis: the grid (with theta) or the single point theta_op (warm model)."""
        if self.with_theta:
            return self.grids.temp_c
        return np.array([self.plant.thermal.temp_operating_c])

    @cached_property
    def dwell_steps(self) -> tuple[int, int]:
        """(n_on, n_off): the minimum engine-on and engine-off times in steps (1: none)."""
        if not self.hybrid:
            return 1, 1
        md, dt = self.plant.modes, self.plant.simulation.time_step_s
        return comfort.dwell_steps(md.engine_on_min_s, dt), comfort.dwell_steps(md.engine_off_min_s, dt)

    @cached_property
    def mode_prev_axis(self) -> tuple[int, ...]:
        """phi_pre codes that are states: 1, 2, 3 and, with dwell times, the locked codes
        (``mhems.model.comfort.state_codes``) for the hybrid; 3 for the conventional car."""
        return comfort.state_codes(*self.dwell_steps) if self.hybrid else (3,)

    @cached_property
    def controls(self) -> tuple[tuple[int, float], ...]:
        """Control list (mode, sigma); the optimal-control map holds indices into it."""
        if not self.hybrid:
            return ((3, 0.0),)
        return ((1, 0.0), *((2, float(s)) for s in self.grids.sigma), (3, 0.0))

    @property
    def n_controls(self) -> int:
        return len(self.controls)

    @property
    def states_per_stage(self) -> int:
        return self.energy_axis_j.size * len(self.mode_prev_axis) * self.temp_axis_c.size

    @cached_property
    def _classes(self) -> ClassTables:
        try:
            return class_tables(self.plant, self.hybrid, self.mode_prev_axis, self.controls)
        except MhemsError as exc:
            raise ProblemError(str(exc)) from None

    @property
    def eval_classes(self) -> tuple[tuple[int, ...], ...]:
        """Groups of previous modes (lock 0) for which ``step_one`` gives identical results
        (``mhems.model.classes``; tests/offline/dp/test_problem.py checks this against the kernel)."""
        return self._classes.eval_classes

    @property
    def mode_prev_classes(self) -> tuple[tuple[int, ...], ...]:
        """Groups of phi_pre codes with the same cost-to-go (``mhems.model.classes``): one row of
        the cost-to-go and of the control map per group; ordered by evaluation group, then lock."""
        return self._classes.mode_prev_classes

    @property
    def class_of_code(self) -> dict[int, int]:
        """phi_pre code -> its row in ``mode_prev_classes``."""
        return self._classes.class_of_code

    @property
    def class_eval(self) -> tuple[int, ...]:
        """The evaluation group (``eval_classes``) of each cost-to-go class."""
        return self._classes.class_eval

    @property
    def successor_class(self) -> np.ndarray:
        """(n_class, n_controls) int64: the class of the next state's phi_pre after control j
        from class c (``comfort.next_code``), -1 where the dwell lock forbids the control."""
        return self._classes.successor_class

    @property
    def evaluations_per_stage(self) -> int:
        """(state, control) pairs the recursion weighs per stage: every control a phi_pre
        class allows (a dwell lock allows fewer), per class and grid point."""
        return self.energy_axis_j.size * self.temp_axis_c.size * int(np.count_nonzero(self.successor_class >= 0))

    @property
    def model_evaluations_per_stage(self) -> int:
        """Model evaluations (``step_one`` equivalents) per stage: once per evaluation group,
        grid point and control (the locked classes reuse their group's evaluations)."""
        return self.energy_axis_j.size * self.temp_axis_c.size * len(self.eval_classes) * self.n_controls

    @cached_property
    def initial_state(self) -> State:
        """x(0) of the setting on the setting's plant."""
        return self.setting.initial_state(self.plant)

    def notes(self) -> list[str]:
        """Remarks for the result message (grids that do not span the full state range)."""
        out = []
        p = self.plant
        ea, ta = self.energy_axis_j, self.temp_axis_c
        if self.hybrid and (ea[0] > 0.0 or ea[-1] < p.flywheel.energy_max_j * (1 - 1e-12)):
            out.append(f"energy grid spans {ea[0]:g}..{ea[-1]:g} J of 0..{p.flywheel.energy_max_j:g} J: "
                       f"the cost-to-go is clamped beyond it")
        th = p.thermal
        if self.with_theta and (ta[0] > th.temp_ambient_c + 1e-9 or ta[-1] < th.temp_operating_c - 1e-9):
            out.append(f"temperature grid spans {ta[0]:g}..{ta[-1]:g} C of {th.temp_ambient_c:g}.."
                       f"{th.temp_operating_c:g} C: the cost-to-go is clamped beyond it")
        return out

    def describe(self) -> dict[str, Any]:
        """Identity of the problem for metadata and cache keys."""
        return {
            "cycle": self.cycle.name, "cycle_sha256": self.cycle.sha256, "cycle_n_steps": self.n_steps,
            "setting": self.setting.name, "powertrain": self.setting.powertrain,
            "with_theta": self.with_theta, "params_sha256": self.plant.sha256,
            "params_source": self.plant.source, "grids": self.grids.to_dict(),
            "comfort": comfort_dict(self.plant),
        }


def comfort_dict(params: PlantParams) -> dict[str, Any]:
    """The comfort constraints of ``params`` (``modes``), JSON-ready (inf -> None)."""
    md = params.modes
    fin = lambda x: None if x is None or not math.isfinite(x) else float(x)  # noqa: E731
    return {"switch_penalty_g": [[fin(x) if math.isfinite(x) else "inf" for x in row] for row in md.switch_penalty_g],
            "engine_on_min_s": float(md.engine_on_min_s), "engine_off_min_s": float(md.engine_off_min_s),
            "mode1_speed_max_kmh": fin(md.mode1_speed_max_kmh),
            "switch_accel_max_m_s2": fin(md.switch_accel_max_m_s2)}
