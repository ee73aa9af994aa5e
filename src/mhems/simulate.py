"""Forward simulation of the plant over a cycle under any controller.

A controller is a callable ``controller(k, state, speed_m_s, accel_m_s2) -> (mode, sigma)``.
The rule-based baseline (``mhems.strategies``), a DP policy lookup (``mhems.policy``) and the
ROS plant node all drive the same ``mhems.model.step``.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from mhems.cycles import Cycle, check_time_step
from mhems.drivability import drivability
from mhems.errors import MhemsError
from mhems.model import SIGNALS, State, step
from mhems.params import PlantParams

Controller = Callable[[int, State, float, float], tuple[int, float]]


@dataclass
class Trajectory:
    """States x(0..n), controls u(0..n-1) and every signal of each step (``mode_prev`` holds
    the previous-mode codes of the states, ``mhems.model.comfort``)."""

    cycle: Cycle
    rotor_energy_j: np.ndarray
    mode_prev: np.ndarray
    temp_powertrain_c: np.ndarray
    mode: np.ndarray
    sigma: np.ndarray
    infeasible: np.ndarray
    signals: dict[str, np.ndarray] = field(repr=False)
    #: theta_op [degC] of the plant (for ``warmup_s``)
    temp_operating_c: float
    #: fuel density [kg/l] of the plant (for ``fuel_l_per_100km``)
    fuel_density_kg_l: float

    @property
    def fuel_g(self) -> float:
        return float(np.sum(self.signals["fuel_g"]))

    @property
    def fuel_l_per_100km(self) -> float | None:
        """Volume per distance [l/100 km]; None for a cycle that does not move."""
        if self.cycle.distance_km <= 0.0:
            return None
        return self.fuel_g / 1000.0 / self.fuel_density_kg_l / self.cycle.distance_km * 100.0

    @property
    def infeasible_steps(self) -> list[int]:
        return [int(k) for k in np.flatnonzero(self.infeasible)]

    @property
    def warmup_s(self) -> float | None:
        """First time theta_p reaches theta_op [s], None if never."""
        hit = np.flatnonzero(self.temp_powertrain_c >= self.temp_operating_c - 1e-9)
        return float(self.cycle.time_s[hit[0]]) if hit.size else None

    def energy_balance(self) -> dict[str, float]:
        """The whole run's mechanical energy balance [J]: engine work = wheel work + every
        driveline loss (final drive, CVT, clutches, spin, friction brakes, engine starts) +
        the change of rotor energy (from the states, so a clipped state shows up), and the
        residual relative to the fuel energy (round-off when every step is feasible)."""
        s = self.signals
        dt = float(self.cycle.time_s[1] - self.cycle.time_s[0]) if self.cycle.time_s.size > 1 else 1.0
        engine_j = float(np.sum(s["p_engine_w"])) * dt
        out_j = float(np.sum(s["p_wheel_w"] + s["p_final_drive_loss_w"] + s["p_cvt_loss_w"] + s["p_clutch_loss_w"]
                             + s["p_spin_loss_w"] + s["p_brake_w"] + s["p_start_w"])) * dt
        d_rotor_j = float(self.rotor_energy_j[-1] - self.rotor_energy_j[0])
        fuel_j = float(np.sum(s["p_fuel_w"])) * dt
        resid = engine_j - out_j - d_rotor_j
        return {"engine_j": engine_j, "wheel_and_losses_j": out_j, "rotor_change_j": d_rotor_j,
                "fuel_energy_j": fuel_j, "residual_j": resid,
                "residual_rel": resid / fuel_j if fuel_j > 0 else (0.0 if resid == 0 else math.inf)}

    def drivability(self) -> dict:
        """Engine starts (per km), mode switches, shortest complete engine-on and engine-off
        intervals [s] (``mhems.drivability``)."""
        t = self.cycle.time_s
        dt = float(t[1] - t[0]) if t.size > 1 else 1.0
        return drivability(self.mode, int(self.mode_prev[0]), self.cycle.distance_km, dt)

    def summary(self) -> dict:
        return {
            "cycle": self.cycle.name,
            "fuel_g": round(self.fuel_g, 4),
            "fuel_l_per_100km": None if self.fuel_l_per_100km is None else round(self.fuel_l_per_100km, 4),
            "distance_km": round(self.cycle.distance_km, 4),
            "warmup_s": self.warmup_s,
            "infeasible_steps": len(self.infeasible_steps),
            **self.drivability(),
        }


def simulate(cycle: Cycle, params: PlantParams, x0: State, controller: Controller) -> Trajectory:
    """Run ``controller`` in closed loop with the plant over ``cycle``.

    Parameters
    ----------
    cycle, params, x0
        The cycle, the plant parameters (with the setting's powertrain) and x(0).
    controller
        Called once per step with the step index, the state and the cycle's (v, a).

    Returns
    -------
    Trajectory
        Infeasible steps are advanced (clipped) and listed, not hidden.

    Raises
    ------
    ParameterError
        If ``simulation.time_step_s`` is not the cycle's sample step.
    """
    check_time_step(cycle, params)
    n = cycle.n_steps
    v, a = cycle.step_speed_m_s, cycle.step_accel_m_s2
    e = np.empty(n + 1)
    pre = np.empty(n + 1, dtype=np.int64)
    th = np.empty(n + 1)
    mode = np.empty(n, dtype=np.int64)
    sigma = np.empty(n)
    inf = np.zeros(n, dtype=bool)
    sig = {name: np.empty(n) for name in SIGNALS}
    e[0], pre[0], th[0] = x0
    for k in range(n):
        state = State(float(e[k]), int(pre[k]), float(th[k]))
        phi, sg = controller(k, state, float(v[k]), float(a[k]))
        (e1, p1, t1), _, bad, s = step(state, (phi, sg), (v[k], a[k]), params)
        e[k + 1], pre[k + 1], th[k + 1] = float(e1), int(p1), float(t1)
        mode[k], sigma[k], inf[k] = phi, sg, bool(bad)
        for name in SIGNALS:
            sig[name][k] = s[name]
    return Trajectory(cycle, e, pre, th, mode, sigma, inf, sig,
                      temp_operating_c=params.thermal.temp_operating_c,
                      fuel_density_kg_l=params.engine.fuel_density_kg_l)


#: Columns of ``write_trace_csv`` before the step signals (``mhems.model.SIGNALS``).
TRACE_STATE_COLUMNS = ("time_s", "speed_kmh", "mode", "sigma", "infeasible", "rotor_energy_j", "temp_powertrain_c")


def write_trace_csv(path: str | os.PathLike, tr: Trajectory) -> Path:
    """Write the per-step trace of ``tr`` as CSV (atomically: temp name, then rename).

    Columns: ``TRACE_STATE_COLUMNS`` then every signal of ``mhems.model.SIGNALS`` (units in
    the names). Row k is the cycle sample k: its time and speed, the state x(k) (rotor
    energy, powertrain temperature) and the step k -> k + 1 that starts there (mode, sigma,
    infeasible flag, every power flow). The last row holds the final state only: its step
    columns are empty.

    Raises
    ------
    MhemsError
        If the file cannot be written (naming it).
    """
    path = Path(path)
    n = tr.cycle.n_steps
    names = (*TRACE_STATE_COLUMNS, *SIGNALS)
    lines = [",".join(names)]
    for k in range(n + 1):
        head = [f"{tr.cycle.time_s[k]:g}", f"{tr.cycle.speed_kmh[k]:g}"]
        state = [repr(float(tr.rotor_energy_j[k])), repr(float(tr.temp_powertrain_c[k]))]
        if k < n:
            step_ = [str(int(tr.mode[k])), repr(float(tr.sigma[k])), str(int(tr.infeasible[k]))]
            sig = [repr(float(tr.signals[s][k])) for s in SIGNALS]
        else:
            step_, sig = [""] * 3, [""] * len(SIGNALS)
        lines.append(",".join(head + step_ + state + sig))
    from mhems.atomic import atomic_path

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path, fsync=False) as tmp:
            tmp.write_text("\n".join(lines) + "\n")
    except OSError as exc:
        raise MhemsError(f"{path}: cannot write the trace: {exc}") from None
    return path
