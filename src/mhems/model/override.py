"""The plant's guard: what the powertrain does when the commanded control is infeasible.

The supervisory EMS may command a control that the plant cannot apply at its actual state
(an empty rotor under mode 1 while the car accelerates, a dwell lock that keeps the engine
off when the rotor cannot drive, more power than the engine has). A real powertrain
controller never stalls there: it overrides the EMS. ``guarded_step`` applies the commanded
control when ``plant.step_one`` finds it feasible, and otherwise the cheapest feasible action
(least stage cost, fuel + switch penalty) of the first of these kinds that has one, in this
fixed order (docs/MODEL.md, "The plant's guard: overrides"):

1. ``sigma``: another power split in the same mode (mode 2 only), sigma in 0, 0.05, ..., 1
   (``SIGMA_GRID``: the DP's default sigma grid);
2. ``engine``: engine driving (mode 3, sigma 0) under every rule of the model;
3. ``starter``: engine driving with the comfort rules relaxed for this step only (the dwell
   lock, the modes forbidden by speed or acceleration, an infinite switch penalty) and the
   engine started by a starter motor paid in fuel (``restart_source: starter``) instead of
   by the rotor (``relaxed_scalars``);
4. ``trace_miss``: full available power: the largest acceleration not above the demanded one
   for which engine driving (relaxed as in 3) is feasible (bisection, ``ACCEL_TOL_M_S2``),
   applied. The car falls behind the trace (as FASTSim does); the shortfall is carried:
   the next steps' demand is computed from the car's actual speed toward the trace's next
   sample, ``a = (v_trace(k+1) - v_actual(k)) / dt``, ``v = (v_actual(k) + v_trace(k+1)) / 2``,
   until it has caught up (``GuardedPlant.demand``). Stopping within the step is always
   feasible in engine driving (the engine idles, the brakes take the rest), so a trace miss
   always finds an action: no step is left without one.

The commanded control's infeasibility is still reported (``GuardedStep.infeasible``): the
DP keeps its hard constraints and ``mhems solve`` still fails on an infeasible optimum. A
run with overrides has a valid fuel figure; only a trace miss beyond the tolerance of
``params/overrides.yaml`` (``OverrideLimits``; not a plant parameter, so not part of
``PlantParams.sha256``) makes it invalid (``check_trace_miss``).

``GuardedPlant`` is the one stepping object of ``mhems.simulate.simulate`` and of the plant
node, so the closed loop equals the offline simulation step by step; its per-step work is
one compiled call (``guarded_step``) on preallocated buffers.
"""

from __future__ import annotations

import enum
import functools
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from mhems.model.comfort import CODE_MAX, decode, next_code
from mhems.model.jit import model_kernel
from mhems.model.layout import AMAX, DT, DWELL_OFF, DWELL_ON, NSIG, RESTART_FLY, V1MAX
from mhems.model.plant import State, kernel_args, step_one
from mhems.config import field_spec, load_sections, read_yaml
from mhems.params import PlantParams
from mhems.paths import PARAMS_DIR


class Override(enum.IntEnum):
    """What the plant applied instead of the commanded control (``PlantState.override``)."""

    none = 0
    sigma = 1
    engine = 2
    starter = 3
    trace_miss = 4


#: The override kinds in the order they are tried (the keys of every ``overrides`` count).
KINDS = tuple(k.name for k in Override if k is not Override.none)
# plain ints for the compiled code
_NONE, _SIGMA, _ENGINE, _STARTER, _TRACE_MISS = (int(k) for k in Override)

#: Number of sigma values tried by the ``sigma`` kind: 0, 0.05, ..., 1.
N_SIGMA = 21
#: The sigma values of the ``sigma`` kind (i / 20, exact at 0 and 1).
SIGMA_GRID = tuple(i / (N_SIGMA - 1) for i in range(N_SIGMA))
#: A trace miss's bisection stops when the bracket of accelerations is this narrow [m/s^2].
ACCEL_TOL_M_S2 = 1e-6
#: The car is behind the trace when slower than it by more than this [m/s] (round-off of
#: the trace's own sample speeds, recomputed from its step means, is far below).
BEHIND_TOL_M_S = 1e-6

DEFAULT_OVERRIDES_FILE = PARAMS_DIR / "overrides.yaml"


# --- the compiled step ---------------------------------------------------------------------
@model_kernel
def _free_code(pre):
    """The previous-mode code without its dwell lock (the relaxed rules have none)."""
    if not (pre >= 0.5 and pre <= CODE_MAX + 0.5):
        return pre  # not a code: step_one flags it
    return float(decode(int(pre + 0.5))[0])


