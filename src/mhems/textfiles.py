"""Reading the project's text inputs (cycle and fuel-map CSVs, parameter YAML): UTF-8,
a leading byte-order mark accepted, a size limit, and errors that name the file.

>>> from mhems.textfiles import read_text_file
>>> from mhems.errors import CycleError
>>> text = read_text_file(path, what="cycle", error=CycleError)     # doctest: +SKIP
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path
from typing import BinaryIO

from mhems.errors import MhemsError

__all__ = ["MAX_TEXT_BYTES", "NotRegularFileError", "open_input", "read_text_file"]

#: Default size limit of a text input [bytes]: far above any cycle, map or parameter file.
MAX_TEXT_BYTES = 64 * 1024 * 1024


class NotRegularFileError(OSError):
    """An input that is a FIFO, a socket or a device (``open_input``)."""

    def __str__(self) -> str:
        return str(self.strerror)


def open_input(path: str | os.PathLike[str]) -> BinaryIO:
    """``open(path, "rb")`` for an input file, refusing anything but a regular file: a FIFO
    would block the command forever (opening one waits for a writer; here it is opened without
    waiting), a device or a socket would feed it without end. A directory raises
    IsADirectoryError as ``open`` does; the others :class:`NotRegularFileError`, whose text
    says what the file is, so callers report it like any unreadable input."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        mode = os.fstat(fd).st_mode
        if stat.S_ISDIR(mode):
            raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), str(path))
        if not stat.S_ISREG(mode):
            kind = ("a FIFO" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode)
                    else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "not a regular file")
            raise NotRegularFileError(errno.EINVAL, f"{kind}, not a regular file; refused", str(path))
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_text_file(path: str | os.PathLike[str], *, what: str, error: type[MhemsError],
                   max_bytes: int = MAX_TEXT_BYTES) -> str:
    """The text of a UTF-8 file; a UTF-8 byte-order mark at its start is dropped.

    Line ends are left as they are (``str.splitlines`` handles ``\\r\\n``).

    Parameters
    ----------
    path
        The file.
    what
        What the file is, for messages ("cycle", "parameter file").
    error
        The exception class to raise (``CycleError``, ``ParameterError``, ...).
    max_bytes
        Larger files are refused without being read.

    Raises
    ------
    error
        ``"<path>: cannot read <what>: <reason>"`` (missing, a directory, no permission),
        ``"<path>: <what> is larger than ..."``, or
        ``"<path>:<line>: not UTF-8 text (byte 0x.. at offset N); save it as UTF-8"``.
    """
    path = Path(path)
    try:
        with open_input(path) as f:
            data = f.read(max_bytes + 1)
    except OSError as exc:
        raise error(f"{path}: cannot read {what}: {exc.strerror or exc}") from None
    if len(data) > max_bytes:
        raise error(f"{path}: {what} is larger than {max_bytes} bytes; refused")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise error(f"{path}:{line}: not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start}); "
                    f"save the {what} as UTF-8") from None
