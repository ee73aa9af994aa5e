"""Exceptions of the mhems library, raised at its boundaries (loading, solve entry)."""

from __future__ import annotations


class MhemsError(Exception):
    """Base class of every error mhems raises on purpose."""


class ParameterError(MhemsError, ValueError):
    """A parameter file is malformed: unknown or missing key, wrong type, bad value.

    The message names the file and the dotted key.
    """


class CycleError(MhemsError, ValueError):
    """A drive-cycle CSV is malformed or a cycle name is unknown.

    The message names the file and, where it applies, the line.
    """


class PolicyError(MhemsError, ValueError):
    """A policy file is unreadable, of another format version, or solved for another problem."""


class SettingError(MhemsError, ValueError):
    """An unknown setting name or an inconsistent setting."""
