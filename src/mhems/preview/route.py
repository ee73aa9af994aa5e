"""The ``route`` preview: a speed profile built from a navigation map and the car's state.

The provider knows the route (``mhems.route.Route``: stop distances and dwells, segment
cruise speeds, typical acceleration a and braking rate b) and, at step k, only the car's
own past and the present step's demand, which every EMS is given (the step-mean speed and
acceleration of step k fix v(t_{k+1}) and the distance to it): its speed v0 = v(t_{k+1}),
the distance travelled s0 up to t_{k+1}, and how long it has been standing. It does NOT
read the trace beyond t_{k+1}; the profile fills t_{k+2} .. t_{k+H}. From that state it drives the map
by kinematics, piecewise at constant acceleration:

* **standing** (v0 <= ``STOP_SPEED_M_S``) at a mapped stop (within ``STOP_MATCH_M``): it
  stands out the stop's dwell less the time already stood; standing anywhere else (a
  queue the map does not know) it stands out the route's median dwell the same way
  (``dwell="stop"``: a timetable). A map cannot know how long a light stays red, so by
  default (``dwell="mixture"``, ``DWELL``) the map's dwells (of its inner stops) are a
  distribution: standing t s, the profile is the mean of the profiles that leave after
  each of the map's dwells longer than t (the expected speed), and a stop ahead is stood
  for the mean dwell E[D]; ``dwell="expected"``: one profile that stands
  E[D - t | D > t];
* **moving** towards the next node, D metres ahead (a stop, or the start of the next speed
  zone: ``Route.speed_zones``; without zones the nodes are the stops and a zone is a
  segment), with the zone's speed V and rates a, b (``Route.zone_rates``: the zone's own,
  or the route's): accelerate at a (or brake at b when v0 > V) to V,
  cruise, and brake at b to arrive at the node at its speed ve: 0 at a stop, else the
  lower of the two zones' speeds, lowered further where braking at b from it could not
  meet a slower node beyond (a backward pass at construction). A leg too short for V
  peaks at v_p = sqrt((2abD + b v0^2 + a ve^2) / (a + b)); a car already too fast for b
  brakes at (v0^2 - ve^2) / (2D); one too slow to reach ve accelerates at a all the way;
* at a stop it stands for its dwell and goes on; at the last stop (the destination) it
  stands for good.

The first seconds follow the present acceleration, fading into the map's profile (time
constant ``BLEND_S``).

**Sharing stages with the previews before.** The planned speeds beyond t_{k+1} are
rounded to a lattice (``LATTICE_M_S``, 0.5 m/s), so a profile planned anew shares most of
its stages' demands (v, a) with the previews before it, and the mpc's window finds them in
its stage cache instead of evaluating every stage anew (cadc_urban, H = 15 s: 864 model
evaluations per decision instead of 3412). Optionally (``replan_tol_m_s`` > 0, off by
default) a plan of H + ``PLAN_EXTRA_STEPS`` samples is kept: at the next steps the
preview is the plan shifted on (the speed at t_{k+1} always the present demand's), as
long as the car follows it (its speed at t_{k+1} within ``replan_tol_m_s`` of the plan's,
its position within ``REPLAN_TOL_M``, its present acceleration within
``REPLAN_TOL_M_S2``) and the plan reaches t_{k+H}; else it is planned anew from the car's
state (641 evaluations per decision, but more fuel: ``REPLAN_TOL_M_S``). The plans are
decided in step order (``_advance``), so a preview does not depend on the order of the
calls.

The profile is sampled at t_{k+1} .. t_{k+H}; beyond the drive's end it is 0 (the
interface). On a trace that is itself a sequence of such trapezoids, with its own map,
the profile is the trace (``tests/src/preview/test_providers.py``).

``make(cycle, H, route=None)``: ``route`` is a ``Route``, the path of a route JSON
(``mhems route CYCLE --out FILE.json``), or None: the map of the very road, drawn from the
cycle itself (``mhems.route.extract_route``).
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

from mhems.errors import StrategyError
from mhems.route import STOP_SPEED_M_S, Route, distance_travelled_m, extract_route, load_route, standing_time_s

#: A car standing within this distance of a mapped stop stands at that stop [m].
STOP_MATCH_M = 5.0
#: Time constant [s] of the fade from the present acceleration into the map's profile: a map
#: alone predicts an acceleration towards the zone's speed where the driver is coasting or
#: braking (measured on cadc_urban: the mpc's gap 16.3 % at 2 s of preview, worse than the SDP).
BLEND_S = 3.0
#: The kept plan: a profile planned at one step is shifted on while the car follows it, that
#: is while the speed at t_{k+1} is within this of the plan's [m/s] (0: re-plan every step).
#: Successive previews then share their samples, so the mpc's window finds its stages in its
#: cache (src/mhems/strategies/mpc_window.py) instead of evaluating every stage anew. Off by
#: default: measured (leave-one-out, the five paper cycles) it costs fuel, mean gap 4.31 %
#: at 0.5 m/s against 3.97 % re-planned every step, for CPU p50 / p99 1.05 / 2.54 ms
#: against 1.62 / 3.82 ms on cadc_urban; the lattice alone gives most of the cache's gain.
REPLAN_TOL_M_S = 0.0
#: The planned speeds' lattice [m/s]: rounding them makes plans share stage demands (an rms
#: error of lattice / sqrt(12), 0.14 m/s = 0.5 km/h at 0.5 m/s).
LATTICE_M_S = 0.5
#: How a stop's dwell is predicted (``RoutePreview.set_dwell``).
DWELL_MODES = ("stop", "expected", "mixture")
#: The default: a map cannot know how long a light stays red, only how long the waits on
#: the route are (measured, leave-one-out, the five paper cycles: mean gap 4.10 % with the
#: mixture, 4.13 % with the expected dwell, 3.97 % with each stop's own dwell of the drive).
DWELL = "mixture"
#: ... and the car's position within this of the plan's [m].
REPLAN_TOL_M = 5.0
#: ... and the present step's acceleration within this of the plan's [m/s^2].
REPLAN_TOL_M_S2 = 0.25
#: A plan runs this many samples beyond the horizon before it must be re-planned.
PLAN_EXTRA_STEPS = 30


class RoutePreview:
    """The kinematic profile of the map ``route`` from the car's state at each step."""

    name = "route"

    def __init__(self, cycle: Any, horizon_steps: int, route: Route):
        self.cycle = cycle
        self.horizon_steps = int(horizon_steps)
        self.route = route
        dt = np.diff(np.asarray(cycle.time_s, dtype=np.float64))
        self.time_step_s = float(np.median(dt)) if dt.size else 1.0
        # the car's odometer and standstill clock: causal functions of the samples <= k
        self._v = np.asarray(cycle.speed_m_s, dtype=np.float64).tolist()
        self._s = distance_travelled_m(cycle).tolist()
        self._stand = standing_time_s(cycle).tolist()
        self._last = len(self._v) - 1
        self._stops = route.stop_distance_m.tolist()
        self._dwell = route.dwell_s.tolist()
        self._a = float(route.accel_m_s2)
        self._b = float(route.decel_m_s2)
        self._build_nodes()
        inner = route.dwell_s[1:-1]
        self._median_dwell = float(np.median(inner)) if inner.size else 0.0
        # the map's waits, as a distribution: what a stop's dwell is expected to be
        self._waits = np.sort(inner)
        self.dwell = "stop"
        self._wait_override: float | None = None
        self._stop_dwell = list(self._node_dwell)
        self.set_dwell(DWELL)
        self._plan_len = self.horizon_steps + PLAN_EXTRA_STEPS
        self._times = [(i + 1) * self.time_step_s for i in range(self.horizon_steps + PLAN_EXTRA_STEPS)]
        self.replans = 0
        self.lattice_m_s = 0.0
        self.set_blend(BLEND_S)
        self.set_replan_tolerance(REPLAN_TOL_M_S, REPLAN_TOL_M)

    def set_replan_tolerance(self, speed_m_s: float, position_m: float = REPLAN_TOL_M,
                             accel_m_s2: float = REPLAN_TOL_M_S2) -> None:
        """Keep a plan while the car's speed at t_{k+1} is within ``speed_m_s`` of it and its
        position within ``position_m`` (``speed_m_s`` 0: re-plan every step, the profile
        from each step's state alone). Forgets the plans made so far."""
        for what, x in (("speed", speed_m_s), ("position", position_m), ("acceleration", accel_m_s2)):
            if not (isinstance(x, (int, float)) and math.isfinite(x) and x >= 0.0):
                raise StrategyError(f"route preview: the re-plan {what} tolerance must be finite and >= 0, "
                                    f"got {x!r}")
        self.replan_tol_m_s = float(speed_m_s)
        self.replan_tol_m = float(position_m)
        self.replan_tol_m_s2 = float(accel_m_s2)
        # a plan that is never kept needs no samples beyond the horizon
        self._plan_len = self.horizon_steps + (PLAN_EXTRA_STEPS if self.replan_tol_m_s > 0.0 else 0)
        self._forget_plans()

    def set_lattice(self, lattice_m_s: float) -> None:
        """Round the planned speeds beyond t_{k+1} to multiples of ``lattice_m_s`` [m/s] (0:
        not rounded). Forgets the plans made so far."""
        if not (isinstance(lattice_m_s, (int, float)) and math.isfinite(lattice_m_s) and 0.0 <= lattice_m_s <= 5.0):
            raise StrategyError(f"route preview: the speed lattice must be in 0 .. 5 m/s, got {lattice_m_s!r}")
        self.lattice_m_s = float(lattice_m_s)
        self._forget_plans()

    def set_dwell(self, dwell: str) -> None:
        """How long the car is predicted to stand at a stop: ``"stop"``, the map's dwell of
        that stop; ``"expected"``, the expectation over the map's dwells (its inner stops):
        E[D] at a stop ahead, and E[D - t | D > t] after standing t s (0 when it has stood
        longer than every dwell of the map: it is about to leave); ``"mixture"``, E[D] at a
        stop ahead and, standing t s, the mean of the profiles that leave after each of the
        map's dwells longer than t. Forgets the plans."""
        if dwell not in DWELL_MODES:
            raise StrategyError(f"route preview: dwell must be one of {', '.join(DWELL_MODES)}, got {dwell!r}")
        self.dwell = dwell
        if dwell == "stop" or not self._waits.size:
            self._node_dwell = list(self._stop_dwell)
        else:
            mean = float(np.mean(self._waits))
            last = len(self._nodes) - 1
            self._node_dwell = [None if d is None else (d if j in (0, last) else mean)
                                for j, d in enumerate(self._stop_dwell)]
        if hasattr(self, "_anchor"):
            self._forget_plans()

    def _mixture(self, position_m: float, standing_s: float, out: np.ndarray) -> np.ndarray:
        """The expected speed of a car standing ``standing_s`` at ``position_m``: the mean of
        the profiles that leave after each of the map's dwells longer than that."""
        j = _nearest(self._stops, position_m)
        if abs(self._stops[j] - position_m) <= STOP_MATCH_M and j == len(self._stops) - 1:
            out[:] = 0.0  # at the destination: for good
            return out
        longer = self._waits[self._waits > standing_s]
        if not longer.size:
            return self.profile(0.0, position_m, standing_s, out)  # about to leave
        acc = np.zeros(out.shape[0])
        one = np.zeros(out.shape[0])
        for d in np.unique(longer):  # each distinct wait once, weighted by how often the map has it
            self._wait_override = float(d) - standing_s
            self.profile(0.0, position_m, standing_s, one)
            acc += one * float(np.count_nonzero(longer == d))
        self._wait_override = None
        out[:] = acc / longer.size
        return out

    def _expected_wait(self, standing_s: float) -> float:
        """E[D - t | D > t] over the map's dwells D [s], t = ``standing_s`` (0: none longer)."""
        longer = self._waits[self._waits > standing_s]
        return float(np.mean(longer)) - standing_s if longer.size else 0.0

    def _forget_plans(self) -> None:
        # anchor[k]: the step whose plan gives the preview of step k (filled in order, so the
        # preview of a step does not depend on the order of the calls)
        self._anchor = [-1] * max(self._last, 0)
        self._plans: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._done = -1
        self.replans = 0

    def set_blend(self, blend_s: float) -> None:
        """The time constant [s] with which the present acceleration fades into the map's
        profile (0: the map alone). Sample t_{k+1+i} (i >= 1) weighs the extrapolation
        v(t_{k+1}) + a_k tau (1 - e^(-i dt / tau)) by e^(-i dt / tau)."""
        if not (isinstance(blend_s, (int, float)) and math.isfinite(blend_s) and 0.0 <= blend_s <= 60.0):
            raise StrategyError(f"route preview: blend_s must be in 0 .. 60 s, got {blend_s!r}")
        self.blend_s = float(blend_s)
        tau = self.blend_s if self.blend_s > 0.0 else 1.0
        t = np.arange(1, self.horizon_steps + PLAN_EXTRA_STEPS) * self.time_step_s
        self._blend_w = np.exp(-t / tau)
        self._blend_g = tau * (1.0 - np.exp(-t / tau))
        if hasattr(self, "_anchor"):
            self._forget_plans()

    def _build_nodes(self) -> None:
        """Nodes along the road: every stop and every zone start; per node its dwell (None:
        no stop), the speed of the leg that leads to it, and the speed to pass it at."""
        stops = self.route.stop_distance_m
        z_start, z_speed = self.route.speed_zones()
        x = np.union1d(stops, z_start[(z_start > 0.0) & (z_start < stops[-1])])
        # the zone of each leg (x[j-1], x[j]): the last zone starting at or before x[j-1]
        zi = np.searchsorted(z_start, x[:-1], "right") - 1
        leg = np.where(zi >= 0, z_speed[np.maximum(zi, 0)], z_speed[0]) if z_speed.size else np.ones(x.size - 1)
        z_acc, z_dec = self.route.zone_rates()
        zc = np.maximum(zi, 0)
        leg_a = z_acc[zc] if z_acc.size else np.full(x.size - 1, self._a)
        leg_b = z_dec[zc] if z_dec.size else np.full(x.size - 1, self._b)
        is_stop = np.isin(x, stops)
        dwell_of = dict(zip(stops.tolist(), self.route.dwell_s.tolist()))
        limit = np.zeros(x.size)
        for j in range(1, x.size - 1):
            limit[j] = 0.0 if is_stop[j] else min(leg[j - 1], leg[j])
        for j in range(x.size - 2, 0, -1):  # braking at b from the node must meet the next one
            limit[j] = min(limit[j], math.sqrt(limit[j + 1] ** 2 + 2.0 * leg_b[j] * (x[j + 1] - x[j])))
        self._nodes = x.tolist()
        self._node_dwell = [dwell_of[float(p)] if st else None for p, st in zip(x.tolist(), is_stop)]
        self._leg_speed = [0.0] + leg.tolist()  # _leg_speed[j]: the leg that ends at node j
        self._node_speed = limit.tolist()
        self._leg_a = [self._a] + leg_a.tolist()  # the rates of the leg that ends at node j
        self._leg_b = [self._b] + leg_b.tolist()

    def predict(self, k: int) -> np.ndarray:
        """float64 (H,): the predicted speed [m/s] at t_{k+1} .. t_{k+H} (0 beyond the end)."""
        if k < 0:
            raise StrategyError(f"route preview: step {k} < 0")
        out = np.zeros(self.horizon_steps)
        if k >= self._last:
            return out
        while self._done < k:  # the plans in step order: each step keeps the last or plans anew
            self._advance(self._done + 1)
        j = self._anchor[k]
        plan = self._plans[j][0] if j in self._plans else self._plan(j)[0]  # an old step's: planned again
        # the speed at t_{k+1} is the present demand's (exact), then the plan from t_{k+2} on
        out[0] = self._v[k + 1]
        out[1:] = plan[k - j + 1:k - j + self.horizon_steps]
        n_left = self._last - k  # samples t_{k+1} .. t_{last} exist
        if n_left < self.horizon_steps:
            out[n_left:] = 0.0
        return out

    def _advance(self, k: int) -> None:
        """Decide step k's plan: the last one, shifted, if the car follows it (within the
        tolerances) and it reaches t_{k+H}; else a new one from the state at t_{k+1}."""
        v1, s1 = self._v[k + 1], self._s[k + 1]
        j = self._anchor[k - 1] if k > 0 else -1
        if j >= 0 and self.replan_tol_m_s > 0.0 and k - j + self.horizon_steps <= self._plan_len:
            plan, pos = self._plans[j]
            # the speed, the position and the present acceleration (which the plan's first
            # seconds follow: a kept plan must not lose that)
            acc_off = abs((plan[k - j] - plan[k - j - 1]) - (v1 - self._v[k])) / self.time_step_s if k > j else 0.0
            if abs(plan[k - j] - v1) <= self.replan_tol_m_s and abs(pos[k - j] - s1) <= self.replan_tol_m \
                    and acc_off <= self.replan_tol_m_s2:
                self._anchor[k] = j
                self._done = k
                return
        self._plans[k] = self._plan(k)
        self._anchor[k] = k
        self._done = k
        self.replans += 1
        # plans no later step can use any more
        for old in [a for a in self._plans if a < k - self._plan_len]:
            del self._plans[old]

    def _plan(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The profile from the state at t_{k+1}: speeds [m/s] at t_{k+1} .. t_{k+L} (L the
        plan's length) and the positions [m] they imply (trapezoid from s(t_{k+1}))."""
        # anchored on the present step's demand, which every EMS is given: it fixes the speed at
        # t_{k+1} and the distance to it (measured: the profile from t_k alone was 1-2.4 km/h off
        # at 1 s and the mpc's fuel gap on cadc_urban 9.6 %)
        v1 = self._v[k + 1]
        plan = np.zeros(self._plan_len)
        plan[0] = v1
        if self.dwell == "mixture" and v1 <= STOP_SPEED_M_S and self._waits.size:
            self._mixture(self._s[k + 1], self._stand[k + 1], plan[1:])
        else:
            self.profile(v1, self._s[k + 1], self._stand[k + 1], plan[1:])
        if self.blend_s > 0.0:
            # the next seconds follow the present acceleration, fading into the map's profile
            a_k = (v1 - self._v[k]) / self.time_step_s
            n = self._plan_len - 1
            w, g = self._blend_w[:n], self._blend_g[:n]
            plan[1:] = w * np.maximum(v1 + a_k * g, 0.0) + (1.0 - w) * plan[1:]
        if self.lattice_m_s > 0.0:
            # speeds on a lattice: a plan made anew shares most of its stage demands (v, a) with
            # the plans before it, which the mpc's stage cache then holds
            q = self.lattice_m_s
            plan[1:] = np.round(plan[1:] / q) * q
        pos = np.empty(self._plan_len)
        pos[0] = self._s[k + 1]
        pos[1:] = self._s[k + 1] + np.cumsum(0.5 * (plan[:-1] + plan[1:]) * self.time_step_s)
        return plan, pos

    def profile(self, speed_m_s: float, position_m: float, standing_s: float, out: np.ndarray) -> np.ndarray:
        """Fill ``out`` (length <= H) with the map's profile from the state (speed [m/s],
        distance from the start [m], time standing [s]) at the samples dt, 2 dt, ... ahead.

        The state may be any car's (not only the trace's), so a node can feed the plant's
        actual speed and odometer.
        """
        stops = self._stops
        nodes = self._nodes
        n_out = out.shape[0]
        times = self._times
        t0 = 0.0  # start of the current piece, relative to t_k
        i = 0     # next sample to fill
        v0 = float(speed_m_s)
        s0 = float(position_m)
        m = len(nodes)
        if v0 <= STOP_SPEED_M_S and self._wait_override is not None:  # one wait of the mixture
            j = _nearest(stops, s0)
            if abs(stops[j] - s0) <= STOP_MATCH_M:
                s0 = stops[j]
            v0 = 0.0
            wait = self._wait_override
            t1 = max(wait, 0.0)
            while i < n_out and times[i] <= t1:
                out[i] = 0.0
                i += 1
            t0 = t1
        elif v0 <= STOP_SPEED_M_S:
            j = _nearest(stops, s0)
            if abs(stops[j] - s0) <= STOP_MATCH_M:
                if j == len(stops) - 1:
                    out[:] = 0.0
                    return out
                wait = (self._dwell[j] - standing_s if self.dwell == "stop"
                        else self._expected_wait(standing_s))
                s0 = stops[j]
            elif self.dwell == "stop":  # standing where the map has no stop: the typical dwell, then on
                wait = self._median_dwell - standing_s
            else:
                wait = self._expected_wait(standing_s)
            v0 = 0.0
            t1 = max(wait, 0.0)
            while i < n_out and times[i] <= t1:
                out[i] = 0.0
                i += 1
            t0 = t1
        target = _first_beyond(nodes, s0)
        while i < n_out:
            if target >= m:  # past the destination: the car stands
                out[i:] = 0.0
                return out
            pieces, v_end = _leg(v0, nodes[target] - s0, self._leg_speed[target], self._node_speed[target],
                                 self._leg_a[target], self._leg_b[target])
            for dur, vs, acc in pieces:
                t1 = t0 + dur
                while i < n_out and times[i] <= t1:
                    x = vs + acc * (times[i] - t0)
                    out[i] = x if x > 0.0 else 0.0
                    i += 1
                t0 = t1
                if i >= n_out:
                    return out
            dwell = self._node_dwell[target]
            if dwell is not None:  # at rest at a stop: its dwell (the destination: for good)
                if target == m - 1:
                    out[i:] = 0.0
                    return out
                t1 = t0 + dwell
                while i < n_out and times[i] <= t1:
                    out[i] = 0.0
                    i += 1
                t0 = t1
                v_end = 0.0
            s0 = nodes[target]
            v0 = v_end
            target += 1
        return out


def _nearest(stops: list[float], s: float) -> int:
    j = _first_beyond(stops, s)
    if j >= len(stops):
        return len(stops) - 1
    if j > 0 and s - stops[j - 1] <= stops[j] - s:
        return j - 1
    return j


def _first_beyond(stops: list[float], s: float) -> int:
    """Index of the first stop strictly beyond ``s`` (len(stops) if none)."""
    lo, hi = 0, len(stops)
    while lo < hi:
        mid = (lo + hi) // 2
        if stops[mid] <= s:
            lo = mid + 1
        else:
            hi = mid
    return lo


def _leg(v0: float, dist: float, vc: float, ve: float, a: float,
         b: float) -> tuple[list[tuple[float, float, float]], float]:
    """Pieces (duration [s], start speed [m/s], acceleration [m/s^2]) that take a car at
    ``v0`` over ``dist`` metres in a zone of speed ``vc`` to arrive at ``ve`` <= ``vc``: to
    ``vc`` at rate ``a`` (or ``-b`` from above), cruise, brake at ``b`` (module docstring);
    and the speed it arrives at (below ``ve`` when it cannot accelerate to it)."""
    if dist <= 0.0:
        return [], v0
    if v0 * v0 - ve * ve >= 2.0 * b * dist:  # too fast for b: brake at the rate that meets ve there
        rate = (v0 * v0 - ve * ve) / (2.0 * dist)
        return [((v0 - ve) / rate, v0, -rate)], ve
    if v0 > vc:  # slow to the zone's speed at b, cruise, brake
        d1 = (v0 * v0 - vc * vc) / (2.0 * b)
        d3 = (vc * vc - ve * ve) / (2.0 * b)
        return [((v0 - vc) / b, v0, -b), ((dist - d1 - d3) / vc, vc, 0.0), ((vc - ve) / b, vc, -b)], ve
    if v0 * v0 + 2.0 * a * dist <= ve * ve:  # cannot reach ve: accelerate all the way
        v1 = math.sqrt(v0 * v0 + 2.0 * a * dist)
        return [((v1 - v0) / a, v0, a)], v1
    vp = math.sqrt((2.0 * a * b * dist + b * v0 * v0 + a * ve * ve) / (a + b))
    if vp <= vc:  # too short to reach the zone's speed
        return [((vp - v0) / a, v0, a), ((vp - ve) / b, vp, -b)], ve
    d1 = (vc * vc - v0 * v0) / (2.0 * a)
    d3 = (vc * vc - ve * ve) / (2.0 * b)
    return [((vc - v0) / a, v0, a), ((dist - d1 - d3) / vc, vc, 0.0), ((vc - ve) / b, vc, -b)], ve


def make(cycle: Any, horizon_steps: int, *, route: Route | str | os.PathLike | None = None,
         zone_length_m: float | None = None, blend_s: float = BLEND_S, replan_tol_m_s: float = REPLAN_TOL_M_S,
         replan_tol_m: float = REPLAN_TOL_M, replan_tol_m_s2: float = REPLAN_TOL_M_S2, dwell: str = DWELL, lattice_m_s: float = LATTICE_M_S,
         **options: Any) -> RoutePreview:
    """The route preview of ``cycle``.

    Parameters
    ----------
    cycle : mhems.cycles.Cycle
        The drive (its past at each step gives the car's speed, position and standstill).
    horizon_steps : int
        H.
    route : Route, path or None
        The map: a ``Route``, a route JSON file, or None (drawn from ``cycle`` itself).
    zone_length_m : float or None
        With ``route`` None: the speed zones of the drawn map (``extract_route``; default
        its ``ZONE_LENGTH_M``; 0: one cruise speed per stop-to-stop segment).
    blend_s : float
        Time constant of the fade from the present acceleration into the map's profile
        (``BLEND_S``; 0: the map's profile alone).
    replan_tol_m_s, replan_tol_m, replan_tol_m_s2 : float
        Keep the last plan while the car's speed, position and present acceleration stay
        within these of it (``REPLAN_TOL_M_S``, ``REPLAN_TOL_M``, ``REPLAN_TOL_M_S2``;
        ``replan_tol_m_s`` 0: re-plan every step).
    dwell : {"mixture", "expected", "stop"}
        A stop's predicted dwell (``RoutePreview.set_dwell``; default ``DWELL``): standing,
        the expected speed over the map's dwells given the time stood; the expected dwell;
        or the map's own dwell of that stop (a timetable: a bus line, a test bench).
    lattice_m_s : float
        Round the planned speeds to multiples of this [m/s] (``LATTICE_M_S``; 0: not rounded).

    Raises
    ------
    StrategyError
        An unknown option, a ``route`` of another type, or ``zone_length_m`` with a
        ``route`` given.
    CycleError
        A ``zone_length_m`` out of range.
    FileFormatError
        A route file that cannot be read or is not a valid route.
    """
    if options:
        raise StrategyError(f"route preview: unknown option {sorted(options)[0]!r} (it takes: route, "
                            f"zone_length_m, blend_s, replan_tol_m_s, replan_tol_m, replan_tol_m_s2, dwell, lattice_m_s)")
    if zone_length_m is not None and route is not None:
        raise StrategyError("route preview: zone_length_m is for a route drawn from the cycle; a given route "
                            "has its own zones (mhems route CYCLE --zone-length-m M --out FILE.json)")
    if route is None:
        from mhems.route import ZONE_LENGTH_M

        z = ZONE_LENGTH_M if zone_length_m is None else (zone_length_m or None)
        route = extract_route(cycle, zone_length_m=z)
    elif isinstance(route, (str, os.PathLike)):
        route = load_route(route)
    elif not isinstance(route, Route):
        raise StrategyError(f"route preview: route must be a Route or the path of a route JSON, got "
                            f"{type(route).__name__}")
    preview = RoutePreview(cycle, horizon_steps, route)
    preview.set_blend(blend_s)
    preview.set_dwell(dwell)
    preview.set_lattice(lattice_m_s)
    preview.set_replan_tolerance(replan_tol_m_s, replan_tol_m, replan_tol_m_s2)
    return preview
