"""The route model: what a navigation map knows of a road, drawn from a drive (pure).

A ``Route`` is the stops along a road (their distance from the start [m] and the time the
car typically stands there [s]), the cruise speed of each stop-to-stop segment [m/s], and
the typical acceleration and braking rates [m/s^2]. It does not hold the driver's trace:
the ``route`` preview (``mhems.preview.route``) rebuilds a speed profile from it by
kinematics, from the car's actual speed and position.

``extract_route(cycle)`` draws the route from a trace (``mhems route CYCLE``):

* a **stop** is every standstill (a maximal run of samples at <= ``STOP_SPEED_M_S``), at
  the distance travelled when the car came to rest (trapezoid integration of the samples);
  its dwell is the time it stood there (first to last sample of the run). The route
  always begins with a stop at 0 m (dwell 0 when the trace starts rolling) and ends with
  one at the destination (the trace's whole distance; dwell 0 when it ends rolling): the
  car stands there for good;
* a segment's **cruise speed** is the ``cruise_quantile`` (default 0.9) quantile of its
  moving samples' speeds: near the top speed the driver holds, not dragged down by the
  launch and the braking at both ends, and not the single highest sample of a spike;
* **speed zones** (``zones="changepoint"``, the default; ``zone_length_m`` the shortest
  zone, default ``ZONE_LENGTH_M`` = 200 m; None: off): what a map's speed limits and
  per-link typical speeds give on a road whose speed changes between two stops (the NEDC's
  extra-urban part: 70, 50, 70, 100, 120 km/h without a stop). Per segment, the launch
  from the stop (steps above the rate threshold, through gear-change pauses of up to
  ``PAUSE_STEPS``) and the final braking are left out, and the rest is fitted with a
  piecewise-constant speed over distance by least squares (dynamic programming over the
  cut points), each zone at least ``zone_length_m`` long, each new zone paying
  ``zone_penalty`` (default ``ZONE_PENALTY_M2_S``) of squared error; a zone's speed is the
  median of its samples (its plateau, not the ramps at its ends). A fitted cut lies where
  the ramp between two zones passes their mean speed vm; it is moved to where a limit sign
  stands, by the ramp's distance at the typical rate: back to where the car leaves the
  lower speed (up, (vm^2 - v1^2) / 2a) or on to where it has reached it (down,
  (vm^2 - v2^2) / 2b). A segment whose cruise is shorter than two zones is one zone at
  its mean speed. ``zones="fixed"`` is the map before: each segment cut in pieces of about
  ``zone_length_m``, each at the ``cruise_quantile`` of its moving speeds. Without zones a
  segment is one zone at its cruise speed;
* the **typical rates** are the medians of the step accelerations above
  ``rate_threshold_m_s2`` (default 0.1 m/s^2) and of the decelerations below minus it:
  the threshold leaves out cruising, whose small jitter would pull both medians to 0.
  With change-point zones each zone also has its own (the same medians over the steps
  that start in it; the route's where it has fewer than ``MIN_RATE_STEPS``): a launch onto
  a fast road is harder than one in town.

JSON: ``Route.to_dict`` / ``Route.from_dict`` (strict: unknown or missing keys, a wrong
type, distances that do not increase, a non-positive speed or rate are refused naming the
key and value), ``load_route(path)`` and ``save_route(route, path)``::

    {"format": "mhems-route", "format_version": 1, "name": "nedc",
     "accel_m_s2": 0.7, "decel_m_s2": 0.8,
     "stops": [{"distance_m": 0.0, "dwell_s": 11.0}, ...],
     "segments": [{"from_m": 0.0, "to_m": 46.6, "cruise_speed_m_s": 4.17}, ...],
     "source": {...}}

``segments[i]`` runs from ``stops[i]`` to ``stops[i + 1]``; it may hold ``"zones":
[{"from_m": ..., "speed_m_s": ..., "accel_m_s2": ..., "decel_m_s2": ...}, ...]`` (the
first from the segment's start, in increasing distance, each to the next or the segment's
end; the two rates optional, the route's where a zone has none). ``source`` (optional,
free form) says what the route was drawn from.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mhems import strict_json
from mhems.errors import CycleError, FileFormatError, short_repr

FORMAT = "mhems-route"
FORMAT_VERSION = 1
#: A sample at or below this speed is standstill [m/s] (the SDP chain's standstill cell).
STOP_SPEED_M_S = 0.05
#: Default quantile of a segment's moving speeds taken as its cruise speed.
CRUISE_QUANTILE = 0.9
#: Step accelerations within +-this are cruising, left out of the typical rates [m/s^2].
RATE_THRESHOLD_M_S2 = 0.1
#: Largest route file read [bytes] (a route of 10 000 stops is under 1 MB).
MAX_BYTES = 16 << 20
#: Largest speed and rate a route may hold (same bound as ``check_preview``) [m/s, m/s^2].
MAX_SPEED_M_S = 100.0
MAX_RATE_M_S2 = 20.0
#: Default shortest speed zone [m] (``zones="fixed"``: the zone length): about a city block,
#: a map's link. Measured, the route preview's error at 15 s, mean of the five paper cycles:
#: 8.7 km/h with fixed zones of 500 m, 7.3 with change-point zones of at least 500 m, 6.0
#: of at least 200 m (5.3 of 150 m); on NEDC 13.7 km/h with one speed per segment.
ZONE_LENGTH_M = 200.0
#: How speed zones are placed: at the trace's speed changes, or every ``zone_length_m``.
ZONE_MODES = ("changepoint", "fixed")
#: Default squared speed error [(m/s)^2 s] a change-point zone must save to be its own.
ZONE_PENALTY_M2_S = 20.0
#: The longest pause [steps] within a launch or a final braking (a gear change: NEDC's 2 s).
PAUSE_STEPS = 2
#: Fewest steps above the rate threshold that give a zone its own typical rate.
MIN_RATE_STEPS = 3

_TOP_KEYS = {"format", "format_version", "name", "accel_m_s2", "decel_m_s2", "stops", "segments"}
_OPTIONAL_KEYS = {"source"}


@dataclass(frozen=True, eq=False)
class Route:
    """Stops, segment speeds and typical rates of one road.

    Attributes
    ----------
    name : str
        What the route is of (the cycle it was drawn from).
    stop_distance_m : ndarray
        (m,) distance of each stop from the start [m], strictly increasing, the first 0.
    dwell_s : ndarray
        (m,) typical time the car stands at each stop [s] (the last stop: the destination).
    cruise_speed_m_s : ndarray
        (m - 1,) cruise speed of the segment from stop i to stop i + 1 [m/s], > 0.
    accel_m_s2, decel_m_s2 : float
        Typical acceleration and braking rate [m/s^2], both > 0.
    source : dict
        How the route was made (free form; kept through the JSON round trip).
    zone_start_m, zone_speed_m_s : ndarray or None
        Speed zones: (z,) start of each [m] (increasing, the stops among them) and its
        speed [m/s]; each runs to the next zone's start. None: one zone per segment at its
        cruise speed (``speed_zones``).
    zone_accel_m_s2, zone_decel_m_s2 : ndarray or None
        (z,) each zone's typical acceleration and braking rate [m/s^2] (> 0). None: the
        route's ``accel_m_s2`` / ``decel_m_s2`` everywhere (``zone_rates``).
    """

    name: str
    stop_distance_m: np.ndarray
    dwell_s: np.ndarray
    cruise_speed_m_s: np.ndarray
    accel_m_s2: float
    decel_m_s2: float
    source: dict[str, Any] = field(default_factory=dict)
    zone_start_m: np.ndarray | None = None
    zone_speed_m_s: np.ndarray | None = None
    zone_accel_m_s2: np.ndarray | None = None
    zone_decel_m_s2: np.ndarray | None = None

    @property
    def n_stops(self) -> int:
        return int(self.stop_distance_m.size)

    @property
    def length_m(self) -> float:
        """Distance from the start to the destination (the last stop) [m]."""
        return float(self.stop_distance_m[-1])

    def speed_zones(self) -> tuple[np.ndarray, np.ndarray]:
        """(start [m], speed [m/s]) of every speed zone, in increasing distance; without
        zones, the segments (start at each stop but the last, its cruise speed)."""
        if self.zone_start_m is None or self.zone_speed_m_s is None:
            return self.stop_distance_m[:-1].copy(), self.cruise_speed_m_s.copy()
        return self.zone_start_m, self.zone_speed_m_s

    def zone_rates(self) -> tuple[np.ndarray, np.ndarray]:
        """(acceleration, braking rate) [m/s^2] of every zone of ``speed_zones``: the zone's
        own where the map has them, else the route's typical rates."""
        n = self.speed_zones()[0].size
        acc = self.zone_accel_m_s2 if self.zone_accel_m_s2 is not None and self.zone_accel_m_s2.size == n else None
        dec = self.zone_decel_m_s2 if self.zone_decel_m_s2 is not None and self.zone_decel_m_s2.size == n else None
        return (np.full(n, float(self.accel_m_s2)) if acc is None else acc,
                np.full(n, float(self.decel_m_s2)) if dec is None else dec)

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (module docstring); ``from_dict`` reads it back unchanged."""
        d = self.stop_distance_m.tolist()
        segs = [{"from_m": d[i], "to_m": d[i + 1], "cruise_speed_m_s": v}
                for i, v in enumerate(self.cruise_speed_m_s.tolist())]
        if self.zone_start_m is not None and self.zone_speed_m_s is not None:
            zs, zv = self.zone_start_m.tolist(), self.zone_speed_m_s.tolist()
            za = None if self.zone_accel_m_s2 is None else self.zone_accel_m_s2.tolist()
            zd = None if self.zone_decel_m_s2 is None else self.zone_decel_m_s2.tolist()
            seg_of = np.searchsorted(self.stop_distance_m, self.zone_start_m, "right") - 1
            for z, (x, v) in enumerate(zip(zs, zv)):
                zone = {"from_m": x, "speed_m_s": v}
                if za is not None:
                    zone["accel_m_s2"] = za[z]
                if zd is not None:
                    zone["decel_m_s2"] = zd[z]
                segs[int(seg_of[z])].setdefault("zones", []).append(zone)
        return {
            "format": FORMAT, "format_version": FORMAT_VERSION, "name": self.name,
            "accel_m_s2": float(self.accel_m_s2), "decel_m_s2": float(self.decel_m_s2),
            "stops": [{"distance_m": x, "dwell_s": w} for x, w in zip(d, self.dwell_s.tolist())],
            "segments": segs,
            "source": dict(self.source),
        }

    @classmethod
    def from_dict(cls, data: Any, *, where: str = "route") -> "Route":
        """Validate and read the JSON form.

        Raises
        ------
        FileFormatError
            Naming ``where`` and the key: not an object, another format or version, a
            missing or unknown key, a wrong type, non-increasing stop distances, the first
            stop not at 0, a segment that does not join its stops, a speed, rate or dwell
            out of range.
        """
        if not isinstance(data, dict):
            raise FileFormatError(f"{where}: a route must be a JSON object, got {type(data).__name__}")
        if data.get("format") != FORMAT:
            raise FileFormatError(f"{where}: not an mhems route (format {short_repr(data.get('format'))}, "
                                  f"expected {FORMAT!r})")
        if data.get("format_version") != FORMAT_VERSION:
            raise FileFormatError(f"{where}: route format version {short_repr(data.get('format_version'))}; "
                                  f"this mhems reads version {FORMAT_VERSION}")
        _keys(data, _TOP_KEYS, where, optional=_OPTIONAL_KEYS)
        name = data["name"]
        if not isinstance(name, str):
            raise FileFormatError(f"{where}: name must be a string, got {short_repr(name)}")
        source = data.get("source", {})
        if not isinstance(source, dict):
            raise FileFormatError(f"{where}: source must be an object, got {short_repr(source)}")
        accel = _number(data["accel_m_s2"], f"{where}: accel_m_s2", 0.0, MAX_RATE_M_S2, open_low=True)
        decel = _number(data["decel_m_s2"], f"{where}: decel_m_s2", 0.0, MAX_RATE_M_S2, open_low=True)
        stops = data["stops"]
        if not isinstance(stops, list) or not stops:
            raise FileFormatError(f"{where}: stops must be a non-empty list, got {short_repr(stops)}")
        dist, dwell = [], []
        for i, s in enumerate(stops):
            key = f"{where}: stops[{i}]"
            _keys(s, {"distance_m", "dwell_s"}, key)
            dist.append(_number(s["distance_m"], f"{key}.distance_m", 0.0, math.inf))
            dwell.append(_number(s["dwell_s"], f"{key}.dwell_s", 0.0, math.inf))
            if i == 0 and dist[0] != 0.0:
                raise FileFormatError(f"{key}.distance_m: the first stop is the start, 0 m, got {dist[0]!r}")
            if i and dist[i] <= dist[i - 1]:
                raise FileFormatError(f"{key}.distance_m: {dist[i]!r} m is not beyond the previous stop "
                                      f"({dist[i - 1]!r} m); stops must be in increasing distance")
        segs = data["segments"]
        if not isinstance(segs, list) or len(segs) != len(stops) - 1:
            raise FileFormatError(f"{where}: segments must be a list of {len(stops) - 1} (one per pair of "
                                  f"consecutive stops), got {short_repr(segs)}")
        speeds: list[float] = []
        z_start: list[float] = []
        z_speed: list[float] = []
        z_acc: list[float] = []
        z_dec: list[float] = []
        any_zones = any(isinstance(s, dict) and "zones" in s for s in segs)
        for i, s in enumerate(segs):
            key = f"{where}: segments[{i}]"
            _keys(s, {"from_m", "to_m", "cruise_speed_m_s"}, key, optional={"zones"})
            for k, want in (("from_m", dist[i]), ("to_m", dist[i + 1])):
                got = _number(s[k], f"{key}.{k}", 0.0, math.inf)
                if abs(got - want) > 1e-6 * max(1.0, abs(want)):
                    raise FileFormatError(f"{key}.{k}: {got!r} m, but the stop it joins is at {want!r} m")
            speeds.append(_number(s["cruise_speed_m_s"], f"{key}.cruise_speed_m_s", 0.0, MAX_SPEED_M_S,
                                  open_low=True))
            if not any_zones:
                continue
            zones = s.get("zones", [{"from_m": dist[i], "speed_m_s": speeds[-1]}])
            if not isinstance(zones, list) or not zones:
                raise FileFormatError(f"{key}.zones: must be a non-empty list, got {short_repr(zones)}")
            for j, z in enumerate(zones):
                zk = f"{key}.zones[{j}]"
                _keys(z, {"from_m", "speed_m_s"}, zk, optional={"accel_m_s2", "decel_m_s2"})
                x = _number(z["from_m"], f"{zk}.from_m", 0.0, math.inf)
                if j == 0 and abs(x - dist[i]) > 1e-6 * max(1.0, dist[i]):
                    raise FileFormatError(f"{zk}.from_m: the first zone starts at the segment's start "
                                          f"({dist[i]!r} m), got {x!r}")
                if j and not z_start[-1] < x < dist[i + 1]:
                    raise FileFormatError(f"{zk}.from_m: {x!r} m must lie beyond the previous zone "
                                          f"({z_start[-1]!r} m) and before the segment's end ({dist[i + 1]!r} m)")
                z_start.append(dist[i] if j == 0 else x)
                z_speed.append(_number(z["speed_m_s"], f"{zk}.speed_m_s", 0.0, MAX_SPEED_M_S, open_low=True))
                # a zone without its own rates has the route's (a map that knows some only)
                z_acc.append(_number(z["accel_m_s2"], f"{zk}.accel_m_s2", 0.0, MAX_RATE_M_S2, open_low=True)
                             if "accel_m_s2" in z else accel)
                z_dec.append(_number(z["decel_m_s2"], f"{zk}.decel_m_s2", 0.0, MAX_RATE_M_S2, open_low=True)
                             if "decel_m_s2" in z else decel)
        zs = np.array(z_start, dtype=np.float64) if any_zones else None
        zv = np.array(z_speed, dtype=np.float64) if any_zones else None
        rated = any_zones and any(isinstance(z, dict) and ("accel_m_s2" in z or "decel_m_s2" in z)
                                  for sg in segs for z in sg.get("zones", []))
        za = np.array(z_acc, dtype=np.float64) if rated else None
        zd = np.array(z_dec, dtype=np.float64) if rated else None
        return cls(name, np.array(dist, dtype=np.float64), np.array(dwell, dtype=np.float64),
                   np.array(speeds, dtype=np.float64), accel, decel, dict(source), zs, zv, za, zd)


def _keys(obj: Any, keys: set[str], where: str, optional: set[str] = frozenset()) -> None:
    """``obj`` is an object with every key of ``keys``, perhaps some of ``optional`` and no
    other; else FileFormatError naming ``where`` and the first missing or unknown key."""
    if not isinstance(obj, dict):
        raise FileFormatError(f"{where}: must be an object with keys {', '.join(sorted(keys))}, "
                              f"got {short_repr(obj)}")
    missing = sorted(keys - set(obj))
    if missing:
        raise FileFormatError(f"{where}: key {missing[0]!r} missing")
    extra = sorted(set(obj) - keys - optional, key=str)
    if extra:
        raise FileFormatError(f"{where}: unknown key {short_repr(extra[0])}")


def _number(value: Any, where: str, low: float, high: float, *, open_low: bool = False) -> float:
    """``value`` as a float in [low, high] (or (low, high] with ``open_low``); else FileFormatError."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise FileFormatError(f"{where}: must be a number, got {short_repr(value)}")
    x = float(value)
    if not math.isfinite(x) or x < low or (open_low and x <= low) or x > high:
        lo = f"> {low:g}" if open_low else f">= {low:g}"
        hi = "" if math.isinf(high) else f" and <= {high:g}"
        raise FileFormatError(f"{where}: must be finite, {lo}{hi}, got {short_repr(value)}")
    return x


