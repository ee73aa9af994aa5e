"""Exceptions of the ROS 2 package, all ``mhems.errors.MhemsError`` (the ``mhems`` command
prints one line for each and exits 2)."""

from __future__ import annotations

from mhems.errors import MhemsError


class LaunchError(MhemsError):
    """The emulation cannot be started as asked (bad option, mismatched policy, ...)."""


class RunIdError(MhemsError, ValueError):
    """A run id that is not a valid ROS name token, or one already live in the domain."""


class ServiceClientError(MhemsError):
    """No server answered (service not found, timeout)."""


class RecorderConfigError(MhemsError, ValueError):
    """A recorder parameter is missing or invalid, or the output cannot be written (at start-up)."""


class PlayerConfigError(MhemsError, ValueError):
    """A bag-player parameter is missing or invalid, or the bag cannot be read (at start-up)."""


__all__ = ["LaunchError", "PlayerConfigError", "RecorderConfigError", "RunIdError", "ServiceClientError"]
