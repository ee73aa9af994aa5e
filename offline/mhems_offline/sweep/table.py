"""The result table of a sweep: append-only Parquet parts, consolidated at the end.

Layout of a sweep's output directory::

    DIR/parts/part-<utc>.<ns>-<tag>.parquet  one file per finished solve (its 1-3 rows)
    DIR/results.parquet, DIR/results.csv     every point of the current spec, one row each,
                                             with the derived columns (rewritten at the end)
    DIR/spec.yaml                            the spec of the last run
    DIR/.lock                                held while a sweep runs (one sweep per directory)

Crash safety: a part is written to a temporary name, flushed to disk and renamed, so a
sweep killed at any moment leaves complete parts (and at most a temporary file, removed at
the next start); the consolidated files are written the same way. On restart the parts
are read back: a point whose key (the policy cache key) has a successful row of the
current ``ROW_VERSION`` is skipped; a failed one is solved again. Parts are never rewritten.

Derived columns of ``results.*`` (from the rows the plan links, ``None`` when a partner is
missing or failed): ``baseline_fuel_g`` and ``saving_pct`` (the hybrid against the
conventional car of the same cycle and start), ``warm_fuel_g``, ``cold_penalty_g`` and
``cold_penalty_pct`` (a cold run against its warm twin), ``saving_warm_pct``,
``saving_lost_points`` and ``saving_lost_share_pct`` (the share of the warm-start saving
that the cold start loses).
"""

from __future__ import annotations

import fcntl
import json
import os
import time
import uuid
from pathlib import Path
from typing import Any

from mhems.atomic import atomic_path, atomic_write_bytes
from mhems_offline.errors import SweepError

FIGURE_ORDER = ("status", "success", "error", "fuel_g", "fuel_l_per_100km", "dp_fuel_g", "baseline_fuel_g",
                "saving_pct", "warm_fuel_g", "cold_penalty_g", "cold_penalty_pct", "saving_warm_pct",
                "saving_lost_points", "saving_lost_share_pct", "warmup_s", "half_warmup_s", "temp_end_c",
                "infeasible_steps", "solve_s", "forward_s", "task_s")
#: Columns left out of the CSV (multi-line text; the Parquet file has them).
CSV_SKIP = ("traceback", "message")


def _clean(v: Any) -> Any:
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    if hasattr(v, "item"):  # numpy scalar
        return v.item()
    return json.dumps(v, default=str)


def to_table(rows: list[dict[str, Any]], columns: list[str] | None = None):
    """A ``pyarrow.Table`` of ``rows`` (columns: ``columns`` or every key in first-seen order)."""
    import pyarrow as pa

    if columns is None:
        columns = []
        seen = set()
        for r in rows:
            for k in r:
                if k not in seen:
                    seen.add(k)
                    columns.append(k)
    return pa.Table.from_pylist([{c: _clean(r.get(c)) for c in columns} for r in rows])


def write_parquet(path: Path, table) -> Path:
    import pyarrow.parquet as pq

    with atomic_path(path, sync_dir=True) as tmp:  # resumed sweeps trust every part they find
        pq.write_table(table, tmp)
    return path


def write_csv(path: Path, table) -> Path:
    import pyarrow.csv as pcsv

    with atomic_path(path, sync_dir=True) as tmp:  # resumed sweeps trust every part they find
        pcsv.write_csv(table, tmp)
    return path


