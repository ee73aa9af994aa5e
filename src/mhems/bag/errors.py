"""Exceptions of mhems.bag, raised at its boundaries (opening, schema lookup, writing)."""

from __future__ import annotations

from mhems.errors import MhemsError


class BagError(MhemsError, ValueError):
    """A bag file is missing, unreadable, truncated or not an MCAP file, or a topic
    asked for is not in it. The message names the file (and the topic).
    """


class SchemaNotFoundError(BagError, LookupError):
    """No ``.msg`` definition was found for a message type (or one of its dependencies).

    The message names the type and the places searched.
    """


class BagWriteError(BagError, OSError):
    """The output file cannot be created or written (directory missing or read-only,
    disk full). The message names the path and the cause.
    """
