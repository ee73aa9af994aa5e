"""Rule-based baseline EMS (a simple, documented strategy; the DP is the optimum).

Conventional car: engine driving (mode 3) throughout.

Hybrid, per step, first feasible of an ordered candidate list:

1. braking or standstill: flywheel driving (mode 1: engine off, the rotor recuperates);
2. traction with a rotor above ``RuleBased.rotor_min_j`` and a wheel power below
   ``RuleBased.flywheel_power_max_w``: flywheel driving (to stop the engine under a minimum
   engine-off time, the rotor must also hold that many steps of ``flywheel_power_max_w``
   (or the wheel power, if higher) at ``RuleBased.drive_efficiency``: once stopped, the
   engine cannot help);
3. traction with a rotor below ``RuleBased.rotor_target_j``: hybrid driving (mode 2) with
   ``RuleBased.sigma_charge`` of the spare torque to the rotor;
4. otherwise, and as the fallback of every rule: engine driving (mode 3).

Feasibility of a candidate is checked with the model's own ``step``, so the comfort
constraints of the parameters (``modes``: dwell locks, forbidden modes, forbidden switches)
hold as they do for the DP. When no rule's candidate is feasible, the first feasible of:
the previous mode (staying is never a switch), engine driving, hybrid driving, flywheel
driving; (3, 0.0) when none is (the step is then infeasible and reported).
"""

from __future__ import annotations

from dataclasses import dataclass

from mhems.model import State, step
from mhems.model.comfort import dwell_steps, mode_of
from mhems.model.vehicle import wheel_power_w
from mhems.params import PlantParams


@dataclass(frozen=True)
class RuleBased:
    params: PlantParams
    rotor_min_j: float = 15e3
    rotor_target_j: float = 90e3
    flywheel_power_max_w: float = 12e3
    sigma_charge: float = 0.3
    drive_efficiency: float = 0.8

    def __call__(self, k: int, x: State, v: float, a: float) -> tuple[int, float]:
        if self.params.powertrain != "hybrid":
            return 3, 0.0
        p_w = wheel_power_w(v, a, self.params.packed.scalars)
        cands: list[tuple[int, float]] = []
        m_pre = mode_of(x.mode_prev)
        if p_w <= 0.0:
            cands.append((1, 0.0))
        else:
            reserve = self.rotor_min_j
            if m_pre != 1:  # an engine stop: the rotor alone drives for the minimum engine-off time
                md, dt = self.params.modes, self.params.simulation.time_step_s
                p_max = max(p_w, self.flywheel_power_max_w)  # the car may accelerate meanwhile
                reserve += (dwell_steps(md.engine_off_min_s, dt) - 1) * p_max * dt / self.drive_efficiency
            if x.rotor_energy_j > reserve and p_w < self.flywheel_power_max_w:
                cands.append((1, 0.0))
            if x.rotor_energy_j < self.rotor_target_j:
                cands.append((2, self.sigma_charge))
        cands += [(m_pre, self.sigma_charge if m_pre == 2 else 0.0), (3, 0.0), (2, self.sigma_charge), (1, 0.0)]
        for u in cands:
            _, _, bad, _ = step(x, u, (v, a), self.params)
            if not bad:
                return u
        return 3, 0.0
