"""The DP policy as a strategy (registry name ``dp-policy``).

Runs a policy file of ``mhems solve`` for the cycle it was solved for: the one-step
lookahead on its stored cost-to-go (``Policy.decider``, default) or the control map at the
nearest grid point (``lookup="nearest"``). The step's (v, a) come from the policy (the DP's
own inputs), so the arguments are not used.
"""

from __future__ import annotations

import os
from typing import Any

from mhems.errors import StrategyError
from mhems.policy import LOOKUPS, Policy, load_policy
from mhems.strategies import Command, ControllerAdapter


class DpPolicyStrategy:
    """A loaded policy, bound to the plant it runs on."""

    name = "dp-policy"
    needs_demand = False
    needs_preview = False

    def __init__(self, policy: Policy, params: Any, lookup: str = "lookahead", source: str | None = None):
        if lookup not in LOOKUPS:
            raise StrategyError(f"dp-policy: unknown lookup {lookup!r}; expected one of {', '.join(LOOKUPS)}")
        policy.check(expect_params_sha256=params.sha256, expect_powertrain=params.powertrain,
                     where=source or "policy")
        self.policy = policy
        self.lookup = lookup
        self.source = source
        self.sha256 = policy.sha256
        self.cycle_sha256 = policy.cycle_sha256
        if lookup == "nearest":
            near = policy.lookup
            self._decide = lambda k, e, p, t: (*near(k, e, p, t), True)
        else:
            self._decide = policy.decider(params)

    def command(self, k: int, state: Any, speed_m_s: float, accel_m_s2: float) -> Command:
        m, s, ok = self._decide(k, state[0], int(state[1]), state[2])
        return Command(m, s, ok)

    def controller(self) -> ControllerAdapter:
        return ControllerAdapter(self.command)


def make(params: Any, *, policy: Policy | str | os.PathLike | None = None, lookup: str = "lookahead",
         cycle_sha256: str | None = None, cycle_name: str | None = None, **options: Any) -> DpPolicyStrategy:
    """``policy``: a ``Policy`` or the path of a policy file (required); ``cycle_sha256`` /
    ``cycle_name``: the run's cycle, which the policy must have been solved for."""
    if options:
        raise StrategyError(f"dp-policy: unknown option {sorted(options)[0]!r} "
                            f"(known: policy, lookup, cycle_sha256, cycle_name)")
    if policy is None:
        raise StrategyError("dp-policy needs a policy file (mhems solve --out FILE; --policy FILE)")
    source = None
    if not isinstance(policy, Policy):
        source = str(policy)
        policy = load_policy(policy, expect_cycle_sha256=cycle_sha256, expect_params_sha256=params.sha256,
                             cycle_name=cycle_name, expect_powertrain=params.powertrain)
    elif cycle_sha256 is not None:
        policy.check(cycle_sha256, cycle_name=cycle_name, where=source or "policy")
    return DpPolicyStrategy(policy, params, lookup, source)
