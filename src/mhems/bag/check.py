"""The whole-file check of an MCAP bag (``verify_bag``): every chunk read and checked (bounds,
decompression, size, CRC, records), then the data section's CRC; built on the chunk readers
of :mod:`mhems.bag.verify` and the index of :mod:`mhems.bag.reader`."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Message

from mhems.bag.errors import BagError
from mhems.bag.reader import chunk_offsets, open_bag
from mhems.bag.verify import BadRecord, CorruptChunkError, ScanState, data_crc_problem, read_chunk, scan


@dataclass
class VerifyReport:
    """Result of :func:`verify_bag`."""

    path: Path
    chunks: int = 0  # chunks checked
    messages: int = 0  # messages in the good chunks
    problems: list[BadRecord] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def verify_bag(path: str | os.PathLike[str], *, raise_on_error: bool = True) -> VerifyReport:
    """Read every chunk of a bag and check it (bounds, decompression, size, CRC, records).

    Uses the summary's chunk indexes; a file with a valid footer but without a summary is
    scanned record by record instead. When every chunk passes, the data section's CRC
    (if the file stores one, as :class:`~mhems.bag.writer.BagWriter` does) is checked too.

    Parameters
    ----------
    path
        The ``.mcap`` file.
    raise_on_error
        Raise on the first bad chunk (default) or return every problem in the report.

    Raises
    ------
    CorruptChunkError
        The first bad chunk (with ``raise_on_error``).
    BagError
        If the file cannot be opened as MCAP at all (missing, truncated, no footer).
    """
    path = Path(path)
    report = VerifyReport(path)
    with open_bag(path, decode=False) as reader:
        offsets = chunk_offsets(reader)
    if offsets is None:  # no chunk index: a sequential scan checks every chunk on its way
        state = ScanState()
        for record in scan(path, state, strict=raise_on_error):
            report.messages += isinstance(record, Message)
        report.problems = list(state.dropped)
        report.chunks = state.chunks + sum(r.kind == "chunk" for r in report.problems)
        return report
    size = path.stat().st_size
    with path.open("rb") as stream:
        for index, offset in enumerate(offsets):
            report.chunks += 1
            try:
                _chunk, records = read_chunk(stream, offset, size, index, path)
            except CorruptChunkError as exc:
                if raise_on_error:
                    raise
                report.problems.append(exc.record)
                continue
            report.messages += sum(isinstance(r, Message) for r in records)
        if not report.problems:
            problem = data_crc_problem(stream, size)
            if problem is not None:
                if raise_on_error:
                    raise BagError(f"{path}: {problem}. Run `mhems bag recover {path}` to rewrite it")
                report.problems.append(BadRecord("data section", 0, problem))
    return report
