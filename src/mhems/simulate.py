"""Forward simulation of the plant over a cycle under any controller.

A controller is a callable ``controller(k, state, speed_m_s, accel_m_s2) -> (mode, sigma)``.
The rule-based baseline (``mhems.strategies``), a DP policy lookup (``mhems.policy``) and the
ROS plant node all drive the same ``mhems.model.step``, through the plant's guard
(``mhems.model.override.GuardedPlant``: a commanded control that is infeasible at the state
is overridden, counted by kind, never left unapplied).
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
from mhems.model import SIGNALS, State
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
    #: per step, the override the plant's guard applied (``mhems.model.override.Override``;
    #: 0 = the commanded control); None: none recorded (all 0). ``mode``/``sigma`` are the
    #: APPLIED control, ``infeasible`` says the COMMANDED one was infeasible.
    override: np.ndarray | None = None
    #: the car's actual speed at each sample [m/s] (the trace's unless it fell behind); None:
    #: the trace's
    speed_actual_m_s: np.ndarray | None = None
    #: the run's trace miss (``mhems.model.override.trace_miss_figures``); None: none
    trace_miss_stats: dict[str, float] | None = None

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

    @property
    def overrides(self) -> dict[str, int]:
        """Steps the plant's guard overrode, by kind (``mhems.model.override.KINDS``)."""
        from mhems.model.override import KINDS, Override

        if self.override is None:
            return dict.fromkeys(KINDS, 0)
        counts = np.bincount(np.asarray(self.override, dtype=np.int64), minlength=len(Override))
        return {k: int(counts[int(Override[k])]) for k in KINDS}

    @property
    def trace_miss(self) -> dict[str, float]:
        """Seconds behind the trace, largest speed deficit [km/h], distance short [m]."""
        from mhems.model.override import trace_miss_figures

        return dict(self.trace_miss_stats) if self.trace_miss_stats is not None else trace_miss_figures(0, 0, 0)

    def fuel_problem(self, limits=None) -> str | None:
        """None when the fuel is a valid figure (any overrides, a trace miss within the
        tolerance ``limits``, default ``params/overrides.yaml``), else why not."""
        from mhems.model.override import check_trace_miss

        return check_trace_miss(self.trace_miss, limits)

    def summary(self, limits=None) -> dict:
        """The run's figures (``mhems simulate --json``); ``limits``: the trace-miss tolerance
        (``mhems.model.override.OverrideLimits``, default ``params/overrides.yaml``).

        ``infeasible_steps`` counts the steps whose COMMANDED control was infeasible (each is
        overridden: ``overrides``); ``fuel_valid`` is False only for a trace miss beyond the
        tolerance (``fuel_note`` says why).
        """
        from mhems.model.override import fuel_note

        problem = self.fuel_problem(limits)
        ov = self.overrides
        return {
            "cycle": self.cycle.name,
            "fuel_g": round(self.fuel_g, 4),
            "fuel_l_per_100km": None if self.fuel_l_per_100km is None else round(self.fuel_l_per_100km, 4),
            "distance_km": round(self.cycle.distance_km, 4),
            "warmup_s": self.warmup_s,
            "infeasible_steps": len(self.infeasible_steps),
            "overrides": ov,
            "trace_miss": self.trace_miss,
            "fuel_valid": problem is None,
            "fuel_note": fuel_note(ov, problem),
            **self.drivability(),
        }


#: Steps between two calls of ``simulate``'s progress callback.
PROGRESS_EVERY = 2000


