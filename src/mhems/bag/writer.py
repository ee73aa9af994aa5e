"""MCAP writer for ROS 2 data, laid out the way rosbag2 (``rosbag2_storage_mcap``) does.

* Header profile ``ros2``; one Schema per type (encoding ``ros2msg``, see
  :mod:`mhems.bag.schema`); one Channel per topic (message encoding ``cdr``, metadata
  ``offered_qos_profiles`` (YAML, bag-metadata v9 style) and ``topic_type_hash``).
* Messages are stored as the raw CDR bytes given (never re-encoded).
* Chunked and compressed (``lz4`` by default: the ``mcap`` package here has lz4 but not
  ``zstandard``); message indexes, chunk indexes, statistics and summary offsets on
  close.
* Crash safety: the file is written without a user-space buffer, so each finished chunk
  is in the operating system's hands the moment it is written; a process killed with
  SIGKILL loses at most the chunk in progress, i.e. at most ``chunk_size_bytes``
  (uncompressed) plus one message, or ``flush_period_s`` worth if :meth:`flush` is called
  on a timer. :func:`mhems.bag.reader.recover` reads such a file back.
* MCAP Metadata records: the run configuration (``mhems_run``, written at open, so it
  survives a crash) and ``rosbag2`` (``serialized_metadata``: the bag-metadata YAML,
  version 9, written at close) which rosbag2 Jazzy needs to parse string QoS enums.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml
from mcap.writer import CompressionType, Writer

from mhems.atomic import AtomicPath
from mhems.bag.errors import BagError, BagWriteError
from mhems.bag.schema import SCHEMA_ENCODING, normalize_type, schema_text
from mhems.names import RUN_TOPICS

__all__ = [
    "DEFAULT_CHUNK_SIZE_BYTES",
    "DEFAULT_TOPICS",
    "INFINITE_DURATION",
    "MESSAGE_ENCODING",
    "PROFILE",
    "RUN_METADATA_NAME",
    "BagWriter",
    "available_compressions",
    "default_compression",
    "qos_profile_dict",
    "rosbag2_metadata_yaml",
]

PROFILE = "ros2"
MESSAGE_ENCODING = "cdr"
RUN_METADATA_NAME = "mhems_run"
# what the recorder records by default: all mhems topics and the sim clock
DEFAULT_TOPICS = tuple(RUN_TOPICS)
RECORDER_METADATA_NAME = "mhems_recorder"
DEFAULT_CHUNK_SIZE_BYTES = 64 * 1024
ROS_DISTRO = "jazzy"
BAG_METADATA_VERSION = 9
# rmw's "infinite" duration as rosbag2 writes it
INFINITE_DURATION = {"sec": 9223372036, "nsec": 854775807}
_INFINITE_NS = 2**63 - 1

_COMPRESSIONS = {
    "lz4": CompressionType.LZ4,
    "zstd": CompressionType.ZSTD,
    "none": CompressionType.NONE,
}


def available_compressions() -> list[str]:
    """Chunk compressions usable here (``mcap`` needs ``lz4`` / ``zstandard`` for them)."""
    names = ["none"]
    try:
        import lz4.frame  # noqa: F401

        names.append("lz4")
    except ImportError:
        pass
    try:
        import zstandard  # noqa: F401

        names.append("zstd")
    except ImportError:
        pass
    return names


def default_compression() -> str:
    """``zstd`` if available, else ``lz4``, else ``none``."""
    available = available_compressions()
    for name in ("zstd", "lz4"):
        if name in available:
            return name
    return "none"


def _duration_dict(ns: int) -> dict[str, int]:
    if ns >= _INFINITE_NS or ns < 0:
        return dict(INFINITE_DURATION)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def qos_profile_dict(
    *,
    history: str = "keep_last",
    depth: int = 10,
    reliability: str = "reliable",
    durability: str = "volatile",
    deadline_ns: int = _INFINITE_NS,
    lifespan_ns: int = _INFINITE_NS,
    liveliness: str = "automatic",
    liveliness_lease_duration_ns: int = _INFINITE_NS,
    avoid_ros_namespace_conventions: bool = False,
) -> dict[str, Any]:
    """One offered QoS profile in rosbag2 bag-metadata v9 form (string enums).

    Durations are in ns; ``2**63 - 1`` (or negative) means infinite and is written as
    ``{sec: 9223372036, nsec: 854775807}``; 0 is written as ``{sec: 0, nsec: 0}``.
    """
    return {
        "history": history,
        "depth": int(depth),
        "reliability": reliability,
        "durability": durability,
        "deadline": _duration_dict(deadline_ns),
        "lifespan": _duration_dict(lifespan_ns),
        "liveliness": liveliness,
        "liveliness_lease_duration": _duration_dict(liveliness_lease_duration_ns),
        "avoid_ros_namespace_conventions": bool(avoid_ros_namespace_conventions),
    }


def _dump_yaml(data: Any) -> str:
    return yaml.safe_dump(data, default_flow_style=False, sort_keys=False).strip()


def rosbag2_metadata_yaml(
    *,
    file_name: str,
    topics: Sequence[Mapping[str, Any]],
    start_ns: int,
    end_ns: int,
    compression: str,
) -> str:
    """Bag-metadata YAML (version 9) for the ``rosbag2`` Metadata record.

    ``topics`` items: ``name``, ``type``, ``qos`` (list of :func:`qos_profile_dict`),
    ``type_hash`` and ``count``. The text is the content of ``rosbag2_bagfile_information``
    (as rosbag2's MCAP plugin stores it; a ``metadata.yaml`` would nest it under that key).
    """
    count = sum(int(t["count"]) for t in topics)
    duration = max(0, end_ns - start_ns) if count else 0
    start = start_ns if count else 0
    info = {
        "version": BAG_METADATA_VERSION,
        "storage_identifier": "mcap",
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": count,
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": t["name"],
                    "type": t["type"],
                    "serialization_format": MESSAGE_ENCODING,
                    "offered_qos_profiles": list(t.get("qos") or []),
                    "type_description_hash": t.get("type_hash") or "",
                },
                "message_count": int(t["count"]),
            }
            for t in topics
        ],
        # rosbag2 means file/message compression here; chunk compression is the
        # storage's own business and is reported as none
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [file_name],
        "files": [
            {
                "path": file_name,
                "starting_time": {"nanoseconds_since_epoch": start},
                "duration": {"nanoseconds": duration},
                "message_count": count,
            }
        ],
        "custom_data": {"mcap_chunk_compression": compression},
        "ros_distro": ROS_DISTRO,
    }
    return _dump_yaml(info)


class _UnbufferedFile:
    """Minimal write-only file for :class:`mcap.writer.Writer`: every ``write`` goes
    straight to the OS (no user-space buffer lost on SIGKILL)."""

    def __init__(self, path: Path, fsync: bool) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0
        self._fsync = fsync
        self.bytes_written = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        total = len(view)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        self._pos += total
        self.bytes_written += total
        return total

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        if self._fsync:
            os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class _Topic:
    __slots__ = ("name", "type", "qos", "type_hash", "channel_id", "count")

    def __init__(self, name: str, type_: str, qos: list[dict], type_hash: str, channel_id: int):
        self.name = name
        self.type = type_
        self.qos = qos
        self.type_hash = type_hash
        self.channel_id = channel_id
        self.count = 0


class BagWriter:
    """Write raw CDR messages of ROS 2 topics to an MCAP file.

    Parameters
    ----------
    path
        Output ``.mcap`` file (created or truncated; its directory must exist).
    chunk_size_bytes
        Uncompressed size at which a chunk is closed and written. The most a crash
        (SIGKILL, power is another matter) can lose is the chunk in progress.
    compression
        ``"lz4"``, ``"zstd"`` or ``"none"``; None picks :func:`default_compression`.
    run_config
        Run configuration (str -> str), stored at once as the ``mhems_run`` Metadata record.
    fsync
        ``os.fsync`` after each chunk too (survives power loss; slower).
    atomic
        Write to a temporary file beside ``path`` and rename it to ``path`` in
        :meth:`close` (on an exception inside ``with``, or :meth:`abort`, it is removed and
        ``path`` keeps its old content). For derived files (``bag recover``); not for the
        recorder, whose partial file must survive a crash at ``path``.

    Raises
    ------
    BagError
        On an unknown or unavailable compression or a bad chunk size.
    BagWriteError
        If the file cannot be created.

    Examples
    --------
    >>> with BagWriter("run.mcap") as bag:                      # doctest: +SKIP
    ...     ch = bag.add_topic("/mhems/state", "mhems_interfaces/msg/PlantState")
    ...     bag.write(ch, cdr_bytes, log_time_ns=t, publish_time_ns=t)
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        chunk_size_bytes: int = DEFAULT_CHUNK_SIZE_BYTES,
        compression: str | None = None,
        run_config: Mapping[str, str] | None = None,
        fsync: bool = False,
        atomic: bool = False,
    ) -> None:
        self.path = Path(path)
        self._atomic: AtomicPath | None = None
        if compression is None:
            compression = default_compression()
        if compression not in _COMPRESSIONS:
            raise BagError(
                f"{self.path}: unknown compression {compression!r} (one of "
                f"{', '.join(sorted(_COMPRESSIONS))})"
            )
        if compression not in available_compressions():
            raise BagError(
                f"{self.path}: compression {compression!r} is not available here (needs the "
                f"{'zstandard' if compression == 'zstd' else compression} package); available: "
                f"{', '.join(available_compressions())}"
            )
        if int(chunk_size_bytes) <= 0:
            raise BagError(f"{self.path}: chunk_size_bytes must be > 0, got {chunk_size_bytes}")
        self.compression = compression
        self.chunk_size_bytes = int(chunk_size_bytes)
        try:
            if atomic:
                self._atomic = AtomicPath(self.path, fsync=True)
            self._file = _UnbufferedFile(self._atomic.tmp if self._atomic else self.path, fsync)
        except OSError as exc:
            if self._atomic is not None:
                self._atomic.discard()
            raise BagWriteError(f"cannot create bag file {self.path}: {exc.strerror}") from None
        self._writer = Writer(
            self._file,
            chunk_size=self.chunk_size_bytes,
            compression=_COMPRESSIONS[compression],
            # the data-section CRC also covers what is outside chunks (the metadata)
            enable_data_crcs=True,
        )
        self._schemas: dict[str, int] = {}
        self._topics: dict[str, _Topic] = {}
        self._by_channel: dict[int, _Topic] = {}
        self._start_ns: int | None = None
        self._end_ns = 0
        self.message_count = 0
        self.closed = False
        try:
            self._writer.start(profile=PROFILE, library=f"mhems.bag ({self._writer_library()})")
            if run_config:
                self.add_metadata(RUN_METADATA_NAME, run_config)
        except OSError as exc:
            self._file.close()
            if self._atomic is not None:
                self._atomic.discard()
            raise BagWriteError(f"cannot write bag file {self.path}: {exc.strerror}") from None

    @staticmethod
    def _writer_library() -> str:
        from mcap.writer import LIBRARY_IDENTIFIER

        return LIBRARY_IDENTIFIER

    # --- set-up --------------------------------------------------------------------
    def add_topic(
        self,
        topic: str,
        type_name: str,
        *,
        schema: str | bytes | None = None,
        qos_profiles: Sequence[Mapping[str, Any]] | None = None,
        type_hash: str = "",
    ) -> int:
        """Register a topic (channel) and, once per type, its schema; returns the channel id.

        Parameters
        ----------
        topic
            Topic name, e.g. ``/mhems/state``.
        type_name
            ROS 2 type, ``pkg/msg/Type`` (also accepted: ``pkg/Type``).
        schema
            ``ros2msg`` schema text (or its bytes, stored as given); None builds it with
            :func:`mhems.bag.schema.schema_text`.
        qos_profiles
            Offered QoS profiles of the publishers (:func:`qos_profile_dict` items).
        type_hash
            ``RIHS01_...`` type description hash, if known.

        Raises
        ------
        BagError
            If the topic is already registered with another type.
        SchemaNotFoundError
            If ``schema`` is None and no definition is found.
        """
        if topic in self._topics:
            known = self._topics[topic]
            if known.type != _ros2_name(type_name):
                raise BagError(
                    f"{self.path}: topic {topic} already recorded as {known.type}, "
                    f"not {type_name}"
                )
            return known.channel_id
        full_type = _ros2_name(type_name)
        schema_id = self._schemas.get(full_type)
        if schema_id is None:
            text = schema if schema is not None else schema_text(full_type)
            schema_id = self._writer.register_schema(
                name=full_type, encoding=SCHEMA_ENCODING,
                data=text if isinstance(text, bytes) else text.encode("utf-8"),
            )
            self._schemas[full_type] = schema_id
        qos = [dict(q) for q in (qos_profiles or [])]
        metadata = {"offered_qos_profiles": _dump_yaml(qos) if qos else ""}
        if type_hash:
            metadata["topic_type_hash"] = type_hash
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding=MESSAGE_ENCODING, schema_id=schema_id, metadata=metadata
        )
        entry = _Topic(topic, full_type, qos, type_hash, channel_id)
        self._topics[topic] = entry
        self._by_channel[channel_id] = entry
        return channel_id

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write an MCAP Metadata record now (str -> str; other values are str()-ed)."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def channel_for(self, topic: str) -> int | None:
        """Channel id of a registered topic, or None."""
        entry = self._topics.get(topic)
        return entry.channel_id if entry else None

    # --- hot path ------------------------------------------------------------------
    def write(self, channel_id: int, data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        """Append one message (raw CDR bytes incl. the 4-byte encapsulation header).

        Raises
        ------
        BagWriteError
            If the disk is full or the file cannot be written.
        """
        entry = self._by_channel[channel_id]
        try:
            self._writer.add_message(
                channel_id=channel_id,
                log_time=log_time_ns,
                data=data,
                publish_time=publish_time_ns,
                sequence=entry.count,
            )
        except OSError as exc:
            raise BagWriteError(f"cannot write bag file {self.path}: {exc.strerror}") from None
        entry.count += 1
        self.message_count += 1
        if self._start_ns is None or log_time_ns < self._start_ns:
            self._start_ns = log_time_ns
        if log_time_ns > self._end_ns:
            self._end_ns = log_time_ns

    def flush(self) -> None:
        """Close the chunk in progress and hand it to the OS (bounds crash loss in time)."""
        try:
            self._writer.flush()
        except OSError as exc:
            raise BagWriteError(f"cannot write bag file {self.path}: {exc.strerror}") from None

    # --- close ---------------------------------------------------------------------
    @property
    def bytes_written(self) -> int:
        """Bytes written to the file so far (the chunk in progress is not counted)."""
        return self._file.bytes_written

    def topic_counts(self) -> dict[str, int]:
        """Messages written per topic."""
        return {name: t.count for name, t in self._topics.items()}

    def close(self) -> None:
        """Write the last chunk, the ``rosbag2`` metadata record, indexes and summary (and,
        with ``atomic``, rename the file into place)."""
        if self.closed:
            return
        self.closed = True
        done = False
        try:
            self._writer.add_metadata(
                "rosbag2",
                {
                    "serialized_metadata": rosbag2_metadata_yaml(
                        file_name=self.path.name,
                        topics=[
                            {
                                "name": t.name,
                                "type": t.type,
                                "qos": t.qos,
                                "type_hash": t.type_hash,
                                "count": t.count,
                            }
                            for t in self._topics.values()
                        ],
                        start_ns=self._start_ns or 0,
                        end_ns=self._end_ns,
                        compression=self.compression,
                    ),
                    "ros_distro": ROS_DISTRO,
                },
            )
            self._writer.finish()
            self._file.flush()
            self._file.close()
            if self._atomic is not None:
                self._atomic.commit()
            done = True
        except OSError as exc:
            raise BagWriteError(f"cannot finish bag file {self.path}: {exc.strerror}") from None
        finally:
            self._file.close()
            if not done and self._atomic is not None:
                self._atomic.discard()

    def abort(self) -> None:
        """Stop without finishing: with ``atomic``, remove the temporary file (``path`` is
        left as it was); otherwise close the file as it is (readable by ``recover``)."""
        if self.closed:
            return
        self.closed = True
        self._file.close()
        if self._atomic is not None:
            self._atomic.discard()

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is not None and self._atomic is not None:
            self.abort()
        else:
            self.close()


def _ros2_name(type_name: str) -> str:
    package, name = normalize_type(type_name).split("/")
    return f"{package}/msg/{name}"


def now_ns() -> int:
    """Wall-clock time in ns (the time base of ``log_time``)."""
    return time.time_ns()
