"""rosbag2-style ``ros2msg`` schema text for a message type, built from ``.msg`` files.

The text is what rosbag2 (``rosbag2_storage_mcap``) stores in an MCAP Schema record: the
type's own ``.msg`` text, then for each transitive dependency, de-duplicated and sorted by
name, ``"\\n" + "=" * 80 + "\\nMSG: pkg/Type\\n" + text``. Relative type names (a field
type without a package) are written as ``pkg/Name``.

Definitions are looked up, in this order:

1. ``<prefix>/share/<pkg>/msg/<Type>.msg`` for ``sys.prefix`` (the venv ``make setup``
   installs ROS 2 and our interface package into) and each ``AMENT_PREFIX_PATH`` entry;
2. the source tree of this repository, ``ros2_ws/src/<pkg>/msg/<Type>.msg``;
3. a copy of the few standard definitions we depend on (``std_msgs/Header``,
   ``builtin_interfaces/Time|Duration``, ``rosgraph_msgs/Clock``) so that bag tools work
   without ROS installed.
"""

from __future__ import annotations

import functools
import os
import re
import sys
from collections.abc import Iterator
from pathlib import Path

from mhems.bag.errors import SchemaNotFoundError
from mhems.names import RUN_TOPICS
from mhems.paths import ROS_PACKAGES_DIR

__all__ = [
    "KNOWN_TOPIC_TYPES",
    "PRIMITIVE_TYPES",
    "SCHEMA_ENCODING",
    "SEPARATOR",
    "expected_fields",
    "field_names",
    "find_msg_file",
    "msg_dependencies",
    "normalize_type",
    "schema_text",
    "search_dirs",
]

SCHEMA_ENCODING = "ros2msg"
SEPARATOR = "=" * 80

#: The type every mhems topic carries. A bag whose schema on one of these topics is
#: another type (or lacks fields of ours) is refused when its messages are decoded,
#: instead of failing later with an AttributeError in a consumer.
KNOWN_TOPIC_TYPES: dict[str, str] = dict(RUN_TOPICS)

PRIMITIVE_TYPES = frozenset(
    {
        "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
        "int32", "uint32", "int64", "uint64", "string", "wstring",
    }
)


def _sec_nanosec(what: str) -> str:
    """The fields and comments that ``builtin_interfaces/Time`` and ``Duration`` share, for
    ``what`` = "time" or "duration" (the only word of them that differs)."""
    return (
        "# The seconds component, valid over all int32 values.\n"
        "int32 sec\n"
        "\n"
        "# The nanoseconds component, valid in the range [0, 1e9), to be added to the "
        "seconds component. \n"
        "# e.g.\n"
        f"# The {what} -1.7 seconds is represented as {{sec: -2, nanosec: 3e8}}\n"
        f"# The {what} 1.7 seconds is represented as {{sec: 1, nanosec: 7e8}}\n"
        "uint32 nanosec\n"
    )


# Verbatim copies of the ROS 2 Jazzy definitions (only used when no installed or source
# copy is found; the comments do not affect decoding).
_BUILTIN_DEFINITIONS: dict[str, str] = {
    "std_msgs/Header": (
        "# Standard metadata for higher-level stamped data types.\n"
        "# This is generally used to communicate timestamped data\n"
        "# in a particular coordinate frame.\n"
        "\n"
        "# Two-integer timestamp that is expressed as seconds and nanoseconds.\n"
        "builtin_interfaces/Time stamp\n"
        "\n"
        "# Transform frame with which this data is associated.\n"
        "string frame_id\n"
    ),
    "builtin_interfaces/Time": (
        "# This message communicates ROS Time defined here:\n"
        "# https://design.ros2.org/articles/clock_and_time.html\n"
        "\n" + _sec_nanosec("time")
    ),
    "builtin_interfaces/Duration": (
        "# Duration defines a period between two time points.\n"
        "# Messages of this datatype are of ROS Time following this design:\n"
        "# https://design.ros2.org/articles/clock_and_time.html\n"
        "\n" + _sec_nanosec("duration")
    ),
    "rosgraph_msgs/Clock": (
        "# This message communicates the current time.\n"
        "#\n"
        "# For more information, see https://design.ros2.org/articles/clock_and_time.html.\n"
        "builtin_interfaces/Time clock\n"
    ),
}

# field line: TYPE NAME ...; TYPE may carry an array suffix ([], [N], [<=N]) or a string
# bound (string<=N)
_FIELD_RE = re.compile(r"^(\s*)([A-Za-z][A-Za-z0-9_/]*)((?:<=\d+)?(?:\[[^\]]*\])?)(\s+\S.*)$")


def normalize_type(type_name: str) -> str:
    """``pkg/msg/Type`` or ``pkg/Type`` -> ``pkg/Type``.

    Raises
    ------
    SchemaNotFoundError
        If the name is not of one of these forms.
    """
    parts = type_name.strip().split("/")
    if len(parts) == 3 and parts[1] == "msg":
        parts = [parts[0], parts[2]]
    if len(parts) != 2 or not all(parts):
        raise SchemaNotFoundError(
            f"message type {type_name!r}: expected 'pkg/msg/Type' or 'pkg/Type'"
        )
    return "/".join(parts)


