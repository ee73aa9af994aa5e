"""Chunk integrity of MCAP bags: every chunk that is read is bounds-checked, decompressed
with a cap and CRC-checked, and a bad one is an error that names it.

The ``mcap`` package's readers skip the chunk CRC unless asked, let the decompressors
allocate what a corrupt size field claims, and report a bad chunk without saying which.
Every read path of :mod:`mhems.bag` (info, export, plot, ``read_messages`` for replay,
the bag player) goes through :func:`read_chunk` instead.

A chunk is named by its number in file order (0-based; with a summary, its position
among the summary's chunk indexes sorted by offset) and by the file offset of its record.

>>> from mhems.bag.check import verify_bag        # the whole-file check, built on these
>>> report = verify_bag("bags/run.mcap")          # doctest: +SKIP
>>> report.ok, report.chunks, report.problems
(True, 42, [])
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import Chunk, DataEnd, Footer
from mcap.stream_reader import breakup_chunk

from mhems.bag.errors import BagError

__all__ = [
    "MAX_CHUNK_BYTES",
    "BadRecord",
    "CorruptChunkError",
    "decompress_chunk",
    "parse_chunk",
    "ScanState",
    "read_chunk",
    "scan",
]

#: Largest uncompressed chunk accepted [bytes]. The recorder writes 64 KiB chunks; a size
#: field above this is taken for corruption, not honoured with an allocation.
MAX_CHUNK_BYTES = 256 * 1024 * 1024
OP_CHUNK = 0x06
_CHUNK_FIXED = 8 + 8 + 8 + 4 + 4  # start, end, uncompressed size, crc, compression length
_COMPRESSIONS = ("", "none", "lz4", "zstd")
# what mcap's record parsers raise on garbage
_PARSE_ERRORS = (McapError, struct.error, EOFError, ValueError, KeyError, IndexError, UnicodeDecodeError,
                 OverflowError)


@dataclass(frozen=True)
class BadRecord:
    """A record of a bag that cannot be used (a chunk, or another record), and why."""

    kind: str  # "chunk", "metadata", "schema", ... or "record" when unknown
    offset: int  # file offset of the record (its opcode byte)
    reason: str
    length: int = 0  # bytes of the record (opcode + length + body); 0 if unknown
    index: int | None = None  # chunks: 0-based number in file order

    def describe(self) -> str:
        """``"chunk 3 at offset 12345: CRC mismatch (...)"``."""
        name = f"chunk {self.index}" if self.kind == "chunk" and self.index is not None else f"{self.kind} record"
        return f"{name} at offset {self.offset}: {self.reason}"


class CorruptChunkError(BagError):
    """A chunk of a bag is corrupt: bad CRC, bad compression, or fields that do not fit.

    The message names the file, the chunk (0-based, file order) and its file offset, and
    suggests ``mhems bag recover``; ``record`` holds the :class:`BadRecord`.
    """

    def __init__(self, path: Path, record: BadRecord) -> None:
        super().__init__(
            f"{path}: corrupt {record.describe()}. Run `mhems bag recover {path}` to keep the "
            f"good chunks"
        )
        self.path = path
        self.record = record


class _Bad(ValueError):
    """Internal: why a record is unusable (becomes a BadRecord)."""


def parse_chunk(body: bytes) -> Chunk:
    """The Chunk record of a record body (after opcode and length), checking that its
    fields fit in the body.

    Raises
    ------
    ValueError
        (``_Bad``) naming the field that does not fit.
    """
    if len(body) < _CHUNK_FIXED:
        raise _Bad(f"record of {len(body)} bytes is too short for a chunk")
    start, end, size, crc, comp_len = struct.unpack_from("<QQQII", body, 0)
    pos = _CHUNK_FIXED
    if comp_len > 16 or pos + comp_len + 8 > len(body):
        raise _Bad(f"compression name of {comp_len} bytes does not fit")
    try:
        compression = body[pos : pos + comp_len].decode("ascii")
    except UnicodeDecodeError:
        raise _Bad(f"compression name {body[pos : pos + comp_len]!r} is not text") from None
    pos += comp_len
    (data_len,) = struct.unpack_from("<Q", body, pos)
    pos += 8
    if pos + data_len > len(body):
        raise _Bad(f"data of {data_len} bytes does not fit in the record ({len(body) - pos} left)")
    return Chunk(compression=compression, data=body[pos : pos + data_len], message_end_time=end,
                 message_start_time=start, uncompressed_crc=crc, uncompressed_size=size)


def decompress_chunk(chunk: Chunk, *, max_bytes: int = MAX_CHUNK_BYTES) -> bytes:
    """The records of a chunk, decompressed with a cap and CRC-checked.

    At most ``uncompressed_size + 1`` bytes are ever produced (so a corrupt stream cannot
    expand without bound); the result must be exactly ``uncompressed_size`` bytes and, when
    the chunk carries a CRC (non-zero), match it.

    Raises
    ------
    ValueError
        (``_Bad``) saying what is wrong: size above ``max_bytes``, unknown compression,
        a decompression error, a size or CRC mismatch.
    """
    size = chunk.uncompressed_size
    if size > max_bytes:
        raise _Bad(f"declares {size} bytes uncompressed (more than the {max_bytes} accepted)")
    comp = chunk.compression
    if comp not in _COMPRESSIONS:
        raise _Bad(f"unknown compression {comp[:16]!r}")
    if comp in ("", "none"):
        data = chunk.data
    elif comp == "zstd":
        data = _unzstd(chunk.data, size + 1)
    else:
        data = _unlz4(chunk.data, size + 1)
    if len(data) > size:
        raise _Bad(f"{comp or 'uncompressed'} data holds more than the {size} bytes the chunk declares")
    if len(data) < size:
        raise _Bad(f"{comp or 'uncompressed'} data holds {len(data)} bytes, the chunk declares {size}")
    if chunk.uncompressed_crc != 0:
        crc = zlib.crc32(data)
        if crc != chunk.uncompressed_crc:
            raise _Bad(f"CRC mismatch (stored 0x{chunk.uncompressed_crc:08x}, computed 0x{crc:08x})")
    return data


def _unzstd(data: bytes, limit: int) -> bytes:
    try:
        import zstandard
    except ImportError:  # pragma: no cover - in the lock
        raise _Bad("zstd chunk, but the zstandard package is not installed") from None
    out = bytearray()
    try:
        with zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data), read_across_frames=True) as r:
            while len(out) < limit:
                block = r.read(min(1 << 20, limit - len(out)))
                if not block:
                    break
                out += block
    except zstandard.ZstdError as exc:
        raise _Bad(f"zstd data is corrupt ({exc})") from None
    return bytes(out)


def _unlz4(data: bytes, limit: int) -> bytes:
    try:
        import lz4.frame
    except ImportError:  # pragma: no cover - in the lock
        raise _Bad("lz4 chunk, but the lz4 package is not installed") from None
    try:
        d = lz4.frame.LZ4FrameDecompressor()
        out = d.decompress(data, max_length=limit)
    except RuntimeError as exc:  # lz4.frame reports corrupt frames as RuntimeError
        raise _Bad(f"lz4 data is corrupt ({exc})") from None
    if len(out) < limit and not d.eof:
        raise _Bad("lz4 data ends before the end of its frame")
    return out


def chunk_records(chunk: Chunk, data: bytes) -> list[Any]:
    """The records inside a chunk, from its decompressed ``data``.

    Raises
    ------
    ValueError
        (``_Bad``) if the records do not parse (a message's length beyond the chunk, ...).
    """
    plain = Chunk(compression="", data=data, message_end_time=chunk.message_end_time,
                  message_start_time=chunk.message_start_time, uncompressed_crc=0,
                  uncompressed_size=len(data))
    try:
        records = breakup_chunk(plain, validate_crc=False)
    except _PARSE_ERRORS as exc:
        raise _Bad(f"its records do not parse ({type(exc).__name__}: {exc})") from None
    _check_record_bounds(data)
    return records


def _check_record_bounds(data: bytes) -> None:
    """Each record inside a chunk must end inside it (breakup_chunk reads short silently)."""
    pos, n = 0, len(data)
    while pos < n:
        if pos + 9 > n:
            raise _Bad(f"a record header at byte {pos} of the chunk is cut off")
        _op, length = struct.unpack_from("<BQ", data, pos)
        if pos + 9 + length > n:
            raise _Bad(f"a record at byte {pos} of the chunk runs past its end")
        pos += 9 + length


def read_chunk(stream: IO[bytes], offset: int, file_size: int, index: int, path: Path,
               *, max_bytes: int = MAX_CHUNK_BYTES) -> tuple[Chunk, list[Any]]:
    """Read, check and break up the chunk whose record starts at ``offset``.

    Returns
    -------
    (Chunk, records)
        The chunk and the records inside it (messages, schemas, channels).

    Raises
    ------
    CorruptChunkError
        Naming ``path``, the chunk ``index`` and ``offset``: no chunk record there, a length
        past the end of the file, bad compression, size or CRC mismatch, unparsable records.
    """
    try:
        chunk, records, _length = _read_chunk(stream, offset, file_size, max_bytes)
    except _Bad as exc:
        raise CorruptChunkError(path, BadRecord("chunk", offset, str(exc), index=index)) from None
    except OSError as exc:
        raise BagError(f"{path}: cannot read chunk {index} at offset {offset}: {exc.strerror or exc}") from None
    return chunk, records


def _read_chunk(stream: IO[bytes], offset: int, file_size: int, max_bytes: int) -> tuple[Chunk, list[Any], int]:
    if offset < 8 or offset + 9 > file_size:
        raise _Bad(f"offset is outside the file ({file_size} bytes)")
    stream.seek(offset)
    head = stream.read(9)
    opcode, length = struct.unpack("<BQ", head)
    if opcode != OP_CHUNK:
        raise _Bad(f"no chunk record there (opcode 0x{opcode:02x})")
    if offset + 9 + length > file_size:
        raise _Bad(f"record length {length} runs past the end of the file")
    body = stream.read(length)
    chunk = parse_chunk(body)
    data = decompress_chunk(chunk, max_bytes=max_bytes)
    return chunk, chunk_records(chunk, data), 9 + length


def check_chunk_record(record: bytes, *, max_bytes: int = MAX_CHUNK_BYTES) -> tuple[Chunk, list[Any]]:
    """Check one whole chunk record (opcode + length + body) held in memory.

    Raises
    ------
    ValueError
        (``_Bad``) saying what is wrong.
    """
    if len(record) < 9:
        raise _Bad("record header cut off")
    opcode, length = struct.unpack_from("<BQ", record, 0)
    if opcode != OP_CHUNK:
        raise _Bad(f"not a chunk record (opcode 0x{opcode:02x})")
    if 9 + length != len(record):
        raise _Bad(f"record length {length} does not match its {len(record) - 9} bytes")
    chunk = parse_chunk(record[9:])
    data = decompress_chunk(chunk, max_bytes=max_bytes)
    return chunk, chunk_records(chunk, data)


# --- sequential scan -------------------------------------------------------------
MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_DATA_END = 0x01, 0x02, 0x0F
_OP_NAMES = {0x01: "header", 0x02: "footer", 0x03: "schema", 0x04: "channel", 0x05: "message",
             0x06: "chunk", 0x07: "message index", 0x08: "chunk index", 0x09: "attachment",
             0x0A: "attachment index", 0x0B: "statistics", 0x0C: "metadata", 0x0D: "metadata index",
             0x0E: "summary offset", 0x0F: "data end"}


@dataclass
class ScanState:
    """How far :func:`scan` got (filled in while it runs)."""

    complete: bool = False  # ended with a data-end record and a footer
    chunks: int = 0  # good chunks read
    valid_bytes: int = 0  # end of the last good record
    reason: str = ""  # why the scan stopped
    dropped: list[BadRecord] = field(default_factory=list)  # bad records skipped


def _records_of(record: bytes) -> list[Any]:
    """A non-chunk record (opcode + length + body) parsed by mcap, inside its length.

    Raises
    ------
    McapError, struct.error, ...
        If the body does not parse (a field runs past the record: ``EndOfFile``).
    """
    from mcap import records as R

    readers = {0x01: R.Header.read, 0x02: R.Footer.read, 0x03: R.Schema.read, 0x04: R.Channel.read,
               0x07: R.MessageIndex.read, 0x08: R.ChunkIndex.read, 0x09: R.Attachment.read,
               0x0A: R.AttachmentIndex.read, 0x0B: R.Statistics.read, 0x0C: R.Metadata.read,
               0x0D: R.MetadataIndex.read, 0x0E: R.SummaryOffset.read, 0x0F: R.DataEnd.read}
    opcode, length = struct.unpack_from("<BQ", record, 0)
    stream = ReadDataStream(io.BytesIO(record[9:]))
    if opcode == 0x05:
        return [R.Message.read(stream, length)]
    read = readers.get(opcode)
    return [] if read is None else [read(stream)]  # unknown opcodes are skipped (MCAP spec)


def _plausible(buf: Any, pos: int, size: int) -> bool:
    """Does a record (known opcode, length inside the file) start at ``pos``?"""
    if pos == size:
        return True  # the file ends there (scan reports it)
    if pos + 9 > size:
        return False
    opcode, length = struct.unpack_from("<BQ", buf, pos)
    return opcode in _OP_NAMES and pos + 9 + length <= size


def _next_good_chunk(buf: Any, start: int, size: int) -> int | None:
    """Offset of the next chunk record at or after ``start`` that passes every check
    (fields consistent, decompresses to its size, CRC), or None."""
    i = start
    while True:
        i = buf.find(b"\x06", i, max(i, size - 9))
        if i < 0:
            return None
        (length,) = struct.unpack_from("<Q", buf, i + 1)
        end = i + 9 + length
        if length >= _CHUNK_FIXED + 8 and end <= size:
            # cheap test first: an exact chunk layout (no padding), a known compression
            comp_len = struct.unpack_from("<I", buf, i + 9 + 28)[0]
            if comp_len <= 16 and i + 9 + _CHUNK_FIXED + comp_len + 8 <= end:
                (data_len,) = struct.unpack_from("<Q", buf, i + 9 + _CHUNK_FIXED + comp_len)
                if _CHUNK_FIXED + comp_len + 8 + data_len == length:
                    try:
                        check_chunk_record(buf[i:end])
                        return i
                    except _Bad:
                        pass
        i += 1


def scan(path: str | os.PathLike[str], state: ScanState | None = None, *, strict: bool = False):
    """Read the records of an MCAP file one by one, in file order.

    Chunks are checked (:func:`check_chunk_record`) and broken up into their records;
    summary-section records are not yielded. A record that is cut off by the end of the
    file (a crash) ends the scan. A bad record in the middle (a flipped bit) is skipped:
    with its length intact the scan goes on right after it, otherwise at the next chunk
    that passes every check. ``state`` says what was skipped and why the scan stopped.

    Parameters
    ----------
    path
        The MCAP file.
    state
        Filled in with the progress (optional).
    strict
        Raise :class:`CorruptChunkError` at the first bad record instead of skipping it.

    Raises
    ------
    BagError
        If the file is missing, a directory, or does not start with the MCAP magic and a
        Header record.
    CorruptChunkError
        With ``strict``, at the first bad record.
    """
    import mmap

    path = Path(path)
    state = state if state is not None else ScanState()
    if not path.exists():
        raise BagError(f"{path}: no such file")
    if path.is_dir():
        raise BagError(f"{path}: is a directory, expected an .mcap file")
    if not path.is_file():
        raise BagError(f"{path}: not a regular file (a FIFO, a socket or a device); refused")
    try:
        with path.open("rb") as f:
            size = os.fstat(f.fileno()).st_size
            if f.read(len(MAGIC)) != MAGIC:
                raise BagError(f"{path}: not an MCAP file (bad magic)")
            buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    except OSError as exc:
        raise BagError(f"{path}: cannot read: {exc.strerror or exc}") from None
    with buf:
        yield from _scan(path, buf, size, state, strict)


def _scan(path: Path, buf: Any, size: int, state: ScanState, strict: bool):
    pos = len(MAGIC)
    state.valid_bytes = pos
    chunk_no = 0
    first = True

    def skip(bad: BadRecord, after: int) -> int | None:
        """Record ``bad``; the offset to go on at (None: stop)."""
        if strict:
            raise CorruptChunkError(path, bad)
        state.dropped.append(bad)
        if _plausible(buf, after, size):
            return after
        return _next_good_chunk(buf, bad.offset + 1, size)

    while True:
        if pos + 9 > size:
            state.reason = "end of file inside a record header" if pos < size else "end of file"
            return
        opcode, length = struct.unpack_from("<BQ", buf, pos)
        if first and opcode != OP_HEADER:
            raise BagError(f"{path}: not an MCAP file (first record is not a Header)")
        first = False
        kind = _OP_NAMES.get(opcode, f"unknown (opcode 0x{opcode:02x})")
        end = pos + 9 + length
        if end > size:
            reason = (f"incomplete record (opcode 0x{opcode:02x}, {length} bytes) at offset {pos}: "
                      f"file ends {size - pos - 9} bytes into it")
            nxt = _next_good_chunk(buf, pos + 1, size)
            if nxt is None:  # the usual case: the end of a file cut by a crash
                state.reason = reason
                return
            bad = BadRecord(kind, pos, f"length {length} runs past the end of the file",
                            index=chunk_no if opcode == OP_CHUNK else None)
            chunk_no += opcode == OP_CHUNK
            if strict:
                raise CorruptChunkError(path, bad)
            state.dropped.append(bad)
            pos = nxt
            continue
        record = buf[pos:end]
        bad: BadRecord | None = None
        if opcode == OP_CHUNK:
            try:
                _chunk, records = check_chunk_record(record)
            except _Bad as exc:
                bad = BadRecord("chunk", pos, str(exc), 9 + length, index=chunk_no)
            else:
                state.chunks += 1
            chunk_no += 1
        else:
            try:
                records = _records_of(record)
            except _PARSE_ERRORS as exc:
                bad = BadRecord(kind, pos, f"does not parse ({type(exc).__name__}: {exc})", 9 + length)
        if bad is not None:  # a chunk or another record that does not parse: one way on for both
            nxt = skip(bad, end)
            if nxt is None:
                what = "chunk" if opcode == OP_CHUNK else f"{kind} record"
                state.reason = f"corrupt {what} at offset {bad.offset} and no good chunk after it"
                return
            pos = nxt
            continue
        pos = end
        state.valid_bytes = pos
        for rec in records:
            if not isinstance(rec, (DataEnd, Footer)):
                yield rec
        if opcode == OP_DATA_END:
            # the summary section follows; the footer tells us the file is whole
            tail = buf[pos:size]
            state.complete = tail.endswith(MAGIC) and len(tail) >= 37
            state.valid_bytes = size if state.complete else pos
            state.reason = "complete file" if state.complete else "data end without footer"
            return
        if opcode == OP_FOOTER:
            state.reason = "footer without data end"
            return


# --- section CRCs ----------------------------------------------------------------
_FOOTER_LEN = 9 + 20


def _footer(stream: IO[bytes], size: int) -> tuple[int, int, int, int] | None:
    """(footer offset, summary_start, summary_offset_start, summary_crc), or None."""
    pos = size - len(MAGIC) - _FOOTER_LEN
    if pos < len(MAGIC):
        return None
    stream.seek(pos)
    raw = stream.read(_FOOTER_LEN)
    if len(raw) != _FOOTER_LEN:
        return None
    opcode, length, start, offset_start, crc = struct.unpack("<BQQQI", raw)
    if opcode != OP_FOOTER or length != 20:
        return None
    return pos, start, offset_start, crc


def _crc32_of(stream: IO[bytes], offset: int, length: int) -> int | None:
    """CRC-32 of ``length`` bytes of ``stream`` from ``offset``, or None if the file ends
    before them. Read in 1 MiB blocks: a section may be as large as the file."""
    stream.seek(offset)
    crc = 0
    while length > 0:
        block = stream.read(min(length, 1 << 20))
        if not block:
            return None
        crc = zlib.crc32(block, crc)
        length -= len(block)
    return crc


def summary_crc_problem(stream: IO[bytes], size: int) -> str | None:
    """Why the summary section fails its CRC (stored in the footer), or None if it passes
    (or carries no CRC). The summary holds the chunk indexes, schemas and channels that
    the seeking reads trust, so it is checked whenever a bag is opened."""
    footer = _footer(stream, size)
    if footer is None:
        return "no footer"
    pos, start, _offset_start, stored = footer
    if stored == 0:
        return None
    begin = start or pos
    if not len(MAGIC) <= begin <= pos:
        return f"summary start {start} is outside the file"
    crc = _crc32_of(stream, begin, pos + 1 + 8 + 8 + 8 - begin)  # up to and including summary_offset_start
    if crc is None:
        return "summary section cut off"
    if crc != stored:
        return f"summary section CRC mismatch (stored 0x{stored:08x}, computed 0x{crc:08x})"
    return None


def data_crc_problem(stream: IO[bytes], size: int) -> str | None:
    """Why the data section fails the CRC of its Data End record, or None (passes, or no
    CRC stored). Covers what chunk CRCs do not: records outside chunks (metadata)."""
    footer = _footer(stream, size)
    if footer is None:
        return "no footer"
    pos, start, _offset_start, _crc = footer
    end_pos = (start or pos) - 13
    if end_pos < len(MAGIC):
        return None
    stream.seek(end_pos)
    raw = stream.read(13)
    if len(raw) != 13 or raw[0] != OP_DATA_END or struct.unpack_from("<Q", raw, 1)[0] != 4:
        return None  # no Data End right before the summary: nothing to check against
    (stored,) = struct.unpack_from("<I", raw, 9)
    if stored == 0:
        return None
    crc = _crc32_of(stream, 0, end_pos)
    if crc is None:
        return "data section cut off"
    if crc != stored:
        return (f"data section CRC mismatch (stored 0x{stored:08x}, computed 0x{crc:08x}): a record "
                f"outside the chunks (metadata, schema, channel) is corrupt")
    return None
