"""Drive cycles: CSV files ``time_s,speed_kmh`` at 1 Hz from t = 0, validated on load.

A cycle is named by its file stem in ``cycles/`` (``nedc``, ``ftp75``, ``jc08``,
``wltc_class3b_lmh`` = the paper's WLTP low + medium + high, ``cadc_urban``, ...) or given as
the path of a user's CSV in the same format.

Example
-------
>>> from mhems.cycles import load_cycle
>>> c = load_cycle("nedc")
>>> c.n_steps, round(c.distance_km, 3)
(1180, 11.013)
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mhems.errors import CycleError, ParameterError, short_repr
from mhems.paths import CYCLES_DIR
from mhems.textfiles import read_text_file

if TYPE_CHECKING:
    from mhems.params import PlantParams

HEADER = ("time_s", "speed_kmh")
KMH = 1.0 / 3.6  # m/s per km/h
#: Highest speed a cycle may ask for [km/h]: above every road car's top speed that the model's
#: maps cover (the shipped cycles peak at 131.3 km/h, WLTC class 3b).
MAX_SPEED_KMH = 250.0
#: Largest |acceleration| between two samples a cycle may ask for [m/s^2] (1 Hz: 36 km/h in
#: one second): about 1 g, what tyres on dry asphalt give; the shipped cycles stay within
#: 3.8 m/s^2 (US06). A trace beyond it is not a drive a car can follow.
MAX_ACCEL_M_S2 = 10.0
#: Most samples a cycle may have: 48 h at 1 Hz, far beyond any drive (the longest shipped
#: cycle has 1 800). Bounds the work a command takes on before it starts.
MAX_CYCLE_SAMPLES = 172_801

#: Cycles of the paper that are not public: listed, never invented.
MISSING = {"ehv": "sportive Eindhoven cycle of the paper: a measured trace that was never published"}

#: The paper's five public cycles, in the order of its Fig. 6.
PAPER_CYCLES = ("nedc", "ftp75", "jc08", "wltc_class3b_lmh", "cadc_urban")


@dataclass(frozen=True, eq=False)
class Cycle:
    """A validated drive cycle sampled at 1 Hz."""

    name: str
    path: str
    time_s: np.ndarray
    speed_kmh: np.ndarray

    @property
    def n_steps(self) -> int:
        """Number of steps (samples - 1)."""
        return len(self.speed_kmh) - 1

    @property
    def speed_m_s(self) -> np.ndarray:
        return self.speed_kmh * KMH

    @functools.cached_property
    def step_speed_m_s(self) -> np.ndarray:
        """Step-mean speed v_k = (v(k) + v(k+1)) / 2 [m/s], length n_steps."""
        v = self.speed_m_s
        return 0.5 * (v[:-1] + v[1:])

    @functools.cached_property
    def step_accel_m_s2(self) -> np.ndarray:
        """Step acceleration a_k = (v(k+1) - v(k)) / dt [m/s^2], length n_steps."""
        return np.diff(self.speed_m_s) / np.diff(self.time_s)

    @functools.cached_property
    def sha256(self) -> str:
        """Hash of the samples (float64 time and speed), independent of CSV formatting."""
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.time_s, dtype="<f8").tobytes())
        h.update(np.ascontiguousarray(self.speed_kmh, dtype="<f8").tobytes())
        return h.hexdigest()

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1])

    @property
    def distance_km(self) -> float:
        """Trapezoid distance [km] (equals the sum of step-mean speeds x dt)."""
        return float(np.sum(self.step_speed_m_s * np.diff(self.time_s)) / 1000.0)

    def stats(self) -> dict[str, float | str]:
        """duration_s, distance_km, v_max_kmh, v_mean_kmh (distance / duration)."""
        return {
            "name": self.name,
            "duration_s": self.duration_s,
            "distance_km": round(self.distance_km, 4),
            "v_max_kmh": round(float(self.speed_kmh.max()), 2),
            "v_mean_kmh": round(self.distance_km / self.duration_s * 3600.0, 2),
        }

    def window(self, start: int, stop: int) -> "Cycle":
        """Samples ``start..stop`` (inclusive) re-based to t = 0, for short test problems."""
        sl = slice(start, stop + 1)
        t = self.time_s[sl] - self.time_s[start]
        return Cycle(f"{self.name}[{start}:{stop}]", self.path, t, self.speed_kmh[sl].copy())


def perturb_speed(cycle: Cycle, sigma_m_s: float, seed: int, *, corr_time_s: float = 10.0) -> Cycle:
    """The cycle as a driver drives it who does not follow the trace exactly (seeded).

    The speed gets a coloured noise: an AR(1) process of standard deviation ``sigma_m_s``
    and correlation time ``corr_time_s`` (a driver drifts above and below the trace for
    seconds, not from sample to sample, which would put a random acceleration of
    ~sigma/dt on every step). Where the cycle stands still the car stands still (stops
    stay stops, of the same length), and the speed stays >= 0. The same (cycle, sigma,
    seed) always gives the same samples; ``sigma_m_s == 0`` returns ``cycle`` itself. The
    name says it (``nedc~noise0.5s1``); the sha256 follows the samples.

    Raises
    ------
    CycleError
        For a negative or non-finite ``sigma_m_s`` or correlation time.
    """
    if not (math.isfinite(sigma_m_s) and sigma_m_s >= 0.0):
        raise CycleError(f"speed noise must be a finite number >= 0 m/s, got {short_repr(sigma_m_s)}")
    if not (math.isfinite(corr_time_s) and corr_time_s > 0.0):
        raise CycleError(f"noise correlation time must be > 0 s, got {short_repr(corr_time_s)}")
    if sigma_m_s == 0.0:
        return cycle
    v = np.array(cycle.speed_kmh, dtype=np.float64)
    rng = np.random.default_rng(int(seed))
    dt = float(np.median(np.diff(cycle.time_s))) if cycle.time_s.size > 1 else 1.0
    rho = math.exp(-dt / corr_time_s)
    eps = rng.standard_normal(v.size)
    n = np.empty(v.size)
    n[0] = sigma_m_s * eps[0]
    w = sigma_m_s * math.sqrt(1.0 - rho * rho)
    for k in range(1, v.size):
        n[k] = rho * n[k - 1] + w * eps[k]
    moving = v > 0.0
    v = np.where(moving, np.maximum(v + n / KMH, 0.0), 0.0)
    return Cycle(f"{cycle.name}~noise{sigma_m_s:g}s{int(seed)}", cycle.path, cycle.time_s.copy(), v)


def parse_cycle_csv(path: Path, name: str | None = None) -> Cycle:
    """Read and validate a cycle CSV. Lines starting with ``#`` before the header are
    comments (provenance), skipped.

    Raises
    ------
    CycleError
        Naming the file and line: not UTF-8 (a byte-order mark is accepted), wrong header,
        a row that is not two numbers, time not 0, 1, 2, ... s, a non-finite or negative
        speed, a speed above ``MAX_SPEED_KMH``, a change of speed between two samples above
        ``MAX_ACCEL_M_S2``, fewer than two samples, more than ``MAX_CYCLE_SAMPLES``.
    """
    lines = read_text_file(path, what="cycle", error=CycleError).splitlines()
    # Leading '#' lines are comments (the provenance `mhems cycles import` writes); the
    # samples, and so the sha256, are the same with or without them.
    top = next((i for i, line in enumerate(lines) if not line.startswith("#")), len(lines))
    if top == len(lines) or tuple(h.strip() for h in lines[top].split(",")) != HEADER:
        got = short_repr(lines[top]) if top < len(lines) else "(empty file)"
        raise CycleError(f"{path}:{top + 1}: header must be 'time_s,speed_kmh', got {got}")
    times: list[float] = []
    speeds: list[float] = []
    for n, line in enumerate(lines[top + 1:], start=top + 2):
        if not line.strip():
            continue
        parts = line.split(",")
        if len(times) >= MAX_CYCLE_SAMPLES:
            raise CycleError(f"{path}:{n}: more than {MAX_CYCLE_SAMPLES} samples (48 h at 1 Hz, "
                             f"mhems.cycles.MAX_CYCLE_SAMPLES); refused")
        if len(parts) != 2:
            raise CycleError(f"{path}:{n}: expected 2 columns 'time_s,speed_kmh', got {short_repr(line)}")
        try:
            t, v = float(parts[0]), float(parts[1])
        except ValueError:
            raise CycleError(f"{path}:{n}: not a number in {short_repr(line)}") from None
        if not math.isfinite(t) or t != len(times):
            raise CycleError(f"{path}:{n}: time_s must be {len(times)} (1 Hz from 0), got {short_repr(parts[0].strip())}")
        if not math.isfinite(v) or v < 0.0:
            raise CycleError(f"{path}:{n}: speed_kmh must be finite and >= 0, got {short_repr(parts[1].strip())}")
        if v > MAX_SPEED_KMH:
            raise CycleError(f"{path}:{n}: speed_kmh {v:g} is above the {MAX_SPEED_KMH:g} km/h a car can drive "
                             f"(mhems.cycles.MAX_SPEED_KMH)")
        if speeds and abs(v - speeds[-1]) * KMH > MAX_ACCEL_M_S2:
            raise CycleError(f"{path}:{n}: speed_kmh {speeds[-1]:g} -> {v:g} in 1 s is an acceleration of "
                             f"{(v - speeds[-1]) * KMH:+.3g} m/s2, beyond the +/- {MAX_ACCEL_M_S2:g} m/s2 a car can "
                             f"meet (mhems.cycles.MAX_ACCEL_M_S2)")
        times.append(t)
        speeds.append(v)
    if len(times) < 2:
        raise CycleError(f"{path}: a cycle needs at least 2 samples, got {len(times)}")
    return Cycle(name or path.stem, str(path), np.array(times), np.array(speeds))


def check_time_step(cycle: Cycle, params: "PlantParams") -> None:
    """Check that the plant's time step ``simulation.time_step_s`` is the cycle's sample step.

    The model integrates one cycle step with dt = ``time_step_s``; with another dt the fuel
    and the energies scale wrongly while the distance (taken from the cycle) stays right.

    Raises
    ------
    ParameterError
        Naming ``simulation.time_step_s``, the parameter file and the cycle.
    """
    dt = params.simulation.time_step_s
    steps = np.diff(cycle.time_s)
    if steps.size and not np.allclose(steps, dt, rtol=1e-9, atol=0.0):
        got = f"{steps[0]:g} s" if np.all(steps == steps[0]) else f"{steps.min():g}..{steps.max():g} s"
        raise ParameterError(
            f"{params.source or 'plant parameters'}: simulation.time_step_s is {dt:g} s, but cycle "
            f"{cycle.name!r} ({cycle.path}) is sampled every {got}; they must be equal")


def available_cycles() -> list[str]:
    """Names of the cycles shipped in ``cycles/``."""
    return sorted(p.stem for p in CYCLES_DIR.glob("*.csv"))


@functools.lru_cache(maxsize=64)
def _load_cached(path: str, mtime: float) -> Cycle:
    return parse_cycle_csv(Path(path))


def load_cycle(name_or_path: str | os.PathLike) -> Cycle:
    """Load a cycle by name (file stem in ``cycles/``) or by the path of a CSV.

    Raises
    ------
    CycleError
        Unknown name (listing the known ones), a missing cycle of the paper, or a bad file.
    """
    s = str(name_or_path)
    p = Path(s)
    if p.suffix.lower() == ".csv" or os.sep in s or p.exists():
        if not p.exists():
            raise CycleError(f"{p}: no such cycle file")
    else:
        if s.lower() in MISSING:
            raise CycleError(f"cycle {s!r} is not available: {MISSING[s.lower()]}; supply it as a CSV path")
        p = CYCLES_DIR / f"{s}.csv"
        if not p.exists():
            raise CycleError(f"unknown cycle {s!r}; known: {', '.join(available_cycles())} (or give a CSV path)")
    p = p.resolve()
    return _load_cached(str(p), p.stat().st_mtime)
