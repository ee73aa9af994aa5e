"""Read MCAP bags: decoded messages (``mcap`` + ``mcap_ros2``), metadata, summary, and
:func:`recover` for files truncated by a crash.

Times are ns since the Unix epoch: ``log_time`` = when the recorder received the message,
``publish_time`` = when the publisher sent it (the DDS source timestamp).
"""

from __future__ import annotations

import contextlib
import io
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import yaml

from mcap.exceptions import EndOfFile, McapError
from mcap.reader import SeekingReader, make_reader
from mcap.records import Channel, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.summary import Summary
from mcap_ros2.decoder import DecoderFactory

from mhems.bag.errors import BagError

__all__ = [
    "BagMessage",
    "RecoveryReport",
    "iter_messages",
    "open_bag",
    "read_messages",
    "read_metadata",
    "read_summary",
    "recover",
    "scan",
    "topics_and_types",
]

MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_CHUNK, _OP_DATA_END = 0x01, 0x02, 0x06, 0x0F
# errors the mcap readers raise on corrupt input (besides McapError)
_CORRUPT = (McapError, struct.error, EOFError, ValueError, KeyError, IndexError, UnicodeDecodeError)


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
    if path.stat().st_size < 2 * len(MAGIC):
        raise BagError(f"{path}: not an MCAP file (too short: {path.stat().st_size} bytes)")


@contextlib.contextmanager
def open_bag(path: str | os.PathLike[str], *, decode: bool = True) -> Iterator[SeekingReader]:
    """Open an MCAP file with the ``mcap`` seeking reader (with the ROS 2 decoder).

    The summary is read at once so that a truncated file fails here, with a hint.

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
        try:
            reader = make_reader(stream, decoder_factories=[DecoderFactory()] if decode else ())
        except _CORRUPT as exc:
            raise BagError(f"{path}: not an MCAP file ({exc})") from None
        assert isinstance(reader, SeekingReader)
        try:
            reader.get_summary()
        except _CORRUPT:
            raise BagError(
                f"{path}: truncated or corrupt MCAP file (no valid footer/summary; was the "
                f"recorder killed?). Run `mhems bag recover {path}` to salvage the complete chunks"
            ) from None
        yield reader


def _summary(reader: SeekingReader, path: Path) -> Summary:
    summary = reader.get_summary()
    if summary is None:
        # a valid file written without a summary: build the parts we use by scanning
        summary = Summary()
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema is not None:
                summary.schemas[schema.id] = schema
            summary.channels[channel.id] = channel
        del message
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
    iterator is first advanced.

    Raises
    ------
    BagError
        If the file cannot be read or a topic is not in the bag.
    """
    path = Path(path)
    available = topics_and_types(path)
    wanted = _check_topics(path, topics, available)
    return _iter_messages(path, wanted, decode)


def _iter_messages(path: Path, wanted: list[str] | None, decode: bool) -> Iterator[BagMessage]:
    with open_bag(path, decode=decode) as reader:
        try:
            if decode:
                for schema, channel, message, decoded in reader.iter_decoded_messages(topics=wanted):
                    yield BagMessage(
                        channel.topic, schema.name if schema else "", message.log_time,
                        message.publish_time, message.data, decoded,
                    )
            else:
                for schema, channel, message in reader.iter_messages(topics=wanted):
                    yield BagMessage(
                        channel.topic, schema.name if schema else "", message.log_time,
                        message.publish_time, message.data, None,
                    )
        except _CORRUPT as exc:
            raise BagError(f"{path}: corrupt message data ({exc})") from None


