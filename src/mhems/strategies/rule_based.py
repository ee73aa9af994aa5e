"""Rule-based EMS (a simple, documented baseline; the DP is the optimum). Registry name
``rule-based``; thresholds in ``params/strategies.yaml``.

Conventional car: engine driving (mode 3) throughout.

Hybrid, per step, first feasible of an ordered candidate list:

1. braking or standstill: flywheel driving (mode 1: engine off, the rotor recuperates); to
   stop a running engine while the car still moves, the rotor must hold the reserve of a
   minimum engine-off time (below);
2. traction with a rotor above ``rotor_min_j`` and a wheel power below
   ``flywheel_power_max_w``: flywheel driving (to stop the engine under a minimum
   engine-off time, the rotor must also hold that many steps of ``flywheel_power_max_w``
   (or the wheel power, if higher) at ``drive_efficiency``: once stopped, the engine cannot
   help);
3. traction with a rotor below ``rotor_target_j``: hybrid driving (mode 2) with
   ``sigma_charge`` of the spare torque to the rotor;
4. otherwise, and as the fallback of every rule: engine driving (mode 3).

Feasibility of a candidate is checked with the model's own ``step``, so the comfort
constraints of the parameters (``modes``: dwell locks, forbidden modes, forbidden switches)
hold as they do for the DP. When no rule's candidate is feasible, the first feasible of:
the previous mode (staying is never a switch), engine driving, hybrid driving, flywheel
driving; (3, 0.0) when none is (the step is then infeasible and reported).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from mhems.model import State, step
from mhems.model.comfort import dwell_steps, mode_of
from mhems.model.layout import packed
from mhems.model.vehicle import wheel_power_w
from mhems.config import field_spec, load_sections, read_yaml
from mhems.params import PlantParams
from mhems.paths import PARAMS_DIR

DEFAULT_STRATEGIES_FILE = PARAMS_DIR / "strategies.yaml"


@dataclass(frozen=True)
class RuleBasedParams:
    """The ``rule-based`` section of ``params/strategies.yaml``."""

    rotor_min_j: float = field_spec("J", ge=0.0)
    rotor_target_j: float = field_spec("J", ge=0.0)
    flywheel_power_max_w: float = field_spec("W", ge=0.0)
    sigma_charge: float = field_spec("-", ge=0.0, le=1.0)
    drive_efficiency: float = field_spec("-", gt=0.0, le=1.0)


def load_rule_based_params(path: str | os.PathLike | None = None) -> RuleBasedParams:
    """The ``rule-based`` section of a strategies file (default ``params/strategies.yaml``).

    Raises
    ------
    ParameterError
        Naming the file and the key.
    """
    path = Path(path) if path is not None else DEFAULT_STRATEGIES_FILE
    return load_sections(path, read_yaml(path), {"rule-based": RuleBasedParams})["rule-based"]


@dataclass(frozen=True)
class RuleBased:
    """The rule-based controller on the plant ``params`` (a ``mhems.simulate`` controller:
    ``(k, state, v, a) -> (mode, sigma)``); ``rules`` default to ``params/strategies.yaml``."""

    params: PlantParams
    rules: RuleBasedParams | None = None

    def __post_init__(self) -> None:
        if self.rules is None:
            object.__setattr__(self, "rules", load_rule_based_params())

    def __call__(self, k: int, x: State, v: float, a: float) -> tuple[int, float]:
        if self.params.powertrain != "hybrid":
            return 3, 0.0
        r = self.rules
        p_w = wheel_power_w(v, a, packed(self.params).scalars)
        cands: list[tuple[int, float]] = []
        m_pre = mode_of(x.mode_prev)
        # an engine stop: the rotor alone drives for the minimum engine-off time, and the car
        # may accelerate meanwhile (a short braking of a driver off the trace is followed by
        # traction: without the reserve there, a noisy driver ran the rotor dry while locked off)
        stop_reserve = 0.0
        if m_pre != 1:
            md, dt = self.params.modes, self.params.simulation.time_step_s
            p_max = max(p_w, r.flywheel_power_max_w)
            stop_reserve = (dwell_steps(md.engine_off_min_s, dt) - 1) * p_max * dt / r.drive_efficiency
        if p_w <= 0.0:
            if m_pre == 1 or x.rotor_energy_j > stop_reserve or v <= 0.0:
                cands.append((1, 0.0))
        else:
            if x.rotor_energy_j > r.rotor_min_j + stop_reserve and p_w < r.flywheel_power_max_w:
                cands.append((1, 0.0))
            if x.rotor_energy_j < r.rotor_target_j:
                cands.append((2, r.sigma_charge))
        cands += [(m_pre, r.sigma_charge if m_pre == 2 else 0.0), (3, 0.0), (2, r.sigma_charge), (1, 0.0)]
        for u in cands:
            _, _, bad, _ = step(x, u, (v, a), self.params)
            if not bad:
                return u
        return 3, 0.0


class RuleBasedStrategy:
    """``RuleBased`` as a registry strategy (name ``rule-based``)."""

    name = "rule-based"
    needs_demand = True
    needs_preview = False
    cycle_sha256 = None

    def __init__(self, params: PlantParams, rules: RuleBasedParams | None = None,
                 source: str | os.PathLike | None = None):
        from mhems.strategies import file_sha256
        from mhems.strategies.causal import warm_up

        self._rule = RuleBased(params, rules)
        self.rules = self._rule.rules
        self.source = str(source or DEFAULT_STRATEGIES_FILE)
        self.sha256 = file_sha256(self.source)
        warm_up(self.command, params)  # the compiled model loaded now, not in a real-time loop (0.4 s)

    def command(self, k: int, state: State, speed_m_s: float, accel_m_s2: float):
        from mhems.strategies import Command

        m, s = self._rule(k, state if isinstance(state, State) else State(*state), speed_m_s, accel_m_s2)
        return Command(m, s, True)

    def controller(self):
        return self._rule


def make(params: PlantParams, *, policy=None, rules_file: str | os.PathLike | None = None, **options):
    """``rules_file`` (or ``policy``, the EMS node's file argument): a strategies YAML with a
    ``rule-based`` section (default ``params/strategies.yaml``)."""
    from mhems.errors import StrategyError

    if options:
        raise StrategyError(f"rule-based: unknown option {sorted(options)[0]!r} (known: rules_file)")
    if policy is not None:
        if rules_file is not None:
            raise StrategyError("rule-based: give the thresholds file once (policy or rules_file)")
        if str(policy).rsplit(".", 1)[-1].lower() not in ("yaml", "yml"):
            raise StrategyError(f"rule-based takes no policy file, only a thresholds YAML "
                                f"(a 'rule-based' section as in params/strategies.yaml), got {policy}")
        rules_file = policy
    return RuleBasedStrategy(params, load_rule_based_params(rules_file), rules_file)
