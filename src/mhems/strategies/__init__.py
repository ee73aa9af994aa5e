"""EMS strategies: one protocol and a registry by name.

A strategy is made for one run, on the plant parameters with the run's powertrain (and, for
the DP policy, its policy file), and answers every step with a command::

    from mhems.strategies import make_strategy
    s = make_strategy("rule-based", plant)                    # or "dp-policy", policy="p.npz"
    s.command(k, state, speed_m_s, accel_m_s2)                # Command(mode, sigma, feasible)
    simulate(cycle, plant, x0, s.controller())                # offline

The same object runs in the EMS node (``mhems emulate --strategy NAME``) and offline
(``mhems simulate --strategy NAME``). ``feasible`` is False when the strategy found no
feasible control at that state (the command is then engine driving, and the plant flags
the step).

Registered (``STRATEGIES``; an unknown name is an error listing these):

* ``dp-policy``: the DP policy of a cycle (``mhems.strategies.dp_policy``), with the
  one-step lookahead on its stored cost-to-go (or the nearest-grid map);
* ``ecms``: adaptive ECMS with the DP's cost-to-go slope as equivalence factor, causal, any
  cycle (``mhems.strategies.ecms``; strategy file of ``mhems train --strategy ecms``);
* ``mpc``: receding-horizon DP over a route preview of H steps, closed by the SDP's
  stationary cost-to-go (``mhems.strategies.mpc``; an sdp strategy file and a preview
  provider of ``mhems.preview``); without a valid preview for a step it decides as the SDP;
* ``rule-based``: thresholds of ``params/strategies.yaml`` (``mhems.strategies.rule_based``);
* ``sdp``: stationary stochastic-DP policy over a Markov chain of the driving, causal, any
  cycle (``mhems.strategies.sdp``; strategy file of ``mhems train --strategy sdp``).

The causal strategies (``ecms``, ``sdp``) use only the state and the step's own (v, a),
never ``k``: they run on cycles they were not trained on (docs/CAUSAL.md).

Adding a strategy: one new module here with ``make(params, *, policy=None, **options) ->
Strategy``, and one line in ``STRATEGIES``.
"""

from __future__ import annotations

import hashlib
import importlib
import os
from typing import Any, Callable, NamedTuple, Protocol

from mhems.errors import StrategyError
from mhems.textfiles import open_input

#: name -> "module:factory"; the factory is ``make(params, *, policy=None, **options)``.
STRATEGIES: dict[str, str] = {
    "dp-policy": "mhems.strategies.dp_policy:make",
    "ecms": "mhems.strategies.ecms:make",
    "mpc": "mhems.strategies.mpc:make",
    "rule-based": "mhems.strategies.rule_based:make",
    "sdp": "mhems.strategies.sdp:make",
}


class Command(NamedTuple):
    """One step's command."""

    mode: int
    sigma: float
    feasible: bool = True


class Strategy(Protocol):
    """What every strategy offers."""

    name: str
    #: the file it runs from (the policy of ``dp-policy``), or None
    source: str | None
    #: sha256 of what it runs from (the file; for ``rule-based`` its thresholds file)
    sha256: str
    #: True when ``command`` uses the step's demand (v, a) it is given: a causal strategy,
    #: which the EMS node feeds with the player's reference; False when the strategy carries
    #: the cycle itself (``dp-policy``: its policy holds the DP's own inputs)
    needs_demand: bool
    #: the cycle (sha256) it may only run on, or None for any cycle
    cycle_sha256: str | None
    #: True when the strategy reads a route preview (``mpc``): ``set_preview(k, speeds)``
    #: before ``command(k, ...)`` hands it the preview of step k (``mhems.preview``)
    needs_preview: bool

    def command(self, k: int, state: Any, speed_m_s: float, accel_m_s2: float) -> Command:
        """The command for step ``k`` at ``state`` = (E_r [J], phi_pre, theta_p [degC]) and
        the step's (v, a)."""

    def controller(self) -> Callable[[int, Any, float, float], tuple[int, float]]:
        """A controller for ``mhems.simulate.simulate``."""


def strategy_names() -> tuple[str, ...]:
    return tuple(STRATEGIES)


def check_name(name: str) -> str:
    """``name`` if it is registered; else StrategyError listing the known names."""
    if name not in STRATEGIES:
        raise StrategyError(f"unknown strategy {name!r}; known: {', '.join(STRATEGIES)}")
    return name


def file_sha256(path: str | os.PathLike) -> str:
    """sha256 (hex) of a file's bytes; StrategyError naming the file if it cannot be read."""
    try:
        with open_input(path) as f:
            return hashlib.file_digest(f, "sha256").hexdigest()
    except OSError as exc:
        raise StrategyError(f"{path}: cannot read: {exc.strerror or exc}") from None


def make_strategy(name: str, params: Any, *, policy: Any = None, **options: Any) -> Strategy:
    """The strategy ``name`` for the plant ``params`` (with the run's powertrain).

    Raises
    ------
    StrategyError
        For an unknown name (the message lists the known ones) or missing inputs.
    PolicyError
        For a policy file that does not fit (``dp-policy``).
    """
    module, factory = STRATEGIES[check_name(name)].split(":")
    return getattr(importlib.import_module(module), factory)(params, policy=policy, **options)


class ControllerAdapter:
    """``controller()`` of a strategy: ``(k, state, v, a) -> (mode, sigma)``."""

    __slots__ = ("_command",)

    def __init__(self, command: Callable[[int, Any, float, float], Command]):
        self._command = command

    def __call__(self, k: int, state: Any, speed_m_s: float, accel_m_s2: float) -> tuple[int, float]:
        c = self._command(k, state, speed_m_s, accel_m_s2)
        return c[0], c[1]


__all__ = ["Command", "ControllerAdapter", "STRATEGIES", "Strategy", "check_name", "file_sha256", "make_strategy",
           "strategy_names"]
