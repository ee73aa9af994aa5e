"""Read MCAP bags: decoded messages (``mcap`` + ``mcap_ros2``), metadata and summary (the
whole-file check is :mod:`mhems.bag.check`).

Every chunk read is checked (bounds, capped decompression, size, CRC) by
:mod:`mhems.bag.verify`; a bad one is a :class:`~mhems.bag.verify.CorruptChunkError`
naming the chunk and its file offset, never garbage data. :func:`mhems.bag.recover.recover`
salvages the good chunks of a damaged or truncated file.

Times are ns since the Unix epoch: ``log_time`` = when the recorder received the message,
``publish_time`` = when the publisher sent it (the DDS source timestamp).
"""

from __future__ import annotations

import contextlib
import heapq
import io
import os
import struct
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Message, Schema
from mcap.summary import Summary
from mcap_ros2.decoder import DecoderFactory

from mhems.bag.errors import BagError
from mhems.bag.schema import KNOWN_TOPIC_TYPES, expected_fields, field_names
from mhems.bag.verify import ScanState, read_chunk, scan, summary_crc_problem

__all__ = [
    "BagMessage",
    "BagSummary",
    "chunk_offsets",
    "iter_messages",
    "open_bag",
    "read_messages",
    "read_metadata",
    "read_summary",
    "topics_and_types",
]

# errors the mcap readers raise on corrupt input (besides McapError); OSError: a seek
# before the start (a file shorter than a footer) or past the end
_CORRUPT = (McapError, struct.error, EOFError, ValueError, KeyError, IndexError, UnicodeDecodeError,
            OverflowError, OSError)
# smallest valid MCAP: magic, header record (9 + 8), footer record (9 + 20), magic
_MIN_SIZE = 8 + 17 + 29 + 8


@dataclass(frozen=True)
class BagMessage:
    """One message of a bag."""

    topic: str
    type_name: str  # pkg/msg/Type
    log_time_ns: int
    publish_time_ns: int
    data: bytes  # raw CDR
    msg: Any = None  # decoded (mcap_ros2 object) or None if not decoded


def _check_file(path: Path) -> None:
    if not path.exists():
        raise BagError(f"{path}: no such file")
    if path.is_dir():
        raise BagError(f"{path}: is a directory, expected an .mcap file")
    if not path.is_file():  # a FIFO would block the reader, a device feed it without end
        raise BagError(f"{path}: not a regular file (a FIFO, a socket or a device); refused")
    if path.stat().st_size < _MIN_SIZE:
        raise BagError(f"{path}: not an MCAP file (too short: {path.stat().st_size} bytes)")


@contextlib.contextmanager
def open_bag(path: str | os.PathLike[str], *, decode: bool = True) -> Iterator[SeekingReader]:
    """Open an MCAP file with the ``mcap`` seeking reader (with the ROS 2 decoder).

    The summary is read, and its CRC checked, at once so that a truncated or damaged file
    fails here, with a hint. No record may claim more bytes than the file has (a corrupt length is an error, not an
    allocation). Read messages with :func:`iter_messages`, which checks every chunk; the
    reader's own ``iter_messages`` does not.

    Raises
    ------
    BagError
        If the file is missing, not MCAP, or truncated (no valid footer/summary).
    """
    path = Path(path)
    _check_file(path)
    try:
        stream: IO[bytes] = path.open("rb")
    except OSError as exc:
        raise BagError(f"{path}: cannot open: {exc.strerror}") from None
    with stream:
        size = os.fstat(stream.fileno()).st_size
        try:
            reader = SeekingReader(stream, decoder_factories=[DecoderFactory()] if decode else (),
                                   record_size_limit=size)
        except _CORRUPT as exc:
            raise BagError(f"{path}: not an MCAP file ({exc})") from None
        try:
            reader.get_summary()
            problem = summary_crc_problem(stream, size)
        except _CORRUPT:
            problem = "no valid footer/summary; was the recorder killed?"
        if problem is not None:
            raise BagError(
                f"{path}: truncated or corrupt MCAP file ({problem}). Run `mhems bag recover {path}` "
                f"to salvage the good chunks"
            )
        yield reader


