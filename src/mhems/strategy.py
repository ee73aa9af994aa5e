"""Rule-based baseline EMS (a simple, documented strategy; the DP is the optimum).

Conventional car: engine driving (mode 3) throughout.

Hybrid, per step, first feasible of an ordered candidate list:

1. braking or standstill: flywheel driving (mode 1: engine off, the rotor recuperates);
2. traction with a rotor above ``RuleBased.rotor_min_j`` and a wheel power below
   ``RuleBased.flywheel_power_max_w``: flywheel driving;
3. traction with a rotor below ``RuleBased.rotor_target_j``: hybrid driving (mode 2) with
   ``RuleBased.sigma_charge`` of the spare torque to the rotor;
4. otherwise, and as the fallback of every rule: engine driving (mode 3).

Feasibility of a candidate is checked with the model's own ``step``.
"""

from __future__ import annotations

from dataclasses import dataclass

from mhems.model import State, step
from mhems.model.layout import packed
from mhems.model.vehicle import wheel_power_w
from mhems.params import PlantParams


@dataclass(frozen=True)
class RuleBased:
    params: PlantParams
    rotor_min_j: float = 15e3
    rotor_target_j: float = 90e3
    flywheel_power_max_w: float = 12e3
    sigma_charge: float = 0.3

    def __call__(self, k: int, x: State, v: float, a: float) -> tuple[int, float]:
        if self.params.powertrain != "hybrid":
            return 3, 0.0
        p_w = wheel_power_w(v, a, packed(self.params).scalars)
        cands: list[tuple[int, float]] = []
        if p_w <= 0.0:
            cands.append((1, 0.0))
        else:
            if x.rotor_energy_j > self.rotor_min_j and p_w < self.flywheel_power_max_w:
                cands.append((1, 0.0))
            if x.rotor_energy_j < self.rotor_target_j:
                cands.append((2, self.sigma_charge))
        for u in cands:
            _, _, bad, _ = step(x, u, (v, a), self.params)
            if not bad:
                return u
        return 3, 0.0
