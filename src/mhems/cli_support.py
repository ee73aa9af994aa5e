"""What every command module shares: the error guard, argument parsing that returns an exit
code instead of raising ``SystemExit``, and a progress bar.

The guard is the one place where the project's errors (``MhemsError``) become exit code 2
and one line on stderr; Ctrl-C is exit 130; a reader that left a pipe (``mhems ... | head``)
is no error.

Example
-------
>>> import argparse
>>> from mhems.cli_support import guard, parse
>>> args = parse(argparse.ArgumentParser(prog="demo"), [])
>>> guard(lambda: 0)
0
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Callable, Sequence, TextIO

from mhems.errors import MhemsError

#: Exit code of bad input (an ``MhemsError``), as argparse uses for a usage error.
EXIT_BAD_INPUT = 2
#: Exit code of an interrupted command (128 + SIGINT).
EXIT_INTERRUPTED = 130


def guard(fn: Callable[[], int]) -> int:
    """Run ``fn`` and return its exit code; the project's errors end as one line on stderr.

    Parameters
    ----------
    fn
        The command's body; returns its exit code.

    Returns
    -------
    int
        ``fn()``; 2 after an ``MhemsError`` (``mhems: error: <message>`` on stderr), 130 after
        Ctrl-C, 0 when stdout's reader has gone (``BrokenPipeError``: nothing is wrong).
    """
    try:
        return fn()
    except MhemsError as exc:
        print(f"mhems: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("mhems: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # `mhems ... --json | head`: the reader left, nothing is wrong
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def parse(ap: argparse.ArgumentParser, argv: Sequence[str]) -> argparse.Namespace | int:
    """``ap.parse_args(argv)``, or the exit code argparse chose (``--help``: 0, a usage error: 2;
    argparse has already printed usage and the error)."""
    try:
        return ap.parse_args(list(argv))
    except SystemExit as exc:
        return int(exc.code or 0)


class Progress:
    """A one-line progress bar on stderr, drawn only when stderr is a terminal.

    Call it as ``progress(done, total)``; it redraws at most every 0.1 s and ends the line
    when ``done >= total``.
    """

    def __init__(self, label: str, stream: TextIO | None = None, enabled: bool | None = None, width: int = 30):
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.label, self.width = label, width
        self.t0 = time.perf_counter()
        self._last = -1.0

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled or total <= 0:
            return
        now = time.perf_counter()
        if done < total and now - self._last < 0.1:
            return
        self._last = now
        f = done / total
        n = int(round(f * self.width))
        el = now - self.t0
        eta = f" eta {el / f - el:5.1f} s" if 0 < f < 1 else ""
        self.stream.write(f"\r{self.label} [{'#' * n}{'.' * (self.width - n)}] {100 * f:5.1f}% "
                          f"{done}/{total} {el:6.1f} s{eta}   ")
        if done >= total:
            self.stream.write("\n")
        self.stream.flush()