@model_kernel
def guarded_step(e0, pre, theta0, phi, sigma, v, a, v_start, P, R, tq_w, tq_t, map_w, map_t, map_f, pen, pen_r, s):
    """One plant step with the guard: the commanded (phi, sigma) if feasible, else an override.

    ``v``, ``a`` are the step's demand (step-mean speed, acceleration), ``v_start`` the car's
    speed at the start of the step (for a trace miss's reduced acceleration); ``P``/``pen``
    the packed scalars and switch penalties, ``R``/``pen_r`` their relaxed copies
    (``relaxed_scalars``, ``relaxed_penalty``). Fills the signal vector ``s``.

    Returns (E_r next, phi_pre code next, theta next, stage cost [g], commanded control
    infeasible, override kind, mode applied, sigma applied, step-mean speed applied,
    acceleration applied).
    """
    e1, t1, g, bad = step_one(e0, pre, theta0, phi, sigma, v, a, P, tq_w, tq_t, map_w, map_t, map_f, pen, s)
    if not bad:
        return e1, next_code(pre, phi, P), t1, g, False, _NONE, phi, sigma, v, a
    # 1. another sigma in mode 2 (the cheapest feasible one)
    if abs(phi - 2.0) <= 1e-9:
        best = math.inf
        best_sigma = -1.0
        for i in range(N_SIGMA):
            sg = i / (N_SIGMA - 1)
            e1, t1, g, bad = step_one(e0, pre, theta0, 2.0, sg, v, a, P, tq_w, tq_t, map_w, map_t, map_f, pen, s)
            if not bad and g < best:
                best = g
                best_sigma = sg
        if best_sigma >= 0.0:
            e1, t1, g, bad = step_one(e0, pre, theta0, 2.0, best_sigma, v, a, P, tq_w, tq_t, map_w, map_t, map_f,
                                      pen, s)  # again, for the chosen one's signals
            return e1, next_code(pre, 2.0, P), t1, g, True, _SIGMA, 2.0, best_sigma, v, a
    # 2. engine driving
    e1, t1, g, bad = step_one(e0, pre, theta0, 3.0, 0.0, v, a, P, tq_w, tq_t, map_w, map_t, map_f, pen, s)
    if not bad:
        return e1, next_code(pre, 3.0, P), t1, g, True, _ENGINE, 3.0, 0.0, v, a
    # 3. engine driving, comfort rules relaxed, started by the starter motor. The next
    # state's code follows the real rules: a start begins the minimum engine-on time.
    pre_r = _free_code(pre)
    e1, t1, g, bad = step_one(e0, pre_r, theta0, 3.0, 0.0, v, a, R, tq_w, tq_t, map_w, map_t, map_f, pen_r, s)
    if not bad:
        return e1, next_code(pre, 3.0, P), t1, g, True, _STARTER, 3.0, 0.0, v, a
    # 4. trace miss: the largest feasible acceleration in [stop within the step, demand]
    dt = R[DT]
    vs = max(v_start, 0.0)
    lo = -vs / dt
    hi = a
    if not (lo < hi):  # the demand brakes at least as hard as stopping: nothing to reduce
        lo = hi
    else:
        for _ in range(200):  # ~log2(range / tol) halvings; the cap only guards NaN
            if hi - lo <= ACCEL_TOL_M_S2:
                break
            mid = 0.5 * (lo + hi)
            bad = step_one(e0, pre_r, theta0, 3.0, 0.0, vs + 0.5 * mid * dt, mid, R, tq_w, tq_t, map_w, map_t,
                           map_f, pen_r, s)[3]
            if bad:
                hi = mid
            else:
                lo = mid
    v_app = vs + 0.5 * lo * dt
    e1, t1, g, bad = step_one(e0, pre_r, theta0, 3.0, 0.0, v_app, lo, R, tq_w, tq_t, map_w, map_t, map_f, pen_r, s)
    return e1, next_code(pre, 3.0, P), t1, g, True, _TRACE_MISS, 3.0, 0.0, v_app, lo


def relaxed_scalars(P: np.ndarray) -> np.ndarray:
    """A copy of the packed scalars (``layout.SCALARS``) with the rules the ``starter`` and
    ``trace_miss`` overrides break: no dwell lock (1 step), no mode forbidden by speed or
    acceleration, and the engine restarted by a starter motor paid in fuel (so mode 1 needs
    no restart reserve and a start needs no rotor energy)."""
    R = np.array(P, dtype=np.float64)
    R[RESTART_FLY] = 0.0
    R[DWELL_ON] = 1.0
    R[DWELL_OFF] = 1.0
    R[V1MAX] = math.inf
    R[AMAX] = math.inf
    R.flags.writeable = False
    return R


