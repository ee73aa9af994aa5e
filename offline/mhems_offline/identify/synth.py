"""Synthetic rig data from a parameter file (``mhems identify synth``): the three formats of
:mod:`mhems_offline.identify.rig` with seeded noise, so that a fit can be checked against the
coefficients it should find.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from mhems import strict_json
from mhems.cycles import Cycle
from mhems.params import PlantParams
from mhems_offline.errors import IdentificationError
from mhems_offline.identify.fit import multiplier_values, warmup_trace
from mhems_offline.identify.overlay import replace_atomically
from mhems_offline.identify.rig import KEYS, RIG_OPERATING_POINTS, RIG_SPEEDS_KMH


#: Most rows ``synthesize`` writes per table (engine) or per rig speed (transmission): a rig
#: log of 1 Hz for 11 days, far more than a fit needs (the defaults are 2500 and 6000).
MAX_SYNTH_POINTS = 1_000_000


def synthesize(out_dir: str | os.PathLike, params: PlantParams, *, noise_rel: float = 0.01, seed: int = 0,
               cycle: Cycle | None = None, powertrain: str = "conventional", engine_points: int = 2500,
               transmission_points_per_speed: int = 6000) -> dict[str, Path]:
    """Write synthetic rig data generated from ``params`` in the three CSV formats.

    * ``engine.csv``: ``engine_points`` temperatures evenly from theta_amb to theta_op and
      a twentieth as many above it (up to theta_op + 10 K; the fitter drops them), mu_e of
      eq. 3 times (1 + noise_rel N(0, 1)); ``speed_rpm,torque_nm`` cycle through
      ``RIG_OPERATING_POINTS`` (plot labels only).
    * ``transmission.csv``: for each of ``RIG_SPEEDS_KMH``, ``transmission_points_per_speed``
      temperatures evenly from 30 C (or theta_amb, if higher) to theta_op, mu_t of eq. 4
      times (1 + noise_rel N(0, 1)).
    * ``thermal.csv``: theta_p of a cold-start simulation of ``cycle`` (NEDC by default)
      for ``powertrain``, at 1 Hz over the whole cycle, plus noise_rel (theta_op -
      theta_amb) N(0, 1), i.e. an absolute noise in K (0.6 K at 1 % of 20..80 C). After the
      warm-up the model holds theta_op, so about half of those rows are at or above it.
    * ``synth.json``: the generator's inputs (parameter source and hash, noise, seed, the
      true coefficients).

    The defaults make each coefficient's standard error at 1 % noise about 0.6 % or
    less (c_t2, the least determined, needs the most points), so that a fit is within
    2 % of the truth at 3 standard errors.

    Parameters
    ----------
    out_dir
        Directory (created).
    params
        The truth.
    noise_rel
        Relative noise (>= 0), see above.
    seed
        Seed of the ``numpy.random.Generator``.
    cycle, powertrain
        The cycle and powertrain of the thermal trace.
    engine_points, transmission_points_per_speed
        Sizes (>= 4).

    Returns
    -------
    dict of str to Path
        ``engine``, ``transmission``, ``thermal``, ``meta`` -> the written files.

    Raises
    ------
    IdentificationError
        For a negative noise or too few points.
    """
    from mhems.cycles import load_cycle

    if not (math.isfinite(noise_rel) and noise_rel >= 0.0):
        raise IdentificationError(f"--noise: must be finite and >= 0, got {noise_rel!r}")
    if engine_points < 4 or transmission_points_per_speed < 4:
        raise IdentificationError(f"synthetic data: need at least 4 points, got {engine_points}, "
                                  f"{transmission_points_per_speed}")
    for flag, n in (("--engine-points", engine_points), ("--transmission-points", transmission_points_per_speed)):
        if n > MAX_SYNTH_POINTS:  # checked before any work: 1e9 rows grew to 16 GB
            raise IdentificationError(f"{flag}: at most {MAX_SYNTH_POINTS} rows, got {n} "
                                      f"(mhems_offline.identify.synth.MAX_SYNTH_POINTS)")
    cycle = cycle if cycle is not None else load_cycle("nedc")
    rng = np.random.default_rng(seed)
    th = params.thermal
    amb, top = th.temp_ambient_c, th.temp_operating_c
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}

    temp_e = np.concatenate([np.linspace(amb, top, engine_points),
                             np.linspace(top + 10.0 / max(1, engine_points // 20), top + 10.0,
                                         max(1, engine_points // 20))])
    mu_e = multiplier_values(temp_e, params, "engine") * (1.0 + noise_rel * rng.standard_normal(temp_e.size))
    ops = np.array(RIG_OPERATING_POINTS)[np.arange(temp_e.size) % len(RIG_OPERATING_POINTS)]
    files["engine"] = _write_csv(out / "engine.csv", "temp_c,mu_e,speed_rpm,torque_nm",
                                 (f"{a:.4f},{b:.6f},{c:g},{d:g}" for a, b, (c, d) in zip(temp_e, mu_e, ops)))

    temp_t = np.linspace(max(30.0, amb), top, transmission_points_per_speed)
    rows = []
    for v in RIG_SPEEDS_KMH:
        mu_t = multiplier_values(temp_t, params, "transmission") * (1.0 + noise_rel * rng.standard_normal(temp_t.size))
        rows += [f"{a:.4f},{b:.6f},{v:g}" for a, b in zip(temp_t, mu_t)]
    files["transmission"] = _write_csv(out / "transmission.csv", "temp_c,mu_t,speed_kmh", rows)

    tr = warmup_trace(cycle, params, powertrain)
    temp_p = tr.temp_powertrain_c + noise_rel * (top - amb) * rng.standard_normal(tr.temp_powertrain_c.size)
    files["thermal"] = _write_csv(out / "thermal.csv", "time_s,temp_c",
                                  (f"{a:g},{b:.4f}" for a, b in zip(cycle.time_s, temp_p)))

    meta = {"tool": "mhems identify synth", "params_source": params.source, "params_sha256": params.sha256,
            "noise_rel": noise_rel, "seed": seed, "cycle": cycle.name, "powertrain": powertrain,
            "warmup_s": tr.warmup_s, "truth": {k: float(getattr(th, k)) for ks in KEYS.values() for k in ks},
            "temp_operating_c": top, "temp_ambient_c": amb,
            "noise": {"engine": "mu_e (1 + noise_rel N)", "transmission": "mu_t (1 + noise_rel N)",
                      "thermal": "temp_c + noise_rel (temp_operating_c - temp_ambient_c) N [K]"}}
    files["meta"] = replace_atomically(out / "synth.json", lambda p: p.write_text(strict_json.dumps(meta, indent=2) + "\n"))
    return files


def _write_csv(path: Path, header: str, rows) -> Path:
    text = header + "\n" + "\n".join(rows) + "\n"
    return replace_atomically(path, lambda p: p.write_text(text))
