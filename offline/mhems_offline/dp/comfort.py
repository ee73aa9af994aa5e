"""The comfort constraints of a plant (``modes`` of ``params/plant.yaml``) switched on, off or
changed for a study: the DP objective's per-start penalty, the dwell times, the Fig. 7 rule.

Every function returns a new frozen ``PlantParams`` (its hash, hence its policy cache
entry, follows the change).
"""

from __future__ import annotations

import dataclasses
import math

from mhems.params import PlantParams


def with_start_penalty(params: PlantParams, penalty_g: float, *, engine_off_min_s: float | None = None,
                       engine_on_min_s: float | None = None) -> PlantParams:
    """``params`` with the per-start penalty ``penalty_g`` (phi_pre 1 -> 2 and 1 -> 3 of the
    switch-penalty table; the other entries kept) and, when given, other dwell times."""
    pen = [list(r) for r in params.modes.switch_penalty_g]
    pen[0][1] = pen[0][2] = float(penalty_g)
    md = dataclasses.replace(params.modes, switch_penalty_g=tuple(tuple(r) for r in pen))
    if engine_off_min_s is not None:
        md = dataclasses.replace(md, engine_off_min_s=float(engine_off_min_s))
    if engine_on_min_s is not None:
        md = dataclasses.replace(md, engine_on_min_s=float(engine_on_min_s))
    return dataclasses.replace(params, modes=md)


def without_comfort(params: PlantParams) -> PlantParams:
    """``params`` with every comfort constraint off (no penalty, dwell or forbidden mode)."""
    md = dataclasses.replace(params.modes, switch_penalty_g=((0.0,) * 3,) * 3, engine_on_min_s=0.0,
                             engine_off_min_s=0.0, mode1_speed_max_kmh=math.inf, switch_accel_max_m_s2=math.inf)
    return dataclasses.replace(params, modes=md)


def has_comfort(params: PlantParams) -> bool:
    """True when ``params`` have any comfort constraint (a penalty, a dwell time, a rule)."""
    md = params.modes
    return (any(x != 0.0 for row in md.switch_penalty_g for x in row) or md.engine_on_min_s > 0.0
            or md.engine_off_min_s > 0.0
            or any(x is not None and math.isfinite(x) for x in (md.mode1_speed_max_kmh, md.switch_accel_max_m_s2)))


def with_engage_min(params: PlantParams, reserve_j: float) -> PlantParams:
    """``params`` with the Fig. 7 rule ``modes.flywheel_engage_min_j`` set to ``reserve_j``."""
    return dataclasses.replace(params, modes=dataclasses.replace(params.modes, flywheel_engage_min_j=float(reserve_j)))