def distance_travelled_m(cycle: Any) -> np.ndarray:
    """Distance from the start at each sample [m] (trapezoid: the car's odometer; causal,
    sample k uses samples 0..k only)."""
    v = np.asarray(cycle.speed_m_s, dtype=np.float64)
    out = np.zeros(v.size)
    if v.size > 1:
        out[1:] = np.cumsum(0.5 * (v[:-1] + v[1:]) * np.diff(cycle.time_s))
    return out


def standing_time_s(cycle: Any, stop_speed_m_s: float = STOP_SPEED_M_S) -> np.ndarray:
    """At each sample, how long the car has been standing [s] (0 when moving, and at the
    first standstill sample); causal, from the samples up to it only."""
    v = np.asarray(cycle.speed_m_s, dtype=np.float64)
    t = np.asarray(cycle.time_s, dtype=np.float64)
    out = np.zeros(v.size)
    since = None
    for k in range(v.size):
        if v[k] <= stop_speed_m_s:
            since = t[k] if since is None else since
            out[k] = t[k] - since
        else:
            since = None
    return out


def extract_route(cycle: Any, *, cruise_quantile: float = CRUISE_QUANTILE,
                  rate_threshold_m_s2: float = RATE_THRESHOLD_M_S2,
                  stop_speed_m_s: float = STOP_SPEED_M_S, zone_length_m: float | None = ZONE_LENGTH_M,
                  zones: str = "changepoint", zone_penalty: float = ZONE_PENALTY_M2_S) -> Route:
    """The route of a drive: its stops, segment speeds and typical rates (module docstring).

    Parameters
    ----------
    cycle : mhems.cycles.Cycle
        The drive.
    cruise_quantile : float
        Quantile in (0, 1] of a segment's moving speeds taken as its cruise speed.
    rate_threshold_m_s2 : float
        Accelerations within +-this are cruising and left out of the typical rates.
    stop_speed_m_s : float
        Samples at or below this speed are standstill.
    zone_length_m : float or None
        ``zones="changepoint"``: the shortest speed zone [m]; ``"fixed"``: cut each segment
        into zones of about this length. None: one zone per segment.
    zones : {"changepoint", "fixed"}
        Where the zones change: at the trace's own speed changes (a least-squares fit of a
        piecewise-constant speed over distance, module docstring), or every
        ``zone_length_m`` (the map before: fixed boxes at the segment's quantile).
    zone_penalty : float
        ``"changepoint"``: the squared error [(m/s)^2 s] a new zone must save.

    Returns
    -------
    Route

    Raises
    ------
    CycleError
        An option out of range (naming it), or a cycle that never accelerates or never
        brakes beyond the threshold while it moves (no typical rate to take).
    """
    if not (isinstance(cruise_quantile, (int, float)) and 0.0 < cruise_quantile <= 1.0):
        raise CycleError(f"cruise quantile must be in (0, 1], got {short_repr(cruise_quantile)}")
    if not (isinstance(rate_threshold_m_s2, (int, float)) and 0.0 <= rate_threshold_m_s2 < MAX_RATE_M_S2):
        raise CycleError(f"rate threshold must be in [0, {MAX_RATE_M_S2:g}) m/s^2, got "
                         f"{short_repr(rate_threshold_m_s2)}")
    if not (isinstance(stop_speed_m_s, (int, float)) and 0.0 <= stop_speed_m_s < 1.0):
        raise CycleError(f"standstill speed must be in [0, 1) m/s, got {short_repr(stop_speed_m_s)}")
    if zone_length_m is not None and not (isinstance(zone_length_m, (int, float)) and zone_length_m >= 10.0
                                          and math.isfinite(zone_length_m)):
        raise CycleError(f"speed zone length must be >= 10 m, got {short_repr(zone_length_m)}")
    if zones not in ZONE_MODES:
        raise CycleError(f"speed zones must be one of {', '.join(ZONE_MODES)}, got {short_repr(zones)}")
    if not (isinstance(zone_penalty, (int, float)) and 0.0 <= zone_penalty < math.inf):
        raise CycleError(f"speed zone penalty must be finite and >= 0, got {short_repr(zone_penalty)}")
    v = np.asarray(cycle.speed_m_s, dtype=np.float64)
    t = np.asarray(cycle.time_s, dtype=np.float64)
    s = distance_travelled_m(cycle)
    still = v <= stop_speed_m_s
    # runs of standstill samples: [first, last] inclusive
    edges = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(np.int8), [0]])))
    runs = list(zip(edges[0::2], edges[1::2] - 1))
    dist: list[float] = []
    dwell: list[float] = []
    if not runs or runs[0][0] != 0:  # starts rolling: the start is a stop of no dwell
        dist.append(0.0)
        dwell.append(0.0)
    for first, last in runs:
        d = 0.0 if first == 0 else float(s[first])
        if dist and d <= dist[-1]:  # standstill runs split by a crawl that moves no distance
            dwell[-1] += float(t[last] - t[first])
            continue
        dist.append(d)
        dwell.append(float(t[last] - t[first]))
    if not runs or runs[-1][1] != v.size - 1:  # ends rolling: the destination is where it ends
        if float(s[-1]) > dist[-1]:
            dist.append(float(s[-1]))
            dwell.append(0.0)
    speeds = []
    for i in range(len(dist) - 1):
        inside = (s >= dist[i]) & (s <= dist[i + 1]) & ~still
        seg = v[inside]
        speeds.append(float(np.quantile(seg, cruise_quantile)) if seg.size else
                      float((dist[i + 1] - dist[i]) / max(t[-1] - t[0], 1.0)))
    zs: np.ndarray | None = None
    zv: np.ndarray | None = None
    za: np.ndarray | None = None
    zd: np.ndarray | None = None
    name = getattr(cycle, "name", "route")
    if len(dist) == 1:  # a drive that never moves: no segment, no rate needed
        accel = decel = 1.0
    else:
        acc = np.asarray(cycle.step_accel_m_s2, dtype=np.float64)
        up, down = acc[acc > rate_threshold_m_s2], -acc[acc < -rate_threshold_m_s2]
        if not up.size or not down.size:
            raise CycleError(f"cycle {name!r}: no step {'accelerates' if not up.size else 'brakes'} beyond "
                             f"{rate_threshold_m_s2:g} m/s^2; no typical rate to draw a route from")
        accel, decel = float(np.median(up)), float(np.median(down))
    if zone_length_m is not None and len(dist) > 1 and zones == "changepoint":
        zs, zv = _changepoint_zones(v, s, still, acc, dist, speeds, zone_length_m, zone_penalty,
                                    rate_threshold_m_s2, accel, decel)
        za, zd = _zone_rates(acc, s, zs, rate_threshold_m_s2, accel, decel)
    elif zone_length_m is not None and len(dist) > 1:
        z_start: list[float] = []
        z_speed: list[float] = []
        for i in range(len(dist) - 1):
            n = max(1, int(round((dist[i + 1] - dist[i]) / zone_length_m)))
            cuts = np.linspace(dist[i], dist[i + 1], n + 1)
            for lo, hi in zip(cuts[:-1], cuts[1:]):
                seg = v[(s >= lo) & (s <= hi) & ~still]
                x = float(np.quantile(seg, cruise_quantile)) if seg.size else speeds[i]
                if z_start and lo > dist[i] and x == z_speed[-1]:
                    continue  # the same speed on: one zone
                z_start.append(float(lo))
                z_speed.append(x)
        zs, zv = np.array(z_start), np.array(z_speed)
    source = {"cycle": name, "cycle_sha256": getattr(cycle, "sha256", None), "cruise_quantile": cruise_quantile,
              "rate_threshold_m_s2": rate_threshold_m_s2, "stop_speed_m_s": stop_speed_m_s,
              "zone_length_m": zone_length_m, "zones": zones if zone_length_m is not None else None}
    if zones == "changepoint" and zone_length_m is not None:
        source["zone_penalty"] = zone_penalty
    return Route(name, np.array(dist), np.array(dwell), np.array(speeds), accel, decel, source, zs, zv, za, zd)