@contextlib.contextmanager
def _reading(path: Path, what: str) -> Iterator[SeekingReader]:
    """:func:`open_bag` without decoders, where a corrupt record met in the ``with`` body is
    a BagError ``"<path>: <what> (<cause>)"`` (the mcap library raises built-in errors)."""
    with open_bag(path, decode=False) as reader:
        try:
            yield reader
        except _CORRUPT as exc:
            raise BagError(f"{path}: {what} ({exc})") from None


def chunk_offsets(reader: SeekingReader) -> list[int] | None:
    """File offsets of the chunk records listed in the summary, in file order (chunk
    ``i`` of every message is the ``i``-th of these); None without a summary or index."""
    summary = reader.get_summary()
    if summary is None or not summary.chunk_indexes:
        return None
    return sorted(c.chunk_start_offset for c in summary.chunk_indexes)


def _summary(reader: SeekingReader, path: Path) -> Summary:
    summary = reader.get_summary()
    if summary is None:
        # a valid file written without a summary: build the parts we use by scanning
        summary = Summary()
        for record in scan(path, ScanState(), strict=True):
            if isinstance(record, Schema):
                summary.schemas.setdefault(record.id, record)
            elif isinstance(record, Channel):
                summary.channels.setdefault(record.id, record)
    return summary


def topics_and_types(path: str | os.PathLike[str]) -> dict[str, str]:
    """Topic -> ROS 2 type name of every channel in the bag."""
    path = Path(path)
    with open_bag(path, decode=False) as reader:
        summary = _summary(reader, path)
        return {
            ch.topic: (summary.schemas[ch.schema_id].name if ch.schema_id in summary.schemas else "")
            for ch in summary.channels.values()
        }


def _check_topics(path: Path, wanted: Iterable[str] | None, available: Iterable[str]) -> list[str] | None:
    if wanted is None:
        return None
    wanted = list(wanted)
    known = set(available)
    missing = [t for t in wanted if t not in known]
    if missing:
        raise BagError(
            f"{path}: topic {', '.join(missing)} not in the bag (topics: "
            f"{', '.join(sorted(known)) or 'none'})"
        )
    return wanted


def iter_messages(
    path: str | os.PathLike[str],
    topics: Iterable[str] | None = None,
    *,
    decode: bool = True,
) -> Iterator[BagMessage]:
    """Messages of the bag in log-time order, optionally only of some topics.

    The file is checked (and the topics validated) when this is called, not when the
    iterator is first advanced. Each chunk is checked when it is read: the iterator
    raises at the first bad one, before yielding any of its messages.

    With ``decode``, the schema of each mhems topic (``/mhems/state``, ...) must be our
    type with our fields (:data:`~mhems.bag.schema.KNOWN_TOPIC_TYPES`).

    Raises
    ------
    BagError
        If the file cannot be read, a topic is not in the bag, or a schema of an mhems
        topic is foreign.
    CorruptChunkError
        At a bad chunk (a BagError too), naming the chunk and its offset.
    """
    path = Path(path)
    available = topics_and_types(path)
    wanted = _check_topics(path, topics, available)
    return _iter_messages(path, wanted, decode)


def _check_schema(path: Path, channel: Channel, schema: Schema | None) -> None:
    """Refuse a foreign schema on an mhems topic before anything decodes it."""
    expected = KNOWN_TOPIC_TYPES.get(channel.topic)
    if expected is None:
        return
    name = schema.name if schema is not None else "(no schema)"
    if name != expected:
        raise BagError(f"{path}: topic {channel.topic} has type {name[:100]}, expected {expected}")
    want = expected_fields(expected)
    if want is None:  # our definition is not installed: nothing to compare with
        return
    got = set(field_names(schema.data.decode("utf-8", "replace")))
    missing = [f for f in want if f not in got]
    if missing:
        raise BagError(f"{path}: topic {channel.topic}: the recorded {name} schema lacks field(s) "
                       f"{', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''} (recorded with "
                       f"another definition)")


