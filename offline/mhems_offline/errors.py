"""Exceptions of mhems_offline, raised at its boundaries (problem set-up, solve entry)."""

from __future__ import annotations

from mhems.errors import MhemsError, ParameterError, PolicyError

__all__ = ["MhemsError", "ParameterError", "PolicyError", "ProblemError", "SolverError"]


class ProblemError(MhemsError, ValueError):
    """A DP problem is inconsistent: grids outside the plant's state range, wrong types."""


class SolverError(MhemsError, RuntimeError):
    """The solver could not produce a result (e.g. no feasible control from x(0))."""
