"""Exceptions of mhems_offline, raised at its boundaries (problem set-up, solve entry, rig data)."""

from __future__ import annotations

from mhems.errors import MhemsError, ParameterError, PolicyError

__all__ = ["ExecutorError", "IdentificationError", "MhemsError", "ParameterError", "PolicyError", "ProblemError",
           "SolverError", "SweepError"]


class ProblemError(MhemsError, ValueError):
    """A DP problem is inconsistent: grids outside the plant's state range, wrong types."""


class SolverError(MhemsError, RuntimeError):
    """The solver could not produce a result (e.g. no feasible control from x(0))."""


class IdentificationError(MhemsError, ValueError):
    """Rig data that cannot identify a coefficient: a malformed CSV (the message names the
    file and the line), too few usable points, or a fit whose coefficients are not
    identifiable from the data (singular or ill-conditioned Jacobian)."""


class SweepError(MhemsError, ValueError):
    """A sweep spec is invalid (unknown key, bad value, empty product) or its output is in use."""


class ExecutorError(MhemsError, RuntimeError):
    """The Dask scheduler cannot be reached or the cluster cannot be started."""
