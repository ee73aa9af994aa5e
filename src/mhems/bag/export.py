"""Export one topic of a bag to CSV: one column per scalar field (nested fields as dotted
names, e.g. ``header.stamp.sec``), plus ``log_time_s`` and ``publish_time_s`` (Unix s).

A route preview (``RoutePreview``, ``/mhems/preview``) also gets its predicted speeds, one
column per look-ahead step: ``speed_m_s_1`` .. ``speed_m_s_H`` (the speed at t_{k+1} ..
t_{k+H} [m/s]), one row per step."""

from __future__ import annotations

import csv
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mhems.atomic import atomic_open
from mhems.bag.errors import BagError
from mhems.bag.reader import iter_messages

__all__ = ["ARRAY_COLUMNS", "export_csv", "flatten"]

_SCALARS = (bool, int, float, str)

#: type -> the array fields written as one column each (``name_1 .. name_N``)
ARRAY_COLUMNS: dict[str, tuple[str, ...]] = {"mhems_interfaces/msg/RoutePreview": ("speed_m_s",)}


def flatten(msg: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """``(dotted_name, value)`` of every scalar field of a decoded message, in order.

    Array and sequence fields are not scalar and are left out.
    """
    for name in getattr(msg, "__slots__", ()):
        value = getattr(msg, name)
        key = f"{prefix}{name}"
        if isinstance(value, _SCALARS):
            yield key, value
        elif isinstance(value, (list, tuple, bytes, bytearray)) or hasattr(value, "shape"):
            continue
        else:
            yield from flatten(value, key + ".")


def export_csv(path: str | os.PathLike[str], topic: str, out: str | os.PathLike[str]) -> int:
    """Write ``topic`` of the bag at ``path`` to the CSV file ``out``; returns the row count.

    Booleans are written as 0/1, floats with ``repr`` precision (round-trip exact). The
    file appears only when every message was read: on an error ``out`` is left as it was.

    Raises
    ------
    BagError
        If the bag cannot be read (a corrupt chunk: :class:`~mhems.bag.verify.CorruptChunkError`),
        the topic is not in it or ``out`` cannot be written.
    """
    out = Path(out)
    messages = iter_messages(path, [topic])
    rows = 0
    try:
        # to a temporary file renamed at the end: a bad message half-way leaves an
        # existing ``out`` as it was
        with atomic_open(out, "w", newline="", encoding="utf-8") as f:
            writer = csv.writer(f)
            header: list[str] | None = None
            widths: dict[str, int] = {}
            for m in messages:
                fields = list(flatten(m.msg))
                for name in ARRAY_COLUMNS.get(m.type_name, ()):
                    values = list(getattr(m.msg, name, ()))
                    width = widths.setdefault(name, len(values))
                    if len(values) != width:  # one column per look-ahead: the rows must agree
                        raise BagError(f"{path}: {topic}: message {rows + 1} has {len(values)} {name} values, "
                                       f"the first had {width}")
                    fields += [(f"{name}_{i + 1}", float(v)) for i, v in enumerate(values)]
                if header is None:
                    header = ["log_time_s", "publish_time_s", *(k for k, _ in fields)]
                    writer.writerow(header)
                writer.writerow(
                    [
                        f"{m.log_time_ns / 1e9:.9f}",
                        f"{m.publish_time_ns / 1e9:.9f}",
                        *(int(v) if isinstance(v, bool) else v for _, v in fields),
                    ]
                )
                rows += 1
            if header is None:
                writer.writerow(["log_time_s", "publish_time_s"])
    except OSError as exc:
        raise BagError(f"{out}: cannot write CSV: {exc.strerror or exc}") from None
    return rows