def search_dirs(package: str) -> list[Path]:
    """Directories that may hold ``<Type>.msg`` of ``package``, in lookup order."""
    prefixes = [Path(sys.prefix)]
    for entry in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if entry and Path(entry) not in prefixes:
            prefixes.append(Path(entry))
    dirs = [prefix / "share" / package / "msg" for prefix in prefixes]
    dirs.append(ROS_PACKAGES_DIR / package / "msg")
    return dirs


def find_msg_file(type_name: str) -> Path | None:
    """The ``.msg`` file of ``type_name`` (first found in :func:`search_dirs`), or None."""
    package, name = normalize_type(type_name).split("/")
    for directory in search_dirs(package):
        candidate = directory / f"{name}.msg"
        if candidate.is_file():
            return candidate
    return None


@functools.lru_cache(maxsize=None)
def _definition(type_name: str) -> str:
    """The ``.msg`` text of ``pkg/Type`` with relative field types made absolute."""
    path = find_msg_file(type_name)
    if path is not None:
        text = path.read_text(encoding="utf-8")
    elif type_name in _BUILTIN_DEFINITIONS:
        text = _BUILTIN_DEFINITIONS[type_name]
    else:
        package = type_name.split("/")[0]
        searched = ", ".join(str(d) for d in search_dirs(package))
        raise SchemaNotFoundError(
            f"no .msg definition of {type_name!r} found (searched {searched})"
        )
    package = type_name.split("/")[0]
    lines = []
    for line in text.splitlines():
        match = _FIELD_RE.match(line)
        if match and not line.lstrip().startswith("#"):
            indent, ftype, suffix, rest = match.groups()
            if ftype not in PRIMITIVE_TYPES and "/" not in ftype:
                line = f"{indent}{package}/{ftype}{suffix}{rest}"
        lines.append(line)
    return "\n".join(lines) + ("\n" if text.endswith("\n") else "")


def _field_lines(text: str) -> Iterator[re.Match[str]]:
    """The ``_FIELD_RE`` match of every field and constant line of a ``.msg`` text, its
    comment cut off (blank, comment-only and unparsable lines are left out)."""
    for line in text.splitlines():
        code = line.split("#", 1)[0].strip()
        match = _FIELD_RE.match(code) if code else None
        if match:
            yield match


def _field_types(text: str) -> list[str]:
    """Non-primitive field types (``pkg/Type``) used in a ``.msg`` text."""
    types = []
    for match in _field_lines(text):
        ftype = match.group(2)
        if ftype in PRIMITIVE_TYPES:
            continue
        if "=" in match.group(4).split()[0]:  # constant, e.g. uint8 A=1 (primitive anyway)
            continue
        types.append(normalize_type(ftype))
    return types


def msg_dependencies(type_name: str) -> list[str]:
    """Sorted transitive non-primitive dependencies (``pkg/Type``) of a message type."""
    root = normalize_type(type_name)
    seen: set[str] = set()
    stack = [root]
    while stack:
        current = stack.pop()
        for dep in _field_types(_definition(current)):
            if dep not in seen and dep != root:
                seen.add(dep)
                stack.append(dep)
    return sorted(seen)


@functools.lru_cache(maxsize=None)
def schema_text(type_name: str) -> str:
    """The ``ros2msg`` schema text of a message type, as rosbag2 writes it.

    Parameters
    ----------
    type_name
        ``pkg/msg/Type`` (the ROS 2 name, also the MCAP schema name) or ``pkg/Type``.

    Returns
    -------
    str
        The type's definition followed by each dependency's, separated by a line of 80
        ``=`` and a ``MSG: pkg/Type`` line.

    Raises
    ------
    SchemaNotFoundError
        If a definition of the type or of one of its dependencies is not found.
    """
    root = normalize_type(type_name)
    parts = [_definition(root)]
    for dep in msg_dependencies(root):
        parts.append(f"\n{SEPARATOR}\nMSG: {dep}\n{_definition(dep)}")
    return "".join(parts)


def field_names(text: str) -> list[str]:
    """Names of the top-level fields of a ``.msg`` or ``ros2msg`` schema text (the part
    before the first ``MSG:`` separator; constants left out)."""
    names = []
    for match in _field_lines(text.split(SEPARATOR, 1)[0]):
        rest = match.group(4).split()
        if not rest or "=" in rest[0] or (len(rest) > 1 and rest[1].startswith("=")):
            continue  # a constant: NAME=VALUE or NAME = VALUE
        names.append(rest[0])
    return names


@functools.lru_cache(maxsize=None)
def expected_fields(type_name: str) -> tuple[str, ...] | None:
    """Top-level field names of our definition of ``type_name``; None if none is found."""
    try:
        return tuple(field_names(_definition(normalize_type(type_name))))
    except SchemaNotFoundError:
        return None
