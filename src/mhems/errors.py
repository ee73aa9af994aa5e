"""Exceptions of the mhems library, raised at its boundaries (loading, solve entry)."""

from __future__ import annotations

import reprlib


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


class StrategyError(MhemsError, ValueError):
    """An unknown EMS strategy name, or a strategy without what it needs (e.g. a policy file)."""


class StrategyFileError(StrategyError):
    """A strategy file (``mhems.strategy_file``) is unreadable, of another format version or
    kind, or trained for another powertrain or parameter set. The message names the file."""


class FileFormatError(MhemsError, ValueError):
    """A data file (e.g. an ``.npz`` archive) is corrupt, truncated, of the wrong layout or
    larger than allowed. The message names the file and, where it applies, the member.
    """


class OutputError(MhemsError, ValueError):
    """An output path a command must not write (``mhems.outputs.check_output``): one of its
    inputs, a symbolic link, an existing file of another kind, a folder that cannot be made.
    The message names the flag, the path and the reason."""


# --- bounded reprs for error messages --------------------------------------------------
class _ShortRepr(reprlib.Repr):
    """``reprlib.Repr`` that never builds a long string first (a nested list of 10^8
    items, a 5000-digit int): reprs in messages stay small and cheap."""

    def __init__(self) -> None:
        super().__init__()
        self.maxlevel = 3
        self.maxlist = self.maxtuple = self.maxset = self.maxfrozenset = self.maxdeque = 6
        self.maxdict = 4
        self.maxstring = self.maxother = 80
        self.maxlong = 40

    def repr_int(self, x: int, level: int) -> str:
        if x.bit_length() > 128:  # repr() of a huge int is slow (and raises past 4300 digits)
            return f"<int of {x.bit_length()} bits>"
        return super().repr_int(x, level)


_SHORT = _ShortRepr()


def short_repr(value: object, limit: int = 80) -> str:
    """``repr(value)`` cut to at most ``limit`` characters (ending in ``...`` when cut).

    For user values in error messages: the cost is bounded too, whatever the value's size.
    """
    try:
        text = _SHORT.repr(value)
    except Exception:  # noqa: BLE001 - a broken __repr__ must not hide the real error
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: max(0, limit - 3)] + "..."
