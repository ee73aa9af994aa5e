"""Command lines of the recorder and bag player nodes, for launchers (no rclpy import).

``recorder_command`` starts ``mhems_ros.nodes.recorder``, ``player_command``
``mhems_ros.nodes.bag_player``.

Builds the ``--ros-args`` correctly: rcl parses each ``-p name:=value`` as YAML, so a JSON
object must be passed as a single-quoted YAML string (a bare ``{...}`` is a YAML mapping
and rcl refuses it).
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["player_command", "recorder_command", "yaml_string"]


def yaml_string(text: str) -> str:
    """``text`` as a single-quoted YAML scalar (for ``-p name:=VALUE``)."""
    if "\n" in text:
        raise ValueError("a -p value cannot contain a newline")
    return "'" + text.replace("'", "''") + "'"


def recorder_command(
    output: str | os.PathLike[str],
    *,
    metadata: Mapping[str, Any] | None = None,
    topics: Sequence[str] | None = None,
    chunk_size_bytes: int | None = None,
    compression: str | None = None,
    flush_period_s: float | None = None,
    python: str = sys.executable,
) -> list[str]:
    """``[python, -m, mhems_ros.nodes.recorder, --ros-args, -p ..., ...]``.

    Parameters
    ----------
    output
        The ``.mcap`` file to write.
    metadata
        Run configuration (stored as the ``mhems_run`` MCAP metadata record; non-string
        values are stored as JSON).
    topics, chunk_size_bytes, compression, flush_period_s
        Recorder parameters; None keeps the node's default.

    Examples
    --------
    >>> cmd = recorder_command("bags/run.mcap", metadata={"cycle": "nedc"})
    >>> cmd[-1]
    'metadata_json:=\\'{"cycle": "nedc"}\\''
    """
    params = [f"output:={yaml_string(os.fspath(output))}"]
    if topics is not None:
        params.append("topics:=[" + ", ".join(yaml_string(t) for t in topics) + "]")
    if chunk_size_bytes is not None:
        params.append(f"chunk_size_bytes:={int(chunk_size_bytes)}")
    if compression is not None:
        params.append(f"compression:={yaml_string(compression)}")
    if flush_period_s is not None:
        params.append(f"flush_period_s:={float(flush_period_s)!r}")
    if metadata is not None:
        params.append(f"metadata_json:={yaml_string(json.dumps(dict(metadata)))}")
    cmd = [python, "-m", "mhems_ros.nodes.recorder", "--ros-args"]
    for p in params:
        cmd += ["-p", p]
    return cmd


def player_command(file: str | os.PathLike[str], rate: float, loop: bool, topics: Sequence[str] | None,
                   clock: bool, start_paused: bool = False, python: str | None = None) -> list[str]:
    """Command line of the bag player node for these options."""
    flag = lambda b: "true" if b else "false"  # noqa: E731
    cmd = [
        python or sys.executable, "-m", "mhems_ros.nodes.bag_player", "--ros-args",
        "-p", f"bag:={file}",
        "-p", f"rate:={float(rate)!r}",
        "-p", f"loop:={flag(loop)}",
        "-p", f"publish_clock:={flag(clock)}",
        "-p", f"start_paused:={flag(start_paused)}",
    ]
    if topics:
        cmd += ["-p", "topics:=[" + ",".join(json.dumps(t) for t in topics) + "]"]
    return cmd