class _Decoders:
    """One mcap_ros2 decoder per channel, created (and its schema checked) on first use."""

    def __init__(self, path: Path, summary: Summary) -> None:
        self.path = path
        self.summary = summary
        self.factory = DecoderFactory()
        self.cache: dict[int, Callable[[bytes], Any]] = {}

    def __call__(self, channel: Channel, schema: Schema | None, message: Message, where: str) -> Any:
        decoder = self.cache.get(channel.id)
        if decoder is None:
            _check_schema(self.path, channel, schema)
            try:
                # the vendored rosidl parser prints its own line to stderr before raising
                with contextlib.redirect_stderr(io.StringIO()):
                    decoder = self.factory.decoder_for(channel.message_encoding, schema)
            except Exception as exc:  # noqa: BLE001 - mcap_ros2 raises many types on a bad schema
                raise BagError(f"{self.path}: topic {channel.topic}: cannot use the recorded schema "
                               f"{schema.name if schema else ''} ({type(exc).__name__}: {str(exc)[:200]})") from None
            if decoder is None:
                raise BagError(f"{self.path}: topic {channel.topic}: no decoder for message encoding "
                               f"{channel.message_encoding[:40]!r}")
            self.cache[channel.id] = decoder
        try:
            return decoder(message.data)
        except Exception as exc:  # noqa: BLE001 - a CDR decoder fed bad bytes raises anything
            raise BagError(f"{self.path}: {where}: a {channel.topic} message does not decode "
                           f"({type(exc).__name__}: {str(exc)[:200]})") from None


def _iter_messages(path: Path, wanted: list[str] | None, decode: bool) -> Iterator[BagMessage]:
    with open_bag(path, decode=False) as reader:
        summary = _summary(reader, path)
        offsets = chunk_offsets(reader)
    decoders = _Decoders(path, summary) if decode else None
    if offsets is None:
        yield from _iter_scanned(path, summary, wanted, decoders)
        return
    yield from _iter_indexed(path, summary, offsets, wanted, decoders)


def _message(channel: Channel, schema: Schema | None, message: Message, decoders: _Decoders | None,
             where: str) -> BagMessage:
    decoded = decoders(channel, schema, message, where) if decoders is not None else None
    return BagMessage(channel.topic, schema.name if schema else "", message.log_time, message.publish_time,
                      message.data, decoded)


def _iter_indexed(path: Path, summary: Summary, offsets: list[int], wanted: list[str] | None,
                  decoders: _Decoders | None) -> Iterator[BagMessage]:
    """Messages of the chunks in the summary, merged in log-time order (ties: file order)."""
    wanted_set = set(wanted) if wanted is not None else None
    number = {off: i for i, off in enumerate(offsets)}
    heap: list[tuple] = []
    for ci in summary.chunk_indexes:
        if wanted_set is not None and ci.message_index_offsets:
            topics = {summary.channels[c].topic if c in summary.channels else None
                      for c in ci.message_index_offsets}
            if None not in topics and not topics & wanted_set:
                continue  # no message of the wanted topics in this chunk
        heap.append((ci.message_start_time, ci.chunk_start_offset, -1, None))
    heapq.heapify(heap)
    size = path.stat().st_size
    with path.open("rb") as stream:
        while heap:
            _t, offset, pos, item = heapq.heappop(heap)
            if item is not None:
                channel, schema, message, where = item
                yield _message(channel, schema, message, decoders, where)
                continue
            index = number[offset]
            where = f"chunk {index} at offset {offset}"
            _chunk, records = read_chunk(stream, offset, size, index, path)
            k = 0
            for record in records:
                if not isinstance(record, Message):
                    continue
                channel = summary.channels.get(record.channel_id)
                if channel is None:
                    raise BagError(f"{path}: {where}: message of channel {record.channel_id}, which the "
                                   f"summary does not list")
                if wanted_set is not None and channel.topic not in wanted_set:
                    continue
                schema = summary.schemas.get(channel.schema_id) if channel.schema_id else None
                heapq.heappush(heap, (record.log_time, offset, k, (channel, schema, record, where)))
                k += 1


