"""Policy cache: solved policies stored by content hash under ``.cache/policies/``.

The key is the SHA-256 of (cycle sha256, plant-parameter sha256, setting and its initial
state, with_theta, grids, solver version, model source digest): a changed cycle file,
parameter value, grid, solver or model source gives a new key, never a stale policy. The directory (repository root
``.cache/policies``, ignored by git) can be moved with ``MHEMS_CACHE_DIR``.

Example
-------
>>> from mhems_offline.dp.cache import get_or_solve                 # doctest: +SKIP
>>> path, summary = get_or_solve("nedc", "hybrid-cold")
>>> summary["fuel_g"], summary["cached"]
(..., False)
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
from pathlib import Path
from typing import Any, Callable

from mhems.cycles import load_cycle
from mhems.errors import PolicyError
from mhems.params import load_plant_params
from mhems.paths import REPO_ROOT
from mhems.policy import load_policy
from mhems.settings import get_setting
from mhems_offline.dp.problem import DPGrids, DPProblem, load_dp_grids


def cache_dir() -> Path:
    """``$MHEMS_CACHE_DIR`` or ``<repo>/.cache/policies``."""
    env = os.environ.get("MHEMS_CACHE_DIR")
    return Path(env) if env else REPO_ROOT / ".cache" / "policies"


def cache_key(problem: DPProblem) -> str:
    """Content hash of everything that determines the policy and its metadata figures."""
    from mhems.model.jit import model_source_sha256
    from mhems_offline.dp.solver import SOLVER_VERSION

    ident = {
        "cycle_sha256": problem.cycle.sha256, "params_sha256": problem.plant.sha256,
        "setting": dataclasses.asdict(problem.setting), "with_theta": problem.with_theta,
        "grids": problem.grids.to_dict(), "solver_version": SOLVER_VERSION,
        "model_sha256": model_source_sha256(),  # an edited model must not reuse old policies
    }
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()


def policy_path(problem: DPProblem, directory: Path | None = None) -> Path:
    """Where the cache keeps the policy of ``problem``."""
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", problem.cycle.name).strip("_")
    theta = "theta" if problem.with_theta else "notheta"
    return (directory or cache_dir()) / f"{stem}-{problem.setting.name}-{theta}-{cache_key(problem)[:16]}.npz"


def _summary(path: Path, md: dict[str, Any], cached: bool) -> dict[str, Any]:
    out = dict(md.get("summary") or {})
    out.update(policy_file=str(path), policy_bytes=path.stat().st_size, cached=cached)
    return out


def store(result, directory: Path | None = None) -> Path:
    """Save a ``DPResult``'s policy into the cache; returns its path."""
    path = policy_path(result.problem, directory)
    result.policy.save(path)
    return path


def lookup(problem: DPProblem, directory: Path | None = None) -> tuple[Path, dict[str, Any]] | None:
    """The cached policy of ``problem`` as (path, summary), or None (missing or unusable)."""
    path = policy_path(problem, directory)
    if not path.exists():
        return None
    try:
        pol = load_policy(path, problem.cycle.sha256, problem.plant.sha256,
                          cycle_name=problem.cycle.name, expect_powertrain=problem.setting.powertrain)
    except PolicyError:
        return None  # a damaged entry is solved again and overwritten
    out = _summary(path, pol.metadata, cached=True)
    out["policy_sha256"] = pol.sha256
    return path, out


def get_or_solve(cycle_name: str, setting_name: str, params_path: str | os.PathLike | None = None,
                 with_theta: bool = True, *, grids: DPGrids | None = None, directory: Path | None = None,
                 progress: Callable[[int, int], None] | None = None) -> tuple[Path, dict[str, Any]]:
    """The policy file for (cycle, setting, parameters, with_theta), solved only if not cached.

    Parameters
    ----------
    cycle_name
        Cycle name (``cycles/``) or CSV path.
    setting_name
        A Table II setting (``params/settings.yaml``).
    params_path
        Plant parameter YAML (default ``params/plant.yaml``).
    with_theta
        Theta as a DP state (True) or the warm model's policy (False).
    grids
        DP grids (default ``params/dp.yaml``).
    directory
        Cache directory (default ``cache_dir()``).
    progress
        Passed to the solver when a solve is needed.

    Returns
    -------
    (Path, dict)
        The policy file and the solve's summary (``mhems solve --json`` keys) plus
        ``policy_file``, ``policy_bytes``, ``policy_sha256`` and ``cached``.

    Raises
    ------
    CycleError, SettingError, ParameterError, ProblemError
        For an unknown cycle or setting or bad parameter files.
    """
    from mhems_offline.dp.solver import solve

    cycle = load_cycle(cycle_name)
    setting = get_setting(setting_name)
    params = load_plant_params(params_path)
    problem = DPProblem(cycle, setting, params, grids if grids is not None else load_dp_grids(), with_theta)
    hit = lookup(problem, directory)
    if hit is not None:
        return hit
    result = solve(problem, progress=progress)
    path = store(result, directory)
    out = _summary(path, result.policy.metadata, cached=False)
    out["policy_sha256"] = result.policy.sha256
    return path, out