def _changepoint_zones(v: np.ndarray, s: np.ndarray, still: np.ndarray, acc: np.ndarray, dist: list[float],
                       speeds: list[float], min_len_m: float, penalty: float, thr: float, accel: float,
                       decel: float) -> tuple[np.ndarray, np.ndarray]:
    """The speed zones of every segment at the trace's own speed changes (module docstring):
    (start [m], speed [m/s]) of each, the first of a segment at its start."""
    z_start: list[float] = []
    z_speed: list[float] = []
    n = v.size
    for i in range(len(dist) - 1):
        idx = np.flatnonzero((s > dist[i]) & (s < dist[i + 1]) & ~still)
        if i == 0 and not still[0]:
            idx = np.flatnonzero((s < dist[1]) & ~still)
        if not idx.size:
            z_start.append(float(dist[i]))
            z_speed.append(float(speeds[i]))
            continue
        j0, j1 = int(idx[0]), int(idx[-1])
        # the launch (a > thr from the stop) and the final braking (a < -thr into the next) are
        # the typical rates' part of the profile, not a zone's speed
        # (through a gear change's pause of up to PAUSE_STEPS steps)
        lo = j0
        if j0 > 0 and still[j0 - 1]:
            while lo < j1 and lo < n - 1 and (acc[lo] > thr or np.any(acc[lo + 1:min(lo + 1 + PAUSE_STEPS, j1)] > thr)):
                lo += 1
        hi = j1
        if j1 < n - 1 and still[j1 + 1]:
            while hi > lo and (acc[hi - 1] < -thr or np.any(acc[max(hi - 1 - PAUSE_STEPS, lo):hi - 1] < -thr)):
                hi -= 1
        xs, vs = s[lo:hi + 1], v[lo:hi + 1]
        if hi < lo or xs.size < 2 or xs[-1] - xs[0] < 2.0 * min_len_m:
            z_start.append(float(dist[i]))
            z_speed.append(float(np.mean(vs)) if hi >= lo and vs.size else float(np.max(v[j0:j1 + 1])))
            continue
        cuts = _fit_pieces(xs, vs, min_len_m, penalty)
        seg_start = len(z_start)
        for c0, c1 in zip(cuts[:-1], cuts[1:]):
            z_start.append(float(dist[i]) if c0 == 0 else 0.5 * float(xs[c0 - 1] + xs[c0]))
            z_speed.append(float(np.median(vs[c0:c1])))  # the plateau, not the ramps at its ends
        # a speed limit changes where the car has reached the lower one, or starts to leave
        # the lower one: move each change from the fitted cut (where the ramp between the two
        # speeds passes their mean, vm) to there, by the ramp's distance at the typical rate
        for z in range(seg_start + 1, len(z_start)):
            v1, v2 = z_speed[z - 1], z_speed[z]
            vm = 0.5 * (v1 + v2)
            shift = (vm * vm - v2 * v2) / (2.0 * decel) if v2 < v1 else -(vm * vm - v1 * v1) / (2.0 * accel)
            lo_x = z_start[z - 1] + 1.0
            hi_x = (z_start[z + 1] if z + 1 < len(z_start) else float(dist[i + 1])) - 1.0
            z_start[z] = min(max(z_start[z] + shift, lo_x), hi_x)
    return np.array(z_start), np.array(z_speed)


