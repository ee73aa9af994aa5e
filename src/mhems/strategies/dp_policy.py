"""The DP policy as a strategy (registry name ``dp-policy``).

Runs a policy file of ``mhems solve`` for the cycle it was solved for: the one-step
lookahead on its stored cost-to-go (:func:`lookahead_decider`, default) or the control map at
the nearest grid point (``lookup="nearest"``, :func:`nearest_decider`). The step's (v, a)
come from the policy (the DP's own inputs), so the arguments are not used.

This module holds the one control law of a DP policy: offline runs (``mhems solve``'s
forward simulation, training, reports) and the EMS node build it here.

``lookahead``: at the actual state, the feasible control of least stage cost + interpolated
J_{k+1}, evaluated with the plant's own ``step_one`` (``mhems.model.lookahead``; an engine
stop whose minimum engine-off time the rotor cannot hold over the cycle's next steps counts
as infeasible); when no control is feasible, engine driving (3, 0.0) and the step is
reported infeasible.
"""

from __future__ import annotations

import os
from typing import Any, Callable

import numpy as np

from mhems.errors import PolicyError, StrategyError
from mhems.policy import FALLBACK_CONTROL, LOOKUPS, Policy, load_policy
from mhems.strategies import Command, ControllerAdapter

#: ``decide(k, E_r, phi_pre, theta_p) -> (mode, sigma, feasible)`` of a policy (:func:`lookahead_decider`)
Decider = Callable[[int, float, int, float], tuple[int, float, bool]]


def lookahead_decider(policy: Policy, params: Any) -> Decider:
    """The lookahead decision of ``policy`` on the plant ``params`` (``PlantParams`` with the
    run's powertrain): ``decide(k, E_r, phi_pre, theta_p) -> (mode, sigma, feasible)``.

    ``feasible`` is False when no control of the table is feasible at that state; the
    command is then engine driving (3, 0.0), and the plant will flag the step.

    Raises
    ------
    PolicyError
        If the policy carries no cost-to-go, or ``params`` are not those it was solved for
        (parameter hash or powertrain); from ``decide``: a step beyond the map or a phi_pre
        not on its axis.
    """
    from mhems.model.layout import NSIG
    from mhems.model.lookahead import best_control
    from mhems.model.plant import kernel_args

    where = f"policy {(policy.sha256 or '?')[:12]}"
    ctg = policy.cost_to_go
    if ctg is None:
        raise PolicyError(f"{where}: carries no cost-to-go, so only the nearest-grid lookup can run it "
                          f"(solve it again with this mhems)")
    policy.check(expect_params_sha256=params.sha256, expect_powertrain=params.powertrain, where=where)
    kargs = kernel_args(params)
    q, off, scale, com = ctg.q, ctg.offset_g, ctg.scale_g, policy.class_of_code
    v_arr, a_arr = ctg.step_speed_m_s, ctg.step_accel_m_s2
    c_mode = policy.control_mode.astype(np.int64)
    c_sig = policy.control_sigma
    E, T = policy.energy_axis_j, policy.temp_axis_c
    e_uni, de = policy.energy_grid.uniform, policy.energy_grid.step
    t_uni, dtk = policy.temp_grid.uniform, policy.temp_grid.step
    theta_fixed = None if policy.with_theta else float(T[0])
    table = policy.control_table
    pre_off = policy.prev_offsets
    n = policy.n_steps
    cycle = policy.metadata.get("cycle")
    scratch = np.empty(NSIG)
    axis = [int(p) for p in policy.mode_prev_axis]

    def decide(k: int, rotor_energy_j: float, mode_prev: int, temp_c: float) -> tuple[int, float, bool]:
        if not 0 <= k < n:
            raise PolicyError(f"step {k} is beyond the policy's map (steps 0..{n - 1} of cycle {cycle!r})")
        try:
            ok = pre_off[mode_prev] >= 0
        except (IndexError, TypeError):
            ok = False
        if not ok:
            raise PolicyError(f"previous mode {mode_prev!r} is not on the policy's phi_pre axis {axis}")
        theta = float(temp_c)
        j, _cost = best_control(float(rotor_energy_j), float(mode_prev), theta,
                                theta if theta_fixed is None else theta_fixed, k, v_arr, a_arr, c_mode, c_sig,
                                q[k], off[k], scale[k], com, E, e_uni, de, T, t_uni, dtk, *kargs, scratch)
        if j < 0:
            return FALLBACK_CONTROL[0], FALLBACK_CONTROL[1], False
        m, sg = table[j]
        return m, sg, True

    return decide


