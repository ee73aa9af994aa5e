"""Summary of a bag: duration, per-topic counts and rates, schemas, metadata, policy swaps."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from mhems.bag.reader import iter_messages, read_metadata, read_summary
from mhems.bag.check import verify_bag
from mhems.names import TOPIC_POLICY_EVENTS

__all__ = ["POLICY_EVENTS_TOPIC", "bag_info", "format_info"]

POLICY_EVENTS_TOPIC = TOPIC_POLICY_EVENTS


def bag_info(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Information about a bag, as JSON-able data.

    Returns
    -------
    dict
        ``path``, ``size_bytes``, ``profile``, ``library``, ``message_count``,
        ``start_time_ns``, ``end_time_ns``, ``duration_s``, ``chunk_count``,
        ``compression``, ``topics`` (list of ``topic``, ``type``, ``count``, ``rate_hz``,
        ``offered_qos_profiles``, ``topic_type_hash``), ``schemas`` (list of ``name``,
        ``encoding``, ``size_bytes``), ``metadata`` (name -> {key: value}; the long
        ``rosbag2`` YAML is left out) and ``policy_swaps`` (one per PolicyEvent:
        ``log_time_s`` since the bag start, ``step``, ``path``, ``policy_sha256``,
        ``accepted``, ``reason``) and ``verified`` (chunks checked: every one is read,
        decompressed and CRC-checked).

    Raises
    ------
    BagError
        If the file cannot be read; :class:`~mhems.bag.verify.CorruptChunkError` for a bad
        chunk.
    """
    path = Path(path)
    summary = read_summary(path)
    verified = verify_bag(path)
    duration_s = max(0, summary.end_ns - summary.start_ns) / 1e9 if summary.message_count else 0.0
    topics = []
    for name, t in summary.topics.items():
        rate = (t["count"] - 1) / duration_s if duration_s > 0 and t["count"] > 1 else 0.0
        topics.append(
            {
                "topic": name,
                "type": t["type"],
                "count": t["count"],
                "rate_hz": rate,
                "offered_qos_profiles": t["offered_qos_profiles"],
                "topic_type_hash": t["topic_type_hash"],
            }
        )
    metadata = {
        name: ({k: v for k, v in rec.items() if k != "serialized_metadata"} if name == "rosbag2" else rec)
        for name, rec in read_metadata(path).items()
    }
    swaps = []
    if POLICY_EVENTS_TOPIC in summary.topics and summary.topics[POLICY_EVENTS_TOPIC]["count"]:
        for m in iter_messages(path, [POLICY_EVENTS_TOPIC]):
            ev = m.msg
            swaps.append(
                {
                    "log_time_s": (m.log_time_ns - summary.start_ns) / 1e9,
                    "step": int(ev.step),
                    "path": ev.path,
                    "policy_sha256": ev.policy_sha256,
                    "accepted": bool(ev.accepted),
                    "reason": ev.reason,
                }
            )
    return {
        "path": str(path),
        "size_bytes": path.stat().st_size,
        "profile": summary.profile,
        "library": summary.library,
        "message_count": summary.message_count,
        "start_time_ns": summary.start_ns,
        "end_time_ns": summary.end_ns,
        "duration_s": duration_s,
        "chunk_count": summary.chunk_count,
        "compression": summary.compression,
        "topics": topics,
        "schemas": [
            {"name": name, "encoding": s["encoding"], "size_bytes": s["size_bytes"]}
            for name, s in summary.schemas.items()
        ],
        "metadata": metadata,
        "policy_swaps": swaps,
        "verified": {"chunks": verified.chunks, "messages": verified.messages, "crc_ok": verified.ok},
    }


def format_info(info: dict[str, Any]) -> str:
    """Human-readable text of :func:`bag_info`'s result."""
    lines = [
        f"file:        {info['path']} ({info['size_bytes'] / 1024:.1f} KiB)",
        f"profile:     {info['profile']}  (library: {info['library']})",
        f"duration:    {info['duration_s']:.3f} s",
        f"messages:    {info['message_count']} in {info['chunk_count']} chunks "
        f"({', '.join(info['compression']) or 'none'})",
        f"verified:    {info['verified']['chunks']} chunks read, sizes and CRCs ok",
        "topics:",
    ]
    width = max((len(t["topic"]) for t in info["topics"]), default=0)
    for t in info["topics"]:
        lines.append(
            f"  {t['topic']:<{width}}  {t['count']:>8} msgs  {t['rate_hz']:8.2f} Hz  {t['type']}"
        )
    lines.append("schemas:")
    for s in info["schemas"]:
        lines.append(f"  {s['name']} ({s['encoding']}, {s['size_bytes']} bytes)")
    lines.append("metadata:")
    for name, rec in info["metadata"].items():
        lines.append(f"  {name}:")
        for key, value in rec.items():
            text = value if len(value) <= 100 else value[:97] + "..."
            lines.append(f"    {key}: {text}")
    if info["policy_swaps"]:
        lines.append("policy swaps:")
        for s in info["policy_swaps"]:
            verdict = "accepted" if s["accepted"] else f"refused ({s['reason']})"
            lines.append(f"  t={s['log_time_s']:.3f} s step {s['step']}: {s['path']} {verdict}")
    else:
        lines.append("policy swaps: none")
    return "\n".join(lines)
