"""Exceptions of mhems_offline, raised at its boundaries (problem set-up, solve entry)."""

from __future__ import annotations

from mhems.errors import MhemsError, ParameterError, PolicyError

__all__ = ["ExecutorError", "MhemsError", "ParameterError", "PolicyError", "ProblemError", "SolverError",
           "SweepError"]


class ProblemError(MhemsError, ValueError):
    """A DP problem is inconsistent: grids outside the plant's state range, wrong types."""


class SolverError(MhemsError, RuntimeError):
    """The solver could not produce a result (e.g. no feasible control from x(0))."""


class SweepError(MhemsError, ValueError):
    """A sweep spec is invalid (unknown key, bad value, empty product) or its output is in use."""


class ExecutorError(MhemsError, RuntimeError):
    """The Dask scheduler cannot be reached or the cluster cannot be started."""
