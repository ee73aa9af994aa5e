"""Run a sweep plan on Dask: one task per backward solve (``mhems_offline.sweep.task``),
its rows appended to the output directory's table (``mhems_offline.sweep.table``) as each
one finishes; a resumed sweep runs only what is not finished.
"""

from __future__ import annotations

import contextlib
import os
import time
import uuid
from dataclasses import dataclass
from typing import Any, Callable

from mhems_offline.errors import SweepError
from mhems_offline.sweep.spec import Run, SweepPlan


@dataclass
class SweepOutcome:
    """What ``run_sweep`` did (``to_json`` is the ``--json`` output)."""

    points: int
    done: int
    failed: int
    skipped: int
    solves: int
    wall_s: float
    plan_s: float
    files: dict[str, str]
    failures: list[dict[str, Any]]
    executor: dict[str, Any]
    spec_points: int

    def to_json(self) -> dict[str, Any]:
        return {"points": self.points, "done": self.done, "failed": self.failed, "skipped": self.skipped,
                "solved": self.done + self.failed, "solves": self.solves, "spec_points": self.spec_points,
                "wall_s": round(self.wall_s, 3), "plan_s": round(self.plan_s, 3),
                "table": self.files.get("parquet"), "files": self.files, "executor": self.executor,
                "failures": self.failures}


def _error_rows(group: list[Run], exc: BaseException) -> list[dict[str, Any]]:
    from mhems_offline.sweep.task import error_row

    return [error_row(r.key, exc) for r in group]


def run_sweep(plan: SweepPlan, out_dir: str | os.PathLike, client=None, *,
              connect: Callable[[], Any] | None = None, on_connect: Callable[[Any], dict | None] | None = None,
              progress: Callable[[int, int, int], None] | None = None, retry_failed: bool = True) -> SweepOutcome:
    """Run the pending runs of ``plan`` on Dask; append rows to the table in ``out_dir``.

    Parameters
    ----------
    plan
        ``SweepSpec.plan()``.
    out_dir
        Output directory (created): ``parts/`` (one Parquet file per finished solve),
        ``results.parquet`` and ``results.csv`` (rewritten at the end), ``spec.yaml``.
    client
        A ``distributed.Client``; or None and ``connect``.
    connect
        ``connect()`` -> a context manager giving a client
        (``mhems_offline.executor.dask_client``), entered only if something is left to run:
        resuming a finished sweep starts no cluster.
    on_connect
        ``on_connect(client)`` once connected; the dict it returns is the outcome's ``executor``.
    progress
        ``progress(finished, to_run, failed)`` after each finished solve.
    retry_failed
        Run again the points whose stored row failed (default); False keeps them.

    Returns
    -------
    SweepOutcome
        ``skipped`` = points finished by an earlier run, ``done``/``failed`` = this run's.

    Raises
    ------
    SweepError
        If another sweep holds ``out_dir``, or neither ``client`` nor ``connect`` is given.
    """
    from mhems_offline.sweep.table import ResultTable

    if client is None and connect is None:
        raise SweepError("run_sweep: give a client or connect")
    t0 = time.perf_counter()
    info: dict[str, Any] = {}
    with ResultTable(out_dir) as table:
        table.write_spec(plan.spec.raw, plan.spec.path)
        stored = table.latest_rows()
        finished = {k for k, row in stored.items() if row.get("success") or not retry_failed}
        pending_keys = [r.key for r in plan.runs if r.key not in finished]
        groups = plan.groups(pending_keys)
        counts = {"done": 0, "failed": 0}
        failures: list[dict[str, Any]] = []
        try:
            if groups:
                with (contextlib.nullcontext(client) if client is not None else connect()) as c:
                    info = dict((on_connect(c) if on_connect else None) or {})
                    _run_groups(c, plan, groups, table, counts, failures, progress, len(pending_keys))
        finally:
            files = table.consolidate(plan)
    return SweepOutcome(points=len(plan.runs), done=counts["done"], failed=counts["failed"],
                        skipped=len(plan.runs) - len(pending_keys), solves=len(groups),
                        wall_s=time.perf_counter() - t0, plan_s=plan.plan_s, files=files, failures=failures,
                        executor=info, spec_points=plan.spec_points)


def _run_groups(client, plan: SweepPlan, groups: list[list[Run]], table, counts: dict[str, int],
                failures: list[dict[str, Any]], progress, total: int) -> None:
    """Submit one task per group (largest first), write each one's rows as it finishes."""
    from distributed import as_completed

    from mhems_offline.sweep.task import run_group

    spec = plan.spec
    groups = sorted(groups, key=lambda g: g[0].problem.states_per_stage * g[0].problem.n_steps, reverse=True)
    futures = {}
    for rank, g in enumerate(groups):  # largest first: the last task to finish is a short one
        fut = client.submit(run_group, [r.problem for r in g], [r.key for r in g],
                            store_policies=spec.store_policies, window_s=spec.window_s,
                            key=f"mhems-solve-{g[0].solve_key[:12]}-{uuid.uuid4().hex[:8]}",
                            priority=len(groups) - rank, pure=False)
        futures[fut] = g
    if progress:
        progress(0, total, 0)
    try:
        for fut in as_completed(list(futures), loop=client.loop):
            g = futures.pop(fut)
            try:
                results = fut.result()
            except Exception as exc:  # a task lost with its worker too often, cancelled, ...
                results = _error_rows(g, exc)
            finally:
                fut.release()
            rows = [{**r.meta(), **res} for r, res in zip(g, results)]
            table.append(rows)
            for row in rows:
                if row.get("success"):
                    counts["done"] += 1
                else:
                    counts["failed"] += 1
                    failures.append({"point": row["point"], "cycle": row["cycle"], "setting": row["setting"],
                                     "error": row.get("error")})
            if progress:
                progress(counts["done"] + counts["failed"], total, counts["failed"])
    finally:
        for fut in futures:  # interrupted: nothing left running on the cluster
            fut.cancel()
