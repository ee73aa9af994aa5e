"""Cycles as files: the DP policy cache (``cache.get_or_solve``) loads a cycle by name or
path, so a cycle made in memory (a perturbed trace, a window of a cycle for a test) is
written once as a CSV under ``<cache>/cycles/`` and solved by that path."""

from __future__ import annotations

import re
from pathlib import Path

from mhems.cycles import Cycle, load_cycle
from mhems_offline.dp.cache import cache_dir


def cycle_source(cycle: Cycle, directory: Path | None = None) -> str:
    """A name or path that ``load_cycle`` turns into exactly ``cycle`` (same samples, same
    sha256): the cycle's own file when it holds these samples, else a CSV written here."""
    try:
        if cycle.path and load_cycle(cycle.path).sha256 == cycle.sha256:
            return cycle.path
    except Exception:  # noqa: BLE001 - a missing or other file: write our own
        pass
    d = directory or (cache_dir() / "cycles")
    d.mkdir(parents=True, exist_ok=True)
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", cycle.name).strip("_") or "cycle"
    path = d / f"{stem}-{cycle.sha256[:12]}.csv"
    if not path.exists():
        from mhems.atomic import atomic_path

        lines = ["time_s,speed_kmh"] + [f"{t:g},{v!r}" for t, v in zip(cycle.time_s.tolist(),
                                                                     cycle.speed_kmh.tolist())]
        with atomic_path(path, fsync=False) as tmp:
            tmp.write_text("\n".join(lines) + "\n")
    if load_cycle(path).sha256 != cycle.sha256:
        raise RuntimeError(f"{path}: the CSV round trip changed the samples of {cycle.name!r}")
    return str(path)
