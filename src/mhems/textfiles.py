"""Reading the project's text inputs (cycle and fuel-map CSVs, parameter YAML): UTF-8,
a leading byte-order mark accepted, a size limit, and errors that name the file.

>>> from mhems.textfiles import read_text_file
>>> from mhems.errors import CycleError
>>> text = read_text_file(path, what="cycle", error=CycleError)     # doctest: +SKIP
"""

from __future__ import annotations

import os
from pathlib import Path

from mhems.errors import MhemsError

__all__ = ["MAX_TEXT_BYTES", "read_text_file"]

#: Default size limit of a text input [bytes]: far above any cycle, map or parameter file.
MAX_TEXT_BYTES = 64 * 1024 * 1024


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
        with path.open("rb") as f:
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