def read_messages(path: str | os.PathLike[str], topic: str) -> Iterator[tuple[int, int, Any]]:
    """``(log_time_ns, publish_time_ns, decoded_msg)`` of one topic, in log-time order.

    Decoded messages are ``mcap_ros2`` objects: attribute access by field name
    (``msg.speed_m_s``, ``msg.header.stamp.sec``).

    Raises
    ------
    BagError
        If the file cannot be read or the topic is not in it.
    """
    messages = iter_messages(path, [topic], decode=True)
    return ((m.log_time_ns, m.publish_time_ns, m.msg) for m in messages)


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """All MCAP Metadata records: name -> {key: value}. A name repeated keeps the last.

    Raises
    ------
    BagError
        If the file cannot be read.
    """
    path = Path(path)
    with open_bag(path, decode=False) as reader:
        try:
            return {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        except _CORRUPT as exc:
            raise BagError(f"{path}: corrupt metadata ({exc})") from None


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

    Raises
    ------
    BagError
        If the file cannot be read.
    """
    path = Path(path)
    with open_bag(path, decode=False) as reader:
        try:
            header = reader.get_header()
            summary = _summary(reader, path)
            stats = summary.statistics
            if stats is None:
                counts: dict[int, int] = {}
                times = []
                for _schema, channel, message in reader.iter_messages(log_time_order=False):
                    counts[channel.id] = counts.get(channel.id, 0) + 1
                    times.append(message.log_time)
                n, start, end = sum(counts.values()), min(times, default=0), max(times, default=0)
            else:
                counts = dict(stats.channel_message_counts)
                n, start, end = stats.message_count, stats.message_start_time, stats.message_end_time
        except _CORRUPT as exc:
            raise BagError(f"{path}: corrupt MCAP file ({exc})") from None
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
    return BagSummary(
        path=path,
        profile=header.profile,
        library=header.library,
        message_count=n,
        start_ns=start,
        end_ns=end,
        chunk_count=len(summary.chunk_indexes),
        compression=sorted({c.compression or "none" for c in summary.chunk_indexes}),
        topics=topics,
        schemas=schemas,
    )


# --- sequential scan and recovery --------------------------------------------------
@dataclass
class RecoveryReport:
    """What :func:`recover` found in (and salvaged from) a possibly truncated file."""

    path: Path
    out: Path | None
    complete: bool  # the file ended with a valid footer (nothing to recover)
    messages: int  # messages salvaged
    chunks: int  # complete chunks read
    valid_bytes: int  # bytes up to the end of the last complete record
    dropped_bytes: int  # bytes after it (the incomplete record, e.g. a half-written chunk)
    reason: str  # why the scan stopped
    topics: dict[str, int] = field(default_factory=dict)  # messages salvaged per topic
    start_ns: int = 0
    end_ns: int = 0


@dataclass
class _ScanState:
    complete: bool = False
    chunks: int = 0
    valid_bytes: int = 0
    reason: str = ""


def _records_of(blob: bytes) -> list[Any]:
    """Records of one raw record (opcode + length + body); a chunk is decompressed, its
    CRC checked and broken up into its records."""
    out = []
    try:
        for record in StreamReader(io.BytesIO(blob), skip_magic=True, validate_crcs=True).records:
            out.append(record)
    except EndOfFile:
        pass  # the end of this one record
    return out


def scan(path: str | os.PathLike[str], state: _ScanState | None = None) -> Iterator[Any]:
    """Read the records of an MCAP file one by one, stopping at the first incomplete or
    corrupt one (a crash leaves at most one, at the end). Chunks are decompressed, CRC
    checked and broken up into their records; summary-section records are not yielded.

    ``state`` (optional) is filled in with how far the scan got.

    Raises
    ------
    BagError
        If the file is missing or does not start with the MCAP magic and a Header.
    """
    path = Path(path)
    state = state if state is not None else _ScanState()
    if not path.exists():
        raise BagError(f"{path}: no such file")
    size = path.stat().st_size
    with path.open("rb") as stream:
        if stream.read(len(MAGIC)) != MAGIC:
            raise BagError(f"{path}: not an MCAP file (bad magic)")
        pos = len(MAGIC)
        state.valid_bytes = pos
        first = True
        while True:
            head = stream.read(9)
            if len(head) < 9:
                state.reason = "end of file inside a record header" if head else "end of file"
                return
            opcode, length = struct.unpack("<BQ", head)
            if first and opcode != _OP_HEADER:
                raise BagError(f"{path}: not an MCAP file (first record is not a Header)")
            first = False
            if pos + 9 + length > size:
                state.reason = (
                    f"incomplete record (opcode 0x{opcode:02x}, {length} bytes) at offset {pos}: "
                    f"file ends {size - pos - 9} bytes into it"
                )
                return
            body = stream.read(length)
            try:
                records = _records_of(head + body)
            except Exception as exc:  # noqa: BLE001 - any decode failure ends the salvage
                state.reason = f"corrupt record (opcode 0x{opcode:02x}) at offset {pos}: {exc}"
                return
            pos += 9 + length
            state.valid_bytes = pos
            if opcode == _OP_CHUNK:
                state.chunks += 1
            for record in records:
                if isinstance(record, (DataEnd, Footer)):
                    continue
                yield record
            if opcode == _OP_DATA_END:
                # the summary section follows; the footer tells us the file is whole
                tail = stream.read()
                state.complete = tail.endswith(MAGIC) and len(tail) >= 37
                state.valid_bytes = size if state.complete else pos
                state.reason = "complete file" if state.complete else "data end without footer"
                return


def recover(
    path: str | os.PathLike[str],
    out: str | os.PathLike[str] | None = None,
    *,
    compression: str | None = None,
    chunk_size_bytes: int | None = None,
) -> RecoveryReport:
    """Salvage every complete record of an MCAP file truncated by a crash (SIGKILL).

    Reads the file sequentially (:func:`scan`); what was written before the first
    incomplete record -- all finished chunks, schemas, channels, metadata -- is kept.
    With ``out``, a clean, indexed file with a summary (and a fresh ``rosbag2`` metadata
    record) is written there.

    Parameters
    ----------
    path
        The (possibly truncated) MCAP file.
    out
        Where to write the repaired file (must differ from ``path``); None only reports.
    compression, chunk_size_bytes
        For the repaired file (defaults: those of :class:`~mhems.bag.writer.BagWriter`).

    Returns
    -------
    RecoveryReport

    Raises
    ------
    BagError
        If the file is missing or not MCAP, or ``out`` is ``path``.
    """
    from mhems.bag.writer import DEFAULT_CHUNK_SIZE_BYTES, BagWriter

    path = Path(path)
    out_path = Path(out) if out is not None else None
    if out_path is not None and out_path.resolve() == path.resolve():
        raise BagError(f"{path}: recover needs another output file than its input")
    state = _ScanState()
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    writer: BagWriter | None = None
    out_channel: dict[int, int] = {}
    counts: dict[str, int] = {}
    start_ns, end_ns = None, 0
    run_metadata: list[Metadata] = []
    try:
        for record in scan(path, state):
            if isinstance(record, Header) and out_path is not None and writer is None:
                writer = BagWriter(
                    out_path,
                    compression=compression,
                    chunk_size_bytes=chunk_size_bytes or DEFAULT_CHUNK_SIZE_BYTES,
                )
            elif isinstance(record, Schema):
                schemas.setdefault(record.id, record)
            elif isinstance(record, Channel):
                channels.setdefault(record.id, record)
            elif isinstance(record, Metadata):
                if record.name != "rosbag2":
                    run_metadata.append(record)
                    if writer is not None:
                        writer.add_metadata(record.name, record.metadata)
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    continue  # its channel record was lost: cannot be interpreted
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                start_ns = record.log_time if start_ns is None else min(start_ns, record.log_time)
                end_ns = max(end_ns, record.log_time)
                schema = schemas.get(channel.schema_id)
                if writer is not None and schema is not None:
                    if record.channel_id not in out_channel:
                        qos_text = channel.metadata.get("offered_qos_profiles", "")
                        try:
                            qos = yaml.safe_load(qos_text) if qos_text else []
                        except yaml.YAMLError:
                            qos = []
                        out_channel[record.channel_id] = writer.add_topic(
                            channel.topic,
                            schema.name,
                            schema=schema.data.decode("utf-8"),
                            qos_profiles=qos if isinstance(qos, list) else [],
                            type_hash=channel.metadata.get("topic_type_hash", ""),
                        )
                    writer.write(
                        out_channel[record.channel_id], record.data, record.log_time, record.publish_time
                    )
    finally:
        if writer is not None:
            writer.close()
    size = path.stat().st_size
    return RecoveryReport(
        path=path,
        out=out_path,
        complete=state.complete,
        messages=sum(counts.values()),
        chunks=state.chunks,
        valid_bytes=state.valid_bytes,
        dropped_bytes=size - state.valid_bytes,
        reason=state.reason,
        topics=counts,
        start_ns=start_ns or 0,
        end_ns=end_ns,
    )