def relaxed_penalty(pen: np.ndarray) -> np.ndarray:
    """The switch penalty table with its forbidden switches (+inf) allowed at no penalty."""
    out = np.where(np.isinf(pen), 0.0, pen).astype(np.float64)
    out.flags.writeable = False
    return out


# --- one run's stepping object -----------------------------------------------------------------
class GuardedStep(NamedTuple):
    """What one guarded step did."""

    #: x(k+1) (its phi_pre: the applied mode's code, with its dwell lock)
    x_next: State
    #: fuel + switch penalty of the applied action [g]
    cost_g: float
    #: True when the COMMANDED control was infeasible at the state (then ``override`` > 0)
    infeasible: bool
    #: the override applied (``Override``; ``none`` when the command was applied)
    override: int
    #: the control applied (mode, sigma)
    mode: int
    sigma: float
    #: the demand applied: step-mean speed [m/s] and acceleration [m/s^2]
    speed_m_s: float
    accel_m_s2: float
    #: the car's actual speed at the end of the step [m/s] (the trace's unless it is behind)
    speed_end_m_s: float


class GuardedPlant:
    """The plant with its guard over one run: steps, the carried trace shortfall and the
    override counts.

    Feed it each step's reference (the trace's step-mean speed and acceleration, as the cycle
    or the player gives them): ``demand`` says what the plant applies (the reference itself
    bit for bit while the car is on the trace), ``step`` takes the step and leaves its
    signals in ``signals``. ``reset`` starts a new run.
    """

    def __init__(self, params: PlantParams) -> None:
        self._args = kernel_args(params)
        P, pen = self._args[0], self._args[6]
        self._relaxed = relaxed_scalars(P)
        self._pen_relaxed = relaxed_penalty(pen)
        self.dt_s = float(P[DT])
        self.signals = np.zeros(NSIG)
        self._scratch = np.zeros(NSIG)
        # The first call loads the compiled kernel from numba's cache and sets up its typing
        # context (~0.4 s): done here, not inside a real-time loop.
        self._call(State(0.0, 3, params.thermal.temp_ambient_c), 3.0, 0.0, 0.0, 0.0, 0.0, self._scratch)
        self.reset()

    def reset(self) -> None:
        """Forget the run: on the trace, no override counted."""
        self._v_behind: float | None = None  # the car's actual speed while behind the trace
        self.counts = [0] * len(Override)  # per Override value (index 0: steps without one)
        self.trace_miss_steps = 0
        self.max_deficit_m_s = 0.0
        self.distance_short_m = 0.0

    def _call(self, x, phi, sigma, v, a, v_start, s):
        return guarded_step(float(x[0]), float(x[1]), float(x[2]), float(phi), float(sigma), v, a, v_start,
                            self._args[0], self._relaxed, *self._args[1:6], self._args[6], self._pen_relaxed, s)

    @property
    def behind(self) -> bool:
        """True while the car is behind the trace (a trace miss is being carried)."""
        return self._v_behind is not None

    def demand(self, speed_m_s: float, accel_m_s2: float) -> tuple[float, float, float]:
        """(step-mean speed, acceleration, start speed) the plant applies for a step whose
        reference is the trace's (``speed_m_s``, ``accel_m_s2``): the reference itself while
        the car is on the trace; while it is behind, the demand from its actual speed toward
        the trace's next sample."""
        dt = self.dt_s
        v0 = max(speed_m_s - 0.5 * accel_m_s2 * dt, 0.0)  # the trace's samples around the step
        vb = self._v_behind
        if vb is None or not vb < v0 - BEHIND_TOL_M_S:
            return speed_m_s, accel_m_s2, v0
        v1 = speed_m_s + 0.5 * accel_m_s2 * dt
        return 0.5 * (vb + v1), (v1 - vb) / dt, vb

    def feasible(self, x: State, u: tuple[int, float], speed_m_s: float, accel_m_s2: float) -> bool:
        """Whether ``u`` is feasible at ``x`` for the step whose reference is (v, a), at the
        demand the plant would apply (nothing is changed)."""
        v, a, _vs = self.demand(speed_m_s, accel_m_s2)
        return not step_one(float(x[0]), float(x[1]), float(x[2]), float(u[0]), float(u[1]), v, a,
                            *self._args, self._scratch)[3]

    def step(self, x: State, u: tuple[int, float], speed_m_s: float, accel_m_s2: float) -> GuardedStep:
        """Take the step from ``x`` with the command ``u`` and the reference (v, a)."""
        v, a, vs = self.demand(speed_m_s, accel_m_s2)
        e1, c1, t1, g, bad, kind, m, sg, va, aa = self._call(x, u[0], u[1], v, a, vs, self.signals)
        self.counts[kind] += 1
        dt = self.dt_s
        v1 = speed_m_s + 0.5 * accel_m_s2 * dt
        if kind == _TRACE_MISS:
            v_end = max(vs + aa * dt, 0.0)
            self._v_behind = v_end
            self.trace_miss_steps += 1
            self.max_deficit_m_s = max(self.max_deficit_m_s, v1 - v_end)
        else:
            v_end = max(v1, 0.0)
            self._v_behind = None  # on the trace again (or still)
        if va != speed_m_s:
            self.distance_short_m += (speed_m_s - va) * dt
        return GuardedStep(State(e1, int(c1), t1), g, bool(bad), int(kind), int(round(m)), float(sg), va, aa, v_end)

    def overrides(self) -> dict[str, int]:
        """Steps overridden so far, by kind (``KINDS``)."""
        return {k: self.counts[int(Override[k])] for k in KINDS}

    def trace_miss(self) -> dict[str, float]:
        """The trace miss so far: seconds behind the trace (steps that missed it x dt), the
        largest speed deficit [km/h] and the distance short of the trace's [m]."""
        return trace_miss_figures(self.trace_miss_steps * self.dt_s, self.max_deficit_m_s, self.distance_short_m)