def nearest_decider(policy: Policy) -> Decider:
    """The control map at the nearest grid point (``Policy.lookup``) as a decision: always
    reported feasible (the map's control was feasible at the grid point)."""
    near = policy.lookup
    return lambda k, e, p, t: (*near(k, e, p, t), True)


class DpPolicyStrategy:
    """A loaded policy, bound to the plant it runs on."""

    name = "dp-policy"
    needs_demand = False
    needs_preview = False

    def __init__(self, policy: Policy, params: Any, lookup: str = "lookahead", source: str | None = None,
                 decide: Decider | None = None):
        if lookup not in LOOKUPS:
            raise StrategyError(f"dp-policy: unknown lookup {lookup!r}; expected one of {', '.join(LOOKUPS)}")
        policy.check(expect_params_sha256=params.sha256, expect_powertrain=params.powertrain,
                     where=source or "policy")
        self.policy = policy
        self.lookup = lookup
        self.source = source
        self.sha256 = policy.sha256
        self.cycle_sha256 = policy.cycle_sha256
        if decide is not None:
            # prepared elsewhere on this policy and these parameters (the EMS's policy worker
            # checks the file in a child process and maps the arrays: mhems_ros.transport.policy_prep)
            self._decide = decide
        elif lookup == "nearest":
            self._decide = nearest_decider(policy)
        else:
            self._decide = lookahead_decider(policy, params)

    def command(self, k: int, state: Any, speed_m_s: float, accel_m_s2: float) -> Command:
        m, s, ok = self._decide(k, state[0], int(state[1]), state[2])
        return Command(m, s, ok)

    def controller(self) -> ControllerAdapter:
        return ControllerAdapter(self.command)


def make(params: Any, *, policy: Policy | str | os.PathLike | None = None, lookup: str = "lookahead",
         cycle_sha256: str | None = None, cycle_name: str | None = None, cycle_n_steps: int | None = None,
         decide: Decider | None = None, **options: Any) -> DpPolicyStrategy:
    """``policy``: a ``Policy`` or the path of a policy file (required); ``cycle_sha256`` /
    ``cycle_name``: the run's cycle, which the policy must have been solved for; ``decide``:
    a decision function already prepared for this policy on ``params`` with ``lookup``
    (``decide(k, E_r, phi_pre, theta_p) -> (mode, sigma, feasible)``, e.g. the EMS's, built
    on arrays its policy worker checked), None: built here."""
    if options:
        raise StrategyError(f"dp-policy: unknown option {sorted(options)[0]!r} "
                            f"(known: policy, lookup, cycle_sha256, cycle_name, cycle_n_steps, decide)")
    if policy is None:
        raise StrategyError("dp-policy needs a policy file (mhems solve --out FILE; --policy FILE)")
    source = None
    if not isinstance(policy, Policy):
        source = str(policy)
        policy = load_policy(policy, expect_cycle_sha256=cycle_sha256, expect_params_sha256=params.sha256,
                             cycle_name=cycle_name, expect_powertrain=params.powertrain,
                             expect_n_steps=cycle_n_steps)
    elif cycle_sha256 is not None or cycle_n_steps is not None:
        policy.check(cycle_sha256, cycle_name=cycle_name, expect_n_steps=cycle_n_steps, where=source or "policy")
    return DpPolicyStrategy(policy, params, lookup, source, decide)