def _fit_pieces(x: np.ndarray, y: np.ndarray, min_len: float, penalty: float) -> list[int]:
    """Cut points 0 = c_0 < ... < c_m = len(y) of the least-squares piecewise-constant fit
    of ``y`` over ``x`` with ``penalty`` per piece, each piece spanning >= ``min_len`` of x
    (dynamic programming over the cut points, O(n^2))."""
    n = y.size
    c1 = np.concatenate([[0.0], np.cumsum(y)])
    c2 = np.concatenate([[0.0], np.cumsum(y * y)])
    best = np.full(n + 1, np.inf)
    best[0] = 0.0
    arg = np.zeros(n + 1, dtype=np.int64)
    for j in range(1, n + 1):
        # pieces y[i:j] that span min_len: x[j-1] - x[i] >= min_len
        i_max = int(np.searchsorted(x, x[j - 1] - min_len, "right"))  # i < i_max
        if i_max <= 0:
            continue
        i = np.arange(i_max)
        m = j - i
        sse = (c2[j] - c2[i]) - (c1[j] - c1[i]) ** 2 / m
        tot = best[i] + sse + penalty
        k = int(np.argmin(tot))
        best[j], arg[j] = tot[k], k
    if not np.isfinite(best[n]):
        return [0, n]
    cuts = [n]
    while cuts[-1] > 0:
        cuts.append(int(arg[cuts[-1]]))
    return cuts[::-1]