def _iter_scanned(path: Path, summary: Summary, wanted: list[str] | None,
                  decoders: _Decoders | None) -> Iterator[BagMessage]:
    """Messages of a file without chunk index, in file order (every record checked)."""
    wanted_set = set(wanted) if wanted is not None else None
    channels = dict(summary.channels)
    schemas = dict(summary.schemas)
    for record in scan(path, ScanState(), strict=True):
        if isinstance(record, Schema):
            schemas.setdefault(record.id, record)
        elif isinstance(record, Channel):
            channels.setdefault(record.id, record)
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                raise BagError(f"{path}: message of channel {record.channel_id} before its channel record")
            if wanted_set is not None and channel.topic not in wanted_set:
                continue
            schema = schemas.get(channel.schema_id) if channel.schema_id else None
            yield _message(channel, schema, record, decoders, "message")


def read_messages(path: str | os.PathLike[str], topic: str) -> Iterator[tuple[int, int, Any]]:
    """``(log_time_ns, publish_time_ns, decoded_msg)`` of one topic, in log-time order.

    Decoded messages are ``mcap_ros2`` objects: attribute access by field name
    (``msg.speed_m_s``, ``msg.header.stamp.sec``). Chunks are checked as they are read.

    Raises
    ------
    BagError
        If the file cannot be read, the topic is not in it, its schema is foreign (an
        mhems topic), or a chunk is corrupt (:class:`CorruptChunkError`).
    """
    messages = iter_messages(path, [topic], decode=True)
    return ((m.log_time_ns, m.publish_time_ns, m.msg) for m in messages)


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """All MCAP Metadata records: name -> {key: value}. A name repeated keeps the last.

    Raises
    ------
    BagError
        If the file cannot be read or a metadata record is corrupt.
    """
    with _reading(Path(path), "corrupt metadata") as reader:
        return {m.name: dict(m.metadata) for m in reader.iter_metadata()}


@dataclass
class BagSummary:
    """Summary of a bag (from its summary section)."""

    path: Path
    profile: str
    library: str
    message_count: int
    start_ns: int
    end_ns: int
    chunk_count: int
    compression: list[str]
    topics: dict[str, dict[str, Any]]  # topic -> type, count, qos, type_hash, encoding
    schemas: dict[str, dict[str, Any]]  # name -> encoding, size_bytes, text


def read_summary(path: str | os.PathLike[str]) -> BagSummary:
    """Header, statistics, channels and schemas of a bag.

    Only the summary section is read: chunks are not (see
    :func:`verify_bag`).

    Raises
    ------
    BagError
        If the file cannot be read or its header or summary is corrupt.
    """
    path = Path(path)
    with _reading(path, "corrupt MCAP file") as reader:
        header = reader.get_header()
        summary = _summary(reader, path)
        stats = summary.statistics
        offsets = chunk_offsets(reader)
    if stats is None:
        counts: dict[int, int] = {}
        start, end = None, 0
        for m in iter_messages(path, decode=False):
            ch = next((c.id for c in summary.channels.values() if c.topic == m.topic), -1)
            counts[ch] = counts.get(ch, 0) + 1
            start = m.log_time_ns if start is None else min(start, m.log_time_ns)
            end = max(end, m.log_time_ns)
        n, start = sum(counts.values()), start or 0
    else:
        counts = dict(stats.channel_message_counts)
        n, start, end = stats.message_count, stats.message_start_time, stats.message_end_time
    topics = {}
    for ch in sorted(summary.channels.values(), key=lambda c: c.topic):
        schema = summary.schemas.get(ch.schema_id)
        topics[ch.topic] = {
            "type": schema.name if schema else "",
            "message_encoding": ch.message_encoding,
            "count": counts.get(ch.id, 0),
            "offered_qos_profiles": ch.metadata.get("offered_qos_profiles", ""),
            "topic_type_hash": ch.metadata.get("topic_type_hash", ""),
        }
    schemas = {
        s.name: {"encoding": s.encoding, "size_bytes": len(s.data), "text": s.data.decode("utf-8", "replace")}
        for s in sorted(summary.schemas.values(), key=lambda s: s.name)
    }
    chunk_indexes = summary.chunk_indexes
    return BagSummary(
        path=path,
        profile=header.profile,
        library=header.library,
        message_count=n,
        start_ns=start,
        end_ns=end,
        chunk_count=len(offsets or ()),
        compression=sorted({c.compression or "none" for c in chunk_indexes}),
        topics=topics,
        schemas=schemas,
    )
