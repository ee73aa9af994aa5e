"""The bounds of every command-line number that scales work or memory, in one place.

Every count, size, horizon, seed and time of the ``mhems`` commands is checked against
these bounds when the arguments are parsed, before any file is read or anything large is
allocated. The check is an argparse ``type=``: a value out of range (or NaN, inf, not a
number) is a usage error, exit code 2, with one line naming the option, the value and the
limit::

    mhems preview: error: argument --horizons: 100000000 is above the limit 120
    (mhems.limits.MAX_HORIZON_S)

:func:`document` appends each option's range to its ``--help`` text.

Bounds that need more than the argument (the DP's memory, a cycle's length, a policy
file's size) are checked by the library before the work: ``mhems_offline.dp.memory``
(``check_memory``), ``mhems.cycles.MAX_CYCLE_SAMPLES``, ``mhems.policy.max_policy_bytes``,
``mhems.strategy_file.MAX_BYTES``, ``mhems.npz.MAX_TEXT_MEMBER_BYTES``.

Example
-------
>>> import argparse
>>> from mhems.limits import MAX_SEED, bounded_int, document
>>> ap = argparse.ArgumentParser(prog="demo")
>>> _ = ap.add_argument("--seed", type=bounded_int("MAX_SEED", 0, MAX_SEED), default=0, help="seed")
>>> document(ap)
>>> ap.parse_args(["--seed", "3"]).seed
3
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Callable

__all__ = ["MAX_BAG_RATE", "MAX_DOMAIN_ID", "MAX_DWELL_S", "MAX_ERROR_LEVELS", "MAX_GAP_S", "MAX_GRID_E_STEP_J",
           "MAX_GRID_SIGMA_STEP", "MAX_GRID_THETA_STEP_K", "MAX_HORIZON_S", "MAX_JOBS", "MAX_LEVELS",
           "MAX_LIST_ITEMS", "MAX_MISSES", "MAX_NOISE_REL", "MAX_PORT", "MAX_RTF", "MAX_PENALTY_G", "MAX_PREVIEW_SIGMA_KMH", "MAX_SEED",
           "MAX_SPEED_NOISE_M_S", "MAX_TEMP_C", "MAX_THREADS", "MAX_TIMEOUT_S", "MAX_WORKERS", "MAX_ZONE_LENGTH_M",
           "MIN_BAG_RATE", "MIN_GAP_S", "MIN_GRID_STEP", "MIN_RTF", "MIN_TEMP_C", "Bounded", "bounded_float", "bounded_int",
           "document", "number_list"]

#: ``mhems emulate --rtf``: a step of 1 s lasts 1 / rtf s of wall time; at 1000 that is 1 ms,
#: below the scheduler's reach on this kind of machine (docs/EMULATION.md, "Real time").
MIN_RTF = 1e-3
MAX_RTF = 1000.0
#: ``mhems emulate --max-misses``: at most one miss per step of the longest cycle.
MAX_MISSES = 172_801  # = mhems.cycles.MAX_CYCLE_SAMPLES (tested)
#: ``mhems live --port``.
MAX_PORT = 65_535

#: Seeds (``--seed``, ``--preview-seed``): numpy's ``default_rng`` takes any non-negative
#: int; 32 bits are plenty and keep a seed printable.
MAX_SEED = 2**32 - 1
#: Parallel processes of ``mhems paper --jobs`` (each holds a DP solve in memory).
MAX_JOBS = 64
#: Local Dask workers and numba threads per worker of ``mhems sweep``.
MAX_WORKERS = 64
MAX_THREADS = 64
#: Entries of a comma-separated list option (``--horizons``, ``--noise-kmh``,
#: ``--penalties``, ``--off-dwells``, ``--on-dwells``): each entry is a whole run or solve.
MAX_LIST_ITEMS = 32
#: ``mhems converge --levels`` (each level has 4x the states of the one before).
MAX_LEVELS = 8
#: ``mhems paper --error-levels`` (refinements: level N has 4^N x the states).
MAX_ERROR_LEVELS = 3
#: ``mhems cycles import --max-gap-s`` [s]: below 1 s every 1 Hz log has gaps; an hour of
#: dropout interpolated is no drive any more.
MIN_GAP_S = 1.0
MAX_GAP_S = 3600.0
#: ``mhems route --zone-length-m`` [m] (0: one speed per segment).
MAX_ZONE_LENGTH_M = 100_000.0
#: ``mhems bag play --rate``: the player's speed factor.
MIN_BAG_RATE = 1e-3
MAX_BAG_RATE = 1000.0
#: ``--domain-id``: the ROS 2 domains that map to valid UDP ports.
MAX_DOMAIN_ID = 232
#: ``--timeout`` [s] of a command waiting on another process.
MAX_TIMEOUT_S = 3600.0
#: ``mhems evaluate --speed-noise`` [m/s]: the coloured noise's standard deviation.
MAX_SPEED_NOISE_M_S = 10.0
#: Preview horizons [s] (``--horizon``, ``--horizons``, ``--noise-horizon``): the
#: preview's own limit (``mhems.preview.MAX_HORIZON_STEPS``) at the cycles' 1 s step.
MAX_HORIZON_S = 120.0  # = MAX_HORIZON_STEPS (a test holds them equal; this module imports nothing heavy)
#: ``--preview-sigma-kmh``, ``--noise-kmh`` [km/h] (``mhems.preview.noisy.MAX_SIGMA_KMH``).
MAX_PREVIEW_SIGMA_KMH = 100.0  # = MAX_SIGMA_KMH (tested)
#: ``mhems identify synth --noise`` [-]: relative noise.
MAX_NOISE_REL = 1.0
#: Temperatures of ``mhems identify`` [degC]: above absolute zero and within what an oil
#: sump sees (a cold start in the arctic to an overheated engine).
MIN_TEMP_C = -60.0
MAX_TEMP_C = 200.0
#: DP grid steps of ``--grid`` / ``--e-step`` / ``--theta-step`` [J, K]; ``--sigma-step``
#: lies in (0, 1]. Too fine a grid is refused by the per-axis limit of the grids and by the
#: memory check before the solve (``mhems_offline.dp.memory.check_memory``).
#: The finest step accepted at all (1e-6 J, K or sigma: far below any grid that fits in
#: memory; it keeps the grids' own "N grid points" messages short).
MIN_GRID_STEP = 1e-6
MAX_GRID_E_STEP_J = 1e7
MAX_GRID_THETA_STEP_K = 1000.0
MAX_GRID_SIGMA_STEP = 1.0
#: ``mhems tradeoff --penalties`` [g per engine start].
MAX_PENALTY_G = 1000.0
#: ``mhems tradeoff --off-dwells`` / ``--on-dwells`` [s] (``mhems.params.DWELL_MAX_S``).
MAX_DWELL_S = 60.0  # = DWELL_MAX_S (tested)


def _fmt(x: float | int) -> str:
    """A limit as people write it: 4294967295, 120, 0.001 (not 4.29497e+09)."""
    if isinstance(x, int) or (float(x).is_integer() and abs(x) < 1e15):
        return str(int(x))
    return f"{x:g}"


def _number(text: str, integer: bool) -> float | int:
    """``text`` as an int or a finite float; ArgumentTypeError names what it is not."""
    s = str(text).strip()
    if len(s) > 40:
        raise argparse.ArgumentTypeError(f"{s[:20]!r}... is not a number")
    try:
        v: float | int = int(s) if integer else float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r} is not {'a whole number' if integer else 'a number'}") from None
    if not integer and not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{s!r} is not a finite number")
    return v


class Bounded:
    """An argparse ``type=`` that parses a number and checks ``lo <= value <= hi``.

    Parameters
    ----------
    name
        The constant that holds the upper limit (named in the message), e.g. "MAX_SEED"
        (of this module) or a dotted name of another module's constant.
    lo, hi
        The bounds, both included.
    integer
        An int (True) or a finite float.
    lo_open
        The lower bound is excluded (a step, a rate: ``value > lo``).
    """

    def __init__(self, name: str, lo: float, hi: float, *, integer: bool = False, lo_open: bool = False):
        self.name, self.lo, self.hi, self.integer, self.lo_open = name, lo, hi, integer, lo_open
        self.__name__ = "int" if integer else "number"  # argparse's fallback message uses it

    @property
    def range_text(self) -> str:
        """``"1 .. 64"``, ``"> 0 .. 1"``."""
        return f"{'> ' if self.lo_open else ''}{_fmt(self.lo)} .. {_fmt(self.hi)}"

    def check(self, v: float | int, shown: str | None = None) -> float | int:
        """``v`` if it is in range, else ArgumentTypeError naming the value and the limit."""
        shown = shown if shown is not None else _fmt(v)
        if v > self.hi:
            where = self.name if "." in self.name else f"mhems.limits.{self.name}"
            raise argparse.ArgumentTypeError(f"{shown} is above the limit {_fmt(self.hi)} ({where})")
        if v < self.lo or (self.lo_open and v == self.lo):
            raise argparse.ArgumentTypeError(f"{shown} is {'not above' if self.lo_open else 'below'} the lower "
                                             f"limit {_fmt(self.lo)} (allowed {self.range_text})")
        return v

    def __call__(self, text: str) -> float | int:
        v = _number(text, self.integer)
        return self.check(v, str(text).strip())


def bounded_int(name: str, lo: int, hi: int) -> Bounded:
    """An int option in ``lo .. hi``; ``name`` is the constant of the upper limit."""
    return Bounded(name, lo, hi, integer=True)


def bounded_float(name: str, lo: float, hi: float, *, lo_open: bool = False) -> Bounded:
    """A finite float option in ``lo .. hi`` (``lo_open``: ``> lo``)."""
    return Bounded(name, lo, hi, lo_open=lo_open)


class _NumberList:
    """An argparse ``type=`` for "A,B,C": every entry a number in range, at most
    ``MAX_LIST_ITEMS`` entries; returns the text unchanged (the command splits it)."""

    def __init__(self, item: Bounded, *, allow_empty: bool = False):
        self.item, self.allow_empty = item, allow_empty
        self.__name__ = "list"
        self.range_text = f"at most {MAX_LIST_ITEMS} entries, each {item.range_text}"

    def __call__(self, text: str) -> str:
        parts = [p.strip() for p in str(text).split(",") if p.strip()]
        if len(parts) > MAX_LIST_ITEMS:
            raise argparse.ArgumentTypeError(f"{len(parts)} entries is above the limit {MAX_LIST_ITEMS} "
                                             f"(mhems.limits.MAX_LIST_ITEMS)")
        if not parts and not self.allow_empty:
            raise argparse.ArgumentTypeError(f"{str(text)[:40]!r}: expected numbers separated by commas")
        for p in parts:
            self.item(p)
        return text


def number_list(item: Bounded, *, allow_empty: bool = False) -> Callable[[str], str]:
    """A comma-separated list option of at most ``MAX_LIST_ITEMS`` numbers, each checked by
    ``item``; the value stays the text (``allow_empty``: "" is allowed)."""
    return _NumberList(item, allow_empty=allow_empty)


def _one_line_error(ap: argparse.ArgumentParser) -> Callable[[str], None]:
    def error(message: str) -> None:
        # the project's rule for bad input: exit 2 and one line on stderr (argparse's own
        # error() prints the whole usage first)
        sys.stderr.write(f"mhems: error: {message} (see {ap.prog} --help)\n")
        sys.exit(2)

    return error


def document(ap: argparse.ArgumentParser) -> None:
    """Append ``[allowed: RANGE]`` to the ``--help`` text of every bounded option of ``ap``
    (and of its sub-parsers), so that ``--help`` lists every limit; and make each parser's
    usage errors (a value out of its limit, a missing or unknown argument) one line on stderr,
    ``mhems: error: argument --x: ... (see PROG --help)``, exit 2."""
    ap.error = _one_line_error(ap)  # type: ignore[method-assign]
    for action in ap._actions:  # argparse keeps no public list of the options
        rng = getattr(action.type, "range_text", None)
        if rng and action.help is not argparse.SUPPRESS and "[allowed:" not in (action.help or ""):
            action.help = f"{action.help or ''} [allowed: {rng.replace('%', '%%')}]".strip()
        for sub in getattr(action, "choices", None) or {}:
            if isinstance(action, argparse._SubParsersAction):
                document(action.choices[sub])