def trace_miss_figures(seconds: float, max_deficit_m_s: float, distance_short_m: float) -> dict[str, float]:
    """The ``trace_miss`` dict of every report (rounded for JSON)."""
    return {"seconds": float(seconds), "max_speed_deficit_kmh": round(float(max_deficit_m_s) * 3.6, 4),
            "distance_short_m": round(float(distance_short_m), 4)}


# --- the tolerance -----------------------------------------------------------------------------
@dataclass(frozen=True)
class OverrideLimits:
    """The ``trace_miss`` section of ``params/overrides.yaml``: how far behind the trace a run
    may fall and still have a valid figure."""

    behind_max_s: float = field_spec("s", ge=0.0, allow_inf=True)
    distance_short_max_m: float = field_spec("m", ge=0.0, allow_inf=True)


def load_override_limits(path: str | os.PathLike | None = None) -> OverrideLimits:
    """The trace-miss tolerance of an overrides file (default ``params/overrides.yaml``).

    Raises
    ------
    ParameterError
        Naming the file and the key (unknown, missing or out of range).
    """
    p = Path(path) if path is not None else DEFAULT_OVERRIDES_FILE
    return _load_limits(str(p.resolve()), p.stat().st_mtime_ns if p.exists() else 0)


@functools.lru_cache(maxsize=8)
def _load_limits(path: str, _mtime_ns: int) -> OverrideLimits:
    p = Path(path)
    return load_sections(p, read_yaml(p), {"trace_miss": OverrideLimits})["trace_miss"]


def check_trace_miss(trace_miss: dict[str, float], limits: OverrideLimits | None = None) -> str | None:
    """None when a run's trace miss (``trace_miss_figures``) is within ``limits`` (default:
    ``params/overrides.yaml``), else why its fuel is not a valid figure."""
    lim = limits if limits is not None else load_override_limits()
    why = []
    if trace_miss["seconds"] > lim.behind_max_s:
        why.append(f"{trace_miss['seconds']:g} s behind the trace (tolerance {lim.behind_max_s:g} s)")
    if trace_miss["distance_short_m"] > lim.distance_short_max_m:
        why.append(f"{trace_miss['distance_short_m']:.1f} m short of the trace's distance "
                   f"(tolerance {lim.distance_short_max_m:g} m)")
    if not why:
        return None
    return "trace miss beyond the tolerance of params/overrides.yaml: " + ", ".join(why)


def fuel_note(overrides: dict[str, int], problem: str | None) -> str:
    """The one line every report gives about its fuel figure."""
    if problem:
        return f"invalid: {problem}"
    n = sum(overrides.values())
    if not n:
        return "valid"
    kinds = ", ".join(f"{k} {v}" for k, v in overrides.items() if v)
    return f"valid, with {n} override(s) by the plant's guard ({kinds})"


__all__ = ["ACCEL_TOL_M_S2", "BEHIND_TOL_M_S", "DEFAULT_OVERRIDES_FILE", "GuardedPlant", "GuardedStep", "KINDS",
           "N_SIGMA", "Override", "OverrideLimits", "SIGMA_GRID", "check_trace_miss", "fuel_note", "guarded_step",
           "load_override_limits", "relaxed_penalty", "relaxed_scalars", "trace_miss_figures"]
