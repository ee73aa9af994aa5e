"""Fast DDS shared-memory segments in ``/dev/shm`` that no live process holds, and their removal.

A Fast DDS participant creates ``fastrtps_<guid>`` (its segment) and ``fastrtps_port<N>``
(the ports it listens on), each with lock files ``<name>_el`` / ``<name>_sl`` on which the
live owner holds an ``flock``; ports also have a semaphore ``sem.fastrtps_port<N>_mutex``.
A process killed with SIGKILL releases its locks (the kernel drops them) but leaves the
files (~0.5 MB each): after an EMS or launcher SIGKILL they piled up (26 -> 38 entries).

The rule used by the launcher (at start and at stop) and by the test suite: a segment is
stale when every one of its lock files can be locked exclusively right now (no process
holds it) and none of them is younger than ``min_age_s`` (an owner may be between creating
the file and locking it). Nothing here imports rclpy.
"""

from __future__ import annotations

import fcntl
import os
import re
import time
from pathlib import Path
from typing import Iterable

SHM_DIR = Path("/dev/shm")
_LOCK_RE = re.compile(r"^(fastrtps_(?:port\d{1,5}|[0-9a-z]{16}))_(?:el|sl)$")
#: files younger than this are never removed by the start-up clean (an owner may be starting)
DEFAULT_MIN_AGE_S = 5.0


def shm_names(shm_dir: Path = SHM_DIR) -> set[str]:
    """Names of the Fast DDS files in ``shm_dir`` (segments, ports, locks, semaphores)."""
    try:
        return {n for n in os.listdir(shm_dir) if n.startswith(("fastrtps_", "sem.fastrtps_"))}
    except OSError:
        return set()


def _lock_free(path: Path) -> bool:
    """True if nobody holds an flock on ``path`` (taken exclusively and let go at once)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False
    finally:
        os.close(fd)  # closing releases our lock
    return True


def stale_segments(names: Iterable[str] | None = None, shm_dir: Path = SHM_DIR,
                   min_age_s: float = 0.0) -> list[Path]:
    """The files of the stale segments among ``names`` (None: every file in ``shm_dir``).

    A segment is stale when all its lock files are free and at least ``min_age_s`` old.
    """
    names = shm_names(shm_dir) if names is None else set(names)
    locks: dict[str, list[Path]] = {}
    for name in names:
        m = _LOCK_RE.match(name)
        if m:
            locks.setdefault(m.group(1), []).append(shm_dir / name)
    now = time.time()
    out: list[Path] = []
    for base, files in sorted(locks.items()):
        try:
            if min_age_s > 0 and any(now - f.stat().st_mtime < min_age_s for f in files):
                continue
        except OSError:  # removed meanwhile
            continue
        if not all(_lock_free(f) for f in files):
            continue
        out += [shm_dir / base, *files]
        if base.startswith("fastrtps_port"):
            out.append(shm_dir / f"sem.{base}_mutex")
    return out


def clean_stale(names: Iterable[str] | None = None, shm_dir: Path = SHM_DIR,
                min_age_s: float = 0.0) -> list[str]:
    """Remove :func:`stale_segments`; returns the names of the files removed."""
    removed = []
    for path in stale_segments(names, shm_dir, min_age_s):
        try:
            path.unlink()
        except OSError:  # already gone (another cleaner), or never there (a port's semaphore)
            continue
        removed.append(path.name)
    return removed


__all__ = ["DEFAULT_MIN_AGE_S", "SHM_DIR", "clean_stale", "shm_names", "stale_segments"]
