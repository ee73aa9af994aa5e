"""Salvage what is good in a damaged MCAP bag: a file cut by a crash (SIGKILL, power
loss) or with corrupt chunks in the middle (a flipped bit on disk).

:func:`recover` reads the file record by record (:func:`mhems.bag.verify.scan`), keeps every
chunk that passes its checks -- before and after bad ones -- with the schemas, channels and
metadata, and writes a clean, indexed copy. It says what it dropped, never modifies its
input, and writes nothing when there is nothing to salvage.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.records import Channel, Header, Message, Metadata, Schema

from mhems.bag.errors import BagError
from mhems.bag.verify import BadRecord, ScanState, scan

__all__ = ["RecoveryReport", "recover"]


@dataclass
class RecoveryReport:
    """What :func:`recover` found in (and salvaged from) a damaged or truncated file."""

    path: Path
    out: Path | None
    complete: bool  # the file ended with a valid footer
    messages: int  # messages salvaged
    chunks: int  # good chunks read
    valid_bytes: int  # bytes up to the end of the last good record
    dropped_bytes: int  # bytes not used: the bad records plus the cut-off end
    reason: str  # why the scan stopped
    topics: dict[str, int] = field(default_factory=dict)  # messages salvaged per topic
    start_ns: int = 0
    end_ns: int = 0
    dropped: list[BadRecord] = field(default_factory=list)  # bad records skipped
    orphan_messages: int = 0  # messages dropped because their channel record was lost

    def describe_dropped(self) -> list[str]:
        """One line per dropped record, e.g. ``"chunk 7 at offset 81234 (2048 bytes): CRC mismatch"``."""
        lines = []
        for r in self.dropped:
            size = f" ({r.length} bytes)" if r.length else ""
            name = f"chunk {r.index}" if r.kind == "chunk" and r.index is not None else f"{r.kind} record"
            lines.append(f"{name} at offset {r.offset}{size}: {r.reason}")
        if self.orphan_messages:
            lines.append(f"{self.orphan_messages} messages whose channel record was lost")
        return lines


def _summary_records(path: Path) -> tuple[dict[int, Schema], dict[int, Channel]]:
    """Schemas and channels of the summary section, if it is readable (it repeats them,
    so channels whose defining chunk is bad are not lost); else empty."""
    try:
        from mhems.bag.reader import open_bag

        with open_bag(path, decode=False) as reader:
            summary = reader.get_summary()
            if summary is None:
                return {}, {}
            return dict(summary.schemas), dict(summary.channels)
    except BagError:
        return {}, {}


def _qos(text: str, where: str) -> list[Any]:
    from mhems.config.strict_yaml import YamlRuleError, load_strict

    if not text:
        return []
    try:
        value = load_strict(text, where)
    except YamlRuleError:
        return []
    return value if isinstance(value, list) and all(isinstance(q, dict) for q in value) else []


def recover(
    path: str | os.PathLike[str],
    out: str | os.PathLike[str] | None = None,
    *,
    compression: str | None = None,
    chunk_size_bytes: int | None = None,
) -> RecoveryReport:
    """Salvage every good record of a damaged or truncated MCAP file.

    Reads the file sequentially: every chunk that passes its checks is kept, also after a
    bad one; schemas, channels and metadata come along. With ``out``, a clean, indexed file
    with a summary (and a fresh ``rosbag2`` metadata record) is written there, atomically
    (a temporary file renamed at the end).

    Parameters
    ----------
    path
        The damaged MCAP file (never modified).
    out
        Where to write the repaired file (must differ from ``path``); None only reports.
    compression, chunk_size_bytes
        For the repaired file (defaults: those of :class:`~mhems.bag.writer.BagWriter`).

    Returns
    -------
    RecoveryReport
        With ``dropped``: each bad record skipped, and why.

    Raises
    ------
    BagError
        If the file is missing, a directory or not MCAP, ``out`` is ``path``, or not one
        message can be salvaged (then nothing is written).
    """
    from mhems.bag.writer import DEFAULT_CHUNK_SIZE_BYTES, BagWriter

    path = Path(path)
    out_path = Path(out) if out is not None else None
    if out_path is not None and out_path.resolve() == path.resolve():
        raise BagError(f"{path}: recover needs another output file than its input")
    if out_path is not None and out_path.is_dir():
        raise BagError(f"{out_path}: is a directory, expected the output .mcap file")
    state = ScanState()
    schemas, channels = _summary_records(path)
    writer: BagWriter | None = None
    out_channel: dict[int, int] = {}
    counts: dict[str, int] = {}
    orphans = 0
    start_ns, end_ns = None, 0
    metadata: list[Metadata] = []

    def open_writer() -> BagWriter:
        nonlocal writer
        if writer is None:
            writer = BagWriter(out_path, compression=compression, atomic=True,
                               chunk_size_bytes=chunk_size_bytes or DEFAULT_CHUNK_SIZE_BYTES)
            for m in metadata:
                writer.add_metadata(m.name, m.metadata)
        return writer

    try:
        for record in scan(path, state):
            if isinstance(record, Header):
                continue
            if isinstance(record, Schema):
                schemas.setdefault(record.id, record)
            elif isinstance(record, Channel):
                channels.setdefault(record.id, record)
            elif isinstance(record, Metadata):
                if record.name != "rosbag2":  # written afresh by the writer
                    metadata.append(record)
                    if writer is not None:
                        writer.add_metadata(record.name, record.metadata)
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                schema = schemas.get(channel.schema_id) if channel is not None else None
                if channel is None or schema is None:
                    orphans += 1  # its channel (or schema) record was lost: cannot be interpreted
                    continue
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                start_ns = record.log_time if start_ns is None else min(start_ns, record.log_time)
                end_ns = max(end_ns, record.log_time)
                if out_path is None:
                    continue
                w = open_writer()
                if record.channel_id not in out_channel:
                    out_channel[record.channel_id] = w.add_topic(
                        channel.topic,
                        schema.name,
                        schema=schema.data,
                        qos_profiles=_qos(channel.metadata.get("offered_qos_profiles", ""),
                                          f"{path}: channel {channel.topic}"),
                        type_hash=channel.metadata.get("topic_type_hash", ""),
                    )
                w.write(out_channel[record.channel_id], record.data, record.log_time, record.publish_time)
        messages = sum(counts.values())
        if messages == 0:
            dropped = "; ".join(r.describe() for r in state.dropped[:3])
            raise BagError(
                f"{path}: nothing to recover: no good chunk holds a message ({state.reason}"
                f"{'; dropped ' + dropped if dropped else ''}); nothing written"
            )
        if writer is not None:
            writer.close()  # renames the temporary file to out_path
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    size = path.stat().st_size
    bad_bytes = sum(r.length for r in state.dropped if r.offset < state.valid_bytes)  # not in the tail
    return RecoveryReport(
        path=path,
        out=out_path,
        complete=state.complete,
        messages=messages,
        chunks=state.chunks,
        valid_bytes=state.valid_bytes,
        dropped_bytes=size - state.valid_bytes + bad_bytes,
        reason=state.reason,
        topics=counts,
        start_ns=start_ns or 0,
        end_ns=end_ns,
        dropped=list(state.dropped),
        orphan_messages=orphans,
    )