def read_rows(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The rows of a Parquet file (``results.parquet`` or a part) as dicts."""
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()


class ResultTable:
    """The table in ``out_dir``; a context manager that holds the directory's lock.

    Raises
    ------
    SweepError
        On entry, if another sweep holds the directory or it cannot be created.
    """

    def __init__(self, out_dir: str | os.PathLike):
        self.dir = Path(out_dir)
        self.parts = self.dir / "parts"
        self._lock_fd: int | None = None
        self.warnings: list[str] = []

    def __enter__(self) -> "ResultTable":
        try:
            self.parts.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.dir / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise SweepError(f"{self.dir}: cannot use as the sweep's output directory: {exc}") from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            other = os.pread(fd, 64, 0).decode(errors="replace").strip()
            os.close(fd)
            raise SweepError(f"{self.dir}: another mhems sweep is writing here (pid {other or '?'})") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._lock_fd = fd
        # .*.tmp: mhems.atomic's temporary names; .*.tmp-*: those of older versions
        for tmp in [p for d in (self.parts, self.dir) for pat in (".*.tmp", ".*.tmp-*") for p in d.glob(pat)]:
            tmp.unlink(missing_ok=True)  # left by a sweep killed while writing; we hold the lock
        return self

    def __exit__(self, *exc: object) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # releases the flock
            self._lock_fd = None

    # --- parts ---------------------------------------------------------------------
    def append(self, rows: list[dict[str, Any]]) -> Path:
        """Write ``rows`` as a new part (atomically); returns its path."""
        ns = time.time_ns()
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(ns // 1_000_000_000))
        # time to the nanosecond (names sort in the order written) and a random tag: two
        # tables of one process in one second, or two hosts, never pick the same name
        path = self.parts / f"part-{stamp}.{ns % 1_000_000_000:09d}-{uuid.uuid4().hex[:8]}.parquet"
        return write_parquet(path, to_table(rows))

    def part_files(self) -> list[Path]:
        return sorted(self.parts.glob("part-*.parquet"))

    def read_parts(self) -> list[dict[str, Any]]:
        """Every row of every part, in the order written; an unreadable part is skipped (warning)."""
        out = []
        for p in self.part_files():
            try:
                out.extend(read_rows(p))
            except Exception as exc:  # pyarrow raises several types for a damaged file
                self.warnings.append(f"{p}: unreadable part skipped ({type(exc).__name__}: {exc})")
        return out

    def latest_rows(self) -> dict[str, dict[str, Any]]:
        """Per key, the row that counts: the last successful one, else the last one."""
        from mhems_offline.sweep.task import ROW_VERSION

        best: dict[str, dict[str, Any]] = {}
        for row in self.read_parts():
            k = row.get("key")
            if not k or row.get("row_version") != ROW_VERSION:
                continue
            old = best.get(k)
            if old is None or row.get("success") or not old.get("success"):
                best[k] = row
        return best

    def write_spec(self, raw: dict[str, Any], source: str) -> Path:
        import yaml

        text = f"# spec of the last run, from {source}\n" + yaml.safe_dump(raw, sort_keys=False)
        return atomic_write_bytes(self.dir / "spec.yaml", text.encode(), sync_dir=True)

    # --- consolidated ----------------------------------------------------------------
    def consolidate(self, plan) -> dict[str, str]:
        """Rewrite ``results.parquet`` and ``results.csv``: the plan's points that have a row."""
        rows = table_rows(plan, self.latest_rows())
        files = {"parts": str(self.parts), "spec": str(self.dir / "spec.yaml")}
        if not rows:
            return files
        cols = columns(rows, list(plan.runs[0].meta()))
        files["parquet"] = str(write_parquet(self.dir / "results.parquet", to_table(rows, cols)))
        files["csv"] = str(write_csv(self.dir / "results.csv", to_table(rows, [c for c in cols if c not in CSV_SKIP])))
        return files


def columns(rows: list[dict[str, Any]], ident: list[str]) -> list[str]:
    """``ident`` (the identity columns), the main figures, the rest (sorted), the traceback last."""
    have: set[str] = set()
    for r in rows:
        have.update(r)
    main = [k for k in FIGURE_ORDER if k in have and k not in ident]
    rest = sorted(have - set(ident) - set(main) - {"traceback"})
    return [k for k in ident if k in have] + main + rest + (["traceback"] if "traceback" in have else [])


def _pct(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or not b else round(100.0 * (a - b) / b, 4)


def table_rows(plan, latest: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows of the plan's runs (plan order), identity from the plan, derived columns added."""
    rows: dict[str, dict[str, Any]] = {}
    for run in plan.runs:
        stored = latest.get(run.key)
        if stored is None:
            continue
        row = dict(run.meta())
        row.update({k: v for k, v in stored.items() if k not in row})
        rows[run.key] = row

    def fuel(key: str | None) -> float | None:
        r = rows.get(key) if key else None
        return r.get("fuel_g") if r is not None and r.get("success") else None

    for row in rows.values():
        f = fuel(row["key"])
        base = fuel(row.get("baseline_key"))
        warm = fuel(row.get("warm_key"))
        row["baseline_fuel_g"] = base
        row["saving_pct"] = None if f is None else (None if base is None else round(-_pct(f, base), 4))
        row["warm_fuel_g"] = warm
        row["cold_penalty_g"] = None if f is None or warm is None else round(f - warm, 4)
        row["cold_penalty_pct"] = None if f is None else _pct(f, warm)
        wr = rows.get(row.get("warm_key")) if row.get("warm_key") else None
        wbase = fuel(wr.get("baseline_key")) if wr is not None else None
        s_warm = None if warm is None or wbase is None else round(-_pct(warm, wbase), 4)
        row["saving_warm_pct"] = s_warm
        s_cold = row["saving_pct"]
        lost = None if s_warm is None or s_cold is None else round(s_warm - s_cold, 4)
        row["saving_lost_points"] = lost
        row["saving_lost_share_pct"] = None if lost is None or not s_warm else round(100.0 * lost / s_warm, 4)
    return list(rows.values())
