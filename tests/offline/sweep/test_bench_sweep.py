"""Sweep benchmarks (``make bench``; print figures, assert nothing about time).

* Throughput in points per minute on a local cluster with 1 worker x 1 thread, 2 workers x
  1 thread and 1 worker x 2 threads, and the 2-worker / 1-worker ratio (goal >= 1.8x: the
  engine's overhead is negligible against a solve). Points: 6 equal DP solves (hybrid-cold
  NEDC at the default grids, 6 vehicle masses), no baseline, no policy files. Each figure
  comes with ``other_processes_cores``, the cores other processes kept busy meanwhile: on
  a shared machine a figure with others > 0.1 is not this code's.
* The scheduler's overhead per task on 1000 trivial tasks (throughput) and the round trip
  of one task, to show how short a task can be before a cluster stops paying off.
"""

from __future__ import annotations

import json
import time

import pytest
import yaml

from mhems_offline.executor import dask_client
from mhems_offline.sweep.run import run_sweep
from mhems_offline.sweep.spec import load_spec

pytestmark = pytest.mark.bench

MASSES = [1110, 1120, 1130, 1140, 1150, 1160]


class ForeignCpu:
    """CPU seconds that processes outside this test's tree used meanwhile (a shared machine)."""

    def __init__(self):
        import psutil

        self.psutil = psutil
        self.busy0, self.own0 = self._busy(), self._own()

    def _busy(self) -> float:
        t = self.psutil.cpu_times()
        return sum(t) - t.idle - getattr(t, "iowait", 0.0)

    def _own(self) -> float:
        me = self.psutil.Process()
        total = 0.0
        for p in [me, *me.children(recursive=True)]:
            try:
                c = p.cpu_times()
                total += c.user + c.system
            except self.psutil.Error:
                pass
        return total

    def cores(self, wall_s: float) -> float:
        """Mean number of cores the others kept busy over ``wall_s``."""
        return max(0.0, (self._busy() - self.busy0) - (self._own() - self.own0)) / wall_s


def _noop(x):
    return x


def _sweep(tmp_path, workers: int, threads: int) -> dict:
    spec = tmp_path / f"bench-{workers}x{threads}.yaml"
    spec.write_text(yaml.safe_dump({"cycles": ["nedc"], "settings": ["hybrid-cold"], "baseline": False,
                                    "store_policies": False, "params": {"vehicle.mass_hybrid_kg": MASSES}}))
    plan = load_spec(spec).plan()
    t0 = time.perf_counter()
    with dask_client(workers=workers, threads=threads, dashboard_address="127.0.0.1:0") as client:
        up = time.perf_counter() - t0
        # load the compiled kernel on every worker first (numba's cache: 0.01 s, or a compile)
        client.run(lambda: __import__("mhems_offline.dp.solver"))
        t1 = time.perf_counter()
        foreign = ForeignCpu()
        out = run_sweep(plan, tmp_path / f"out-{workers}x{threads}", client)
        wall = time.perf_counter() - t1
        others = foreign.cores(wall)
    assert out.done == len(MASSES) and out.failed == 0
    from mhems_offline.sweep.table import read_rows

    rows = read_rows(out.files["parquet"])
    solve = sum(r["solve_s"] for r in rows)
    return {"layout": f"{workers} worker(s) x {threads} thread(s)", "points": len(rows), "wall_s": round(wall, 2),
            "startup_s": round(up, 2), "points_per_min": round(len(rows) / wall * 60.0, 2),
            "mean_solve_s": round(solve / len(rows), 3), "engine_overhead_pct": round(
                100.0 * (wall * workers - solve - sum(r["forward_s"] for r in rows)) / (wall * workers), 1),
            "other_processes_cores": round(others, 2)}


def test_bench_sweep_throughput(tmp_path):
    res = [_sweep(tmp_path, 1, 1), _sweep(tmp_path, 2, 1), _sweep(tmp_path, 1, 2)]
    for r in res:
        print(json.dumps(r))
    one, two, threads2 = res
    ratio = two["points_per_min"] / one["points_per_min"]
    print(json.dumps({"ratio_2_workers_vs_1": round(ratio, 3), "goal": 1.8,
                      "ratio_2x1_vs_1x2": round(two["points_per_min"] / threads2["points_per_min"], 3)}))


def test_bench_scheduler_overhead():
    with dask_client(workers=2, threads=1, dashboard_address="127.0.0.1:0") as client:
        client.gather(client.map(_noop, range(50), pure=False))  # warm the connections
        n = 1000
        t0 = time.perf_counter()
        client.gather(client.map(_noop, range(n), pure=False))
        batch = time.perf_counter() - t0
        m = 100
        t0 = time.perf_counter()
        for i in range(m):
            client.submit(_noop, i, pure=False).result()
        serial = time.perf_counter() - t0
    per_task_ms = 1000.0 * batch / n
    rt_ms = 1000.0 * serial / m
    # a task of d seconds on W workers keeps the cluster busy only if d >> W x per-task overhead
    print(json.dumps({"trivial_tasks": n, "wall_s": round(batch, 3), "overhead_ms_per_task": round(per_task_ms, 3),
                      "round_trip_ms": round(rt_ms, 3),
                      "task_length_for_1pct_overhead_on_2_workers_s": round(2 * per_task_ms / 1000.0 / 0.01, 3)}))
