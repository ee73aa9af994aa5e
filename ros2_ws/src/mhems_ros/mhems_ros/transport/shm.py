"""Fast DDS shared-memory files in ``/dev/shm`` that no live process holds, and their removal.

A Fast DDS participant creates ``fastrtps_<guid>`` (its segment) and ``fastrtps_port<N>``
(the ports it listens on), each with lock files ``<name>_el`` / ``<name>_sl`` on which the
live owner holds an ``flock``; ports also have a semaphore ``sem.fastrtps_port<N>_mutex``.
A process killed with SIGKILL releases its locks (the kernel drops them) but leaves the
files (~0.5 MB each): after an EMS or launcher SIGKILL they piled up (26 -> 38 entries).
A port whose listener closed it cleanly while a writer to it had been SIGKILLed loses its
lock files but keeps its segment and semaphore (the dead writer's reference is never given
back): ``fastrtps_port<N>`` + ``sem.fastrtps_port<N>_mutex`` with no lock at all, which a
rule that looks only at locks never removes.

The rule used by the launcher (at start and at stop) and by the test suite: the files of one
name (segment, locks, semaphore) are stale when

* every lock file among them can be locked exclusively right now (no owner holds it),
* no live process has any of them mapped (``/proc/<pid>/maps``) or open (``/proc/<pid>/fd``):
  a peer still writing to a port keeps it, whatever its locks say (a process whose ``/proc``
  entries cannot be read, such as the container's init, is taken as holding nothing: Fast DDS
  itself re-creates a port segment that has no live listener, so a port without locks has no
  owner to protect),
* none of them is younger than ``min_age_s`` (an owner may be between creating a file and
  locking or mapping it).

So two runs at once never lose a file: each one's participants map and lock their own.
Nothing here imports rclpy.
"""

from __future__ import annotations

import fcntl
import os
import re
import time
from pathlib import Path
from typing import Iterable

SHM_DIR = Path("/dev/shm")
_BASE = r"fastrtps_(?:port\d{1,5}|[0-9a-z]{16})"
#: a Fast DDS file's name -> (its base name, its kind: "segment" / "lock" / "semaphore")
_NAME_RE = re.compile(rf"^(?:sem\.(?P<sem>{_BASE})_mutex|(?P<lock>{_BASE})_(?:el|sl)|(?P<seg>{_BASE}))$")
#: files younger than this are never removed by the start-up clean (an owner may be starting)
DEFAULT_MIN_AGE_S = 5.0


def shm_names(shm_dir: Path = SHM_DIR) -> set[str]:
    """Names of the Fast DDS files in ``shm_dir`` (segments, ports, locks, semaphores)."""
    try:
        return {n for n in os.listdir(shm_dir) if n.startswith(("fastrtps_", "sem.fastrtps_"))}
    except OSError:
        return set()


def _base(name: str) -> tuple[str, str] | None:
    """(base name, kind) of a Fast DDS file name, None for any other name."""
    m = _NAME_RE.match(name)
    if not m:
        return None
    for kind, key in (("semaphore", "sem"), ("lock", "lock"), ("segment", "seg")):
        if m.group(key):
            return m.group(key), kind
    return None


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


def held_names(shm_dir: Path = SHM_DIR, proc_dir: Path = Path("/proc")) -> set[str]:
    """Names of the files in ``shm_dir`` that a live process maps or has open (processes whose
    ``/proc`` entries cannot be read are left out)."""
    prefix = str(shm_dir).rstrip("/") + "/"
    held: set[str] = set()
    try:
        pids = [p for p in os.listdir(proc_dir) if p.isdigit()]
    except OSError:
        return held
    for pid in pids:
        try:
            with open(proc_dir / pid / "maps", "rb") as f:
                for line in f:
                    i = line.find(prefix.encode())
                    if i >= 0:
                        held.add(line[i + len(prefix):].decode(errors="replace").split()[0])
            fd_dir = proc_dir / pid / "fd"
            for fd in os.listdir(fd_dir):
                try:
                    target = os.readlink(fd_dir / fd)
                except OSError:  # closed meanwhile
                    continue
                if target.startswith(prefix):
                    held.add(target[len(prefix):].split(" (deleted)")[0])
        except OSError:  # the process ended meanwhile, or may not be inspected
            continue
    return held


def stale_segments(names: Iterable[str] | None = None, shm_dir: Path = SHM_DIR,
                   min_age_s: float = 0.0) -> list[Path]:
    """The files of the stale Fast DDS names among ``names`` (None: every file in
    ``shm_dir``): for each base name concerned, its segment, lock files and semaphore that
    exist, when the rule of the module holds for all of them."""
    names = shm_names(shm_dir) if names is None else set(names)
    bases = {b[0] for n in names if (b := _base(n))}
    if not bases:
        return []
    groups: dict[str, dict[str, list[Path]]] = {}
    for name in shm_names(shm_dir):  # the whole group, also files not in ``names``
        b = _base(name)
        if b and b[0] in bases:
            groups.setdefault(b[0], {}).setdefault(b[1], []).append(shm_dir / name)
    now = time.time()
    candidates: dict[str, list[Path]] = {}
    for base, kinds in sorted(groups.items()):
        files = [f for fs in kinds.values() for f in fs]
        try:
            if min_age_s > 0 and any(now - f.stat().st_mtime < min_age_s for f in files):
                continue
        except OSError:  # removed meanwhile
            continue
        if not all(_lock_free(f) for f in kinds.get("lock", [])):
            continue
        candidates[base] = files
    if not candidates:
        return []
    held = held_names(shm_dir)
    out: list[Path] = []
    for base, files in candidates.items():
        if not any(f.name in held for f in files):
            out += sorted(files)
    return out


def clean_stale(names: Iterable[str] | None = None, shm_dir: Path = SHM_DIR,
                min_age_s: float = 0.0) -> list[str]:
    """Remove :func:`stale_segments`; returns the names of the files removed."""
    removed = []
    for path in stale_segments(names, shm_dir, min_age_s):
        try:
            path.unlink()
        except OSError:  # already gone (another cleaner)
            continue
        removed.append(path.name)
    return removed


__all__ = ["DEFAULT_MIN_AGE_S", "SHM_DIR", "clean_stale", "held_names", "shm_names", "stale_segments"]
