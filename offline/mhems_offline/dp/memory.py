"""What a DP solve holds at its peak, and the refusal before anything is allocated when that
exceeds the memory the machine has (``MHEMS_DP_MEMORY_LIMIT_BYTES`` overrides)."""

from __future__ import annotations

import os

from mhems_offline.dp.problem import DPProblem
from mhems_offline.errors import ProblemError


def memory_estimate_bytes(problem: DPProblem, *, keep_cost_to_go: bool = False) -> int:
    """Bytes a solve of ``problem`` holds at its peak: the control map (uint8) and the
    quantised cost-to-go (uint16) of every stage, one row per phi_pre class, the float64
    cost-to-go (two stages, or every stage with ``keep_cost_to_go``), and the forward
    simulation's arrays."""
    n = problem.n_steps
    nE, nT = problem.energy_axis_j.size, problem.temp_axis_c.size
    ncls = len(problem.mode_prev_classes)
    stage = nE * nT * ncls
    j_stages = (n + 1) if keep_cost_to_go else 2
    return int(n * stage + n * stage * 2 + j_stages * stage * 8 + n * 8 * 40 + 64 * 2**20)


def memory_limit_bytes() -> int:
    """What a solve may use: ``MHEMS_DP_MEMORY_LIMIT_BYTES`` if set, else 80 % of the memory
    available now."""
    env = os.environ.get("MHEMS_DP_MEMORY_LIMIT_BYTES")
    if env:
        try:
            return int(float(env))
        except ValueError:
            raise ProblemError(f"MHEMS_DP_MEMORY_LIMIT_BYTES: not a number: {env[:40]!r}") from None
    import psutil

    return int(0.8 * psutil.virtual_memory().available)


def check_memory(problem: DPProblem, *, keep_cost_to_go: bool = False) -> int:
    """The estimate of ``memory_estimate_bytes``; raises ProblemError, before anything is
    allocated, when it exceeds ``memory_limit_bytes``."""
    need = memory_estimate_bytes(problem, keep_cost_to_go=keep_cost_to_go)
    limit = memory_limit_bytes()
    if need > limit:
        raise ProblemError(
            f"{problem.cycle.name} {problem.setting.name}: the solve needs about {need / 2**30:.2f} GiB "
            f"({problem.n_steps} stages x {problem.states_per_stage} states) but {limit / 2**30:.2f} GiB "
            f"is available: coarsen the grids (--e-step, --theta-step) or split the cycle")
    return need


__all__ = ["check_memory", "memory_estimate_bytes", "memory_limit_bytes"]