def simulate(cycle: Cycle, params: PlantParams, x0: State, controller: Controller,
             progress: Callable[[int, int], None] | None = None) -> Trajectory:
    """Run ``controller`` in closed loop with the plant over ``cycle``.

    Parameters
    ----------
    cycle, params, x0
        The cycle, the plant parameters (with the setting's powertrain) and x(0).
    controller
        Called once per step with the step index, the state and the cycle's (v, a): the
        trace's demand, as the EMS node gets it from the player (so the closed loop equals
        this), also while the car is behind the trace.
    progress
        Called as ``progress(done, n_steps)`` every ``PROGRESS_EVERY`` steps and at the end
        (a long cycle takes a minute: 48 h at 1 Hz, ``mhems.cycles.MAX_CYCLE_SAMPLES``).

    Returns
    -------
    Trajectory
        A commanded control that is infeasible at the state is overridden by the plant's
        guard (``mhems.model.override``: the same ``GuardedPlant`` as the plant node), flagged
        in ``infeasible`` and counted by kind in ``override``; ``mode``/``sigma`` are what
        the plant applied. Without overrides every figure is the one of the bare model.

    Raises
    ------
    ParameterError
        If ``simulation.time_step_s`` is not the cycle's sample step.
    """
    from mhems.model.override import GuardedPlant

    check_time_step(cycle, params)
    n = cycle.n_steps
    v, a = cycle.step_speed_m_s, cycle.step_accel_m_s2
    e = np.empty(n + 1)
    pre = np.empty(n + 1, dtype=np.int64)
    th = np.empty(n + 1)
    mode = np.empty(n, dtype=np.int64)
    sigma = np.empty(n)
    inf = np.zeros(n, dtype=bool)
    over = np.zeros(n, dtype=np.int8)
    speed = np.empty(n + 1)
    sig = np.empty((len(SIGNALS), n))
    plant = GuardedPlant(params)
    e[0], pre[0], th[0] = x0
    state = State(float(e[0]), int(pre[0]), float(th[0]))
    speed[0] = plant.demand(float(v[0]), float(a[0]))[2] if n else 0.0
    for k in range(n):
        vk, ak = float(v[k]), float(a[k])
        phi, sg = controller(k, state, vk, ak)
        r = plant.step(state, (phi, sg), vk, ak)
        state = r.x_next
        e[k + 1], pre[k + 1], th[k + 1] = state
        mode[k], sigma[k], inf[k], over[k] = r.mode, r.sigma, r.infeasible, r.override
        speed[k + 1] = r.speed_end_m_s
        sig[:, k] = plant.signals
        if progress is not None and (k + 1) % PROGRESS_EVERY == 0:
            progress(k + 1, n)
    if progress is not None:
        progress(n, n)
    return Trajectory(cycle, e, pre, th, mode, sigma, inf, {name: sig[i] for i, name in enumerate(SIGNALS)},
                      temp_operating_c=params.thermal.temp_operating_c,
                      fuel_density_kg_l=params.engine.fuel_density_kg_l,
                      override=over, speed_actual_m_s=speed, trace_miss_stats=plant.trace_miss())


#: Columns of ``write_trace_csv`` before the step signals (``mhems.model.SIGNALS``).
TRACE_STATE_COLUMNS = ("time_s", "speed_kmh", "mode", "sigma", "infeasible", "rotor_energy_j", "temp_powertrain_c")
#: Columns of ``write_trace_csv`` after the step signals.
TRACE_STEP_COLUMNS = ("override",)


def write_trace_csv(path: str | os.PathLike, tr: Trajectory) -> Path:
    """Write the per-step trace of ``tr`` as CSV (atomically: temp name, then rename).

    Columns: ``TRACE_STATE_COLUMNS``, every signal of ``mhems.model.SIGNALS`` (units in the
    names), then ``TRACE_STEP_COLUMNS``. Row k is the cycle sample k: its time and speed, the
    state x(k) (rotor energy, powertrain temperature) and the step k -> k + 1 that starts
    there (the applied mode and sigma, whether the commanded control was infeasible, every
    power flow, and the override the plant applied, as ``PlantState.override``: 0 none, 1
    sigma, 2 engine, 3 starter, 4 trace_miss, ``mhems.model.override.Override``). The last
    row holds the final state only: its step columns are empty.

    Raises
    ------
    MhemsError
        If the file cannot be written (naming it).
    """
    path = Path(path)
    n = tr.cycle.n_steps
    names = (*TRACE_STATE_COLUMNS, *SIGNALS, *TRACE_STEP_COLUMNS)
    over = tr.override if tr.override is not None else np.zeros(n, dtype=np.int8)
    lines = [",".join(names)]
    for k in range(n + 1):
        head = [f"{tr.cycle.time_s[k]:g}", f"{tr.cycle.speed_kmh[k]:g}"]
        state = [repr(float(tr.rotor_energy_j[k])), repr(float(tr.temp_powertrain_c[k]))]
        if k < n:
            step_ = [str(int(tr.mode[k])), repr(float(tr.sigma[k])), str(int(tr.infeasible[k]))]
            sig = [repr(float(tr.signals[s][k])) for s in SIGNALS]
            tail = [str(int(over[k]))]
        else:
            step_, sig, tail = [""] * 3, [""] * len(SIGNALS), [""] * len(TRACE_STEP_COLUMNS)
        lines.append(",".join(head + step_ + state + sig + tail))
    from mhems.atomic import atomic_path

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path, fsync=False) as tmp:
            tmp.write_text("\n".join(lines) + "\n")
    except OSError as exc:
        raise MhemsError(f"{path}: cannot write the trace: {exc}") from None
    return path