def _zone_rates(acc: np.ndarray, s: np.ndarray, zs: np.ndarray, thr: float, accel: float,
                decel: float) -> tuple[np.ndarray, np.ndarray]:
    """Each zone's typical rates: the medians of the step accelerations above ``thr`` and of
    the decelerations below minus it of the steps that start in the zone; the route's own
    where a zone has fewer than ``MIN_RATE_STEPS`` of them."""
    zone_of = np.searchsorted(zs, s[:-1], "right") - 1
    za = np.full(zs.size, accel)
    zd = np.full(zs.size, decel)
    for z in range(zs.size):
        a = acc[zone_of == z]
        up, down = a[a > thr], -a[a < -thr]
        if up.size >= MIN_RATE_STEPS:
            za[z] = float(np.median(up))
        if down.size >= MIN_RATE_STEPS:
            zd[z] = float(np.median(down))
    return za, zd


def load_route(path: str | os.PathLike) -> Route:
    """Read a route JSON file (``mhems route CYCLE --out FILE.json``).

    Raises
    ------
    FileFormatError
        Naming the file (and line and column for bad JSON): unreadable, not UTF-8, not
        JSON, or not a valid route (``Route.from_dict``).
    """
    from mhems.textfiles import read_text_file

    text = read_text_file(path, what="route", error=FileFormatError, max_bytes=MAX_BYTES)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise FileFormatError(f"{path}:{exc.lineno}:{exc.colno}: not JSON: {exc.msg}") from None
    except RecursionError:
        raise FileFormatError(f"{path}: JSON nested too deeply") from None
    return Route.from_dict(data, where=str(path))


def save_route(route: Route, path: str | os.PathLike) -> Path:
    """Write the route as JSON, atomically (temp file + rename).

    Raises
    ------
    FileFormatError
        If the file cannot be written.
    """
    from mhems.atomic import atomic_path

    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path, fsync=False) as tmp:
            tmp.write_text(strict_json.dumps(route.to_dict(), indent=2) + "\n", encoding="utf-8")
    except OSError as exc:
        raise FileFormatError(f"{path}: cannot write route: {exc.strerror or exc}") from None
    return path


__all__ = ["CRUISE_QUANTILE", "FORMAT", "FORMAT_VERSION", "RATE_THRESHOLD_M_S2", "Route", "STOP_SPEED_M_S",
           "distance_travelled_m", "extract_route", "load_route", "save_route", "standing_time_s"]
