"""The Dask executor of sweeps and of ``mhems paper --scheduler``.

One context manager, ``dask_client``, gives a ``distributed.Client``:

* no scheduler given: a ``LocalCluster`` on this machine, loopback only
  (``host="127.0.0.1"``), ``workers`` worker processes (each under a nanny, which restarts a
  worker that dies; the scheduler then reschedules its task) of one Dask thread each;
* ``scheduler="tcp://host:8786"`` (any Dask address, or ``host:port``): the user's running
  scheduler; ``scheduler="path/scheduler.json"``: the same, from a scheduler file.

Threads. A DP solve is one numba-parallel kernel, so a worker runs one task at a time and
numba gets the worker's cores: ``NUMBA_NUM_THREADS`` (and ``OMP_NUM_THREADS``, since numba's
OpenMP layer honours it) is set in each local worker's environment by the nanny before the
worker imports anything (``env=`` of the nanny). On a cluster of your own, start the
workers with ``NUMBA_NUM_THREADS`` set (``docs/SWEEPS.md``); ``task_threads()`` divides
numba's threads by the worker's Dask threads so that concurrent tasks never oversubscribe
the cores. Measured on this 2-core machine (``tests/offline/sweep/test_bench_sweep.py``): 2
workers x 1 thread beat 1 worker x 2 threads (docs/SWEEPS.md).

Example
-------
>>> from mhems_offline.executor import dask_client, dashboard_link   # doctest: +SKIP
>>> with dask_client(workers=2) as client:
...     print(dashboard_link(client), client.submit(sum, [1, 2]).result())
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import sys
from pathlib import Path
from typing import Any, Callable, Iterator

from mhems_offline.errors import ExecutorError

#: Default address of the local cluster's dashboard (loopback; another free port if taken).
DEFAULT_DASHBOARD = "127.0.0.1:8787"
#: Numba threads a task uses (set in local workers; ``task_threads``).
TASK_THREADS_ENV = "MHEMS_TASK_THREADS"
_ADDRESS = re.compile(r"^[A-Za-z0-9_.\-\[\]:]+:\d+$")


def default_layout(workers: int | None = None, threads: int | None = None) -> tuple[int, int]:
    """(workers, numba threads per worker) of a local cluster: by default one worker per core.

    Raises
    ------
    ExecutorError
        If ``workers`` or ``threads`` is not a positive integer.
    """
    cores = os.cpu_count() or 1
    for name, v in (("workers", workers), ("threads", threads)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise ExecutorError(f"--{name}: must be a positive integer, got {v!r}")
    w = workers or cores
    t = threads or max(1, cores // w)
    return w, t


def worker_env(threads: int) -> dict[str, str]:
    """Environment of a local worker process: numba and OpenMP pools of ``threads`` threads."""
    t = str(threads)
    return {"NUMBA_NUM_THREADS": t, "OMP_NUM_THREADS": t, TASK_THREADS_ENV: t, "MKL_NUM_THREADS": "1",
            "OPENBLAS_NUM_THREADS": "1"}


def _connect_args(scheduler: str) -> dict[str, Any]:
    """``Client`` keyword arguments for a scheduler address or scheduler file."""
    s = str(scheduler).strip()
    if "://" in s:
        return {"address": s}
    p = Path(s)
    if p.is_file():
        return {"scheduler_file": str(p)}
    if _ADDRESS.match(s):
        return {"address": f"tcp://{s}"}
    raise ExecutorError(f"--scheduler {s!r}: neither a Dask address (tcp://host:8786) nor an existing "
                        f"scheduler file")


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, *, workers: int | None = None, threads: int | None = None,
                dashboard_address: str | None = DEFAULT_DASHBOARD, timeout_s: float = 30.0,
                env: dict[str, str] | None = None, silence_logs: int = logging.ERROR) -> Iterator[Any]:
    """A ``distributed.Client`` on a local cluster or on the user's scheduler.

    Parameters
    ----------
    scheduler
        None for a ``LocalCluster``; else a Dask address or the path of a scheduler file.
    workers, threads
        Local cluster only: worker processes (default: one per core) and numba threads per
        worker (default: cores // workers).
    dashboard_address
        Local cluster only: where the scheduler's HTTP server (and the dashboard, when
        bokeh is installed) listens; None lets Dask choose.
    timeout_s
        How long to wait for the scheduler and for at least one worker.
    env
        Local cluster only: more environment variables of the workers (e.g. ``MHEMS_CACHE_DIR``).

    Raises
    ------
    ExecutorError
        Bad layout, an address that is neither an address nor a file, a scheduler that
        cannot be reached or has no worker within ``timeout_s``, or a local cluster that
        cannot start.
    """
    from distributed import Client, LocalCluster

    if scheduler is not None:
        if workers is not None or threads is not None or env:
            raise ExecutorError("--workers/--threads set up a local cluster; with --scheduler the cluster's "
                                "own workers run the tasks")
        kw = _connect_args(scheduler)
        try:
            client = Client(**kw, timeout=f"{timeout_s}s", set_as_default=False)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ExecutorError(f"cannot connect to the Dask scheduler {scheduler}: {exc}") from exc
        try:
            try:
                client.wait_for_workers(1, timeout=timeout_s)
            except TimeoutError as exc:
                raise ExecutorError(f"the Dask scheduler {scheduler} has no worker (waited {timeout_s:g} s)") from exc
            yield client
        finally:
            client.close()
        return
    n, t = default_layout(workers, threads)
    try:
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=dashboard_address, silence_logs=silence_logs,
                               env={**worker_env(t), **(env or {})})
    except (OSError, TimeoutError, RuntimeError) as exc:
        raise ExecutorError(f"cannot start a local Dask cluster of {n} workers: {exc}") from exc
    try:
        with Client(cluster, set_as_default=False) as client:
            yield client
    finally:
        cluster.close()


def _scheduler_dashboard(dask_scheduler=None) -> bool:
    """On the scheduler: is a real dashboard (bokeh) serving, not only Dask's plain HTTP routes?"""
    return "distributed.dashboard.scheduler" in sys.modules and "dashboard" in dask_scheduler.services


def dashboard_link(client) -> str | None:
    """The dashboard's URL when one is running (Dask serves it only with bokeh installed), else None."""
    try:
        running = bool(client.run_on_scheduler(_scheduler_dashboard))
    except Exception:  # a scheduler may block run_on_scheduler: then we cannot tell; say nothing
        return None
    return client.dashboard_link if running else None


def describe(client) -> dict[str, Any]:
    """Scheduler address, workers and their Dask threads (JSON-ready)."""
    info = client.scheduler_info(n_workers=-1)
    ws = info.get("workers", {})
    return {"scheduler": info.get("address"), "workers": len(ws),
            "dask_threads": sorted({int(w.get("nthreads", 1)) for w in ws.values()}) or None}


def task_threads() -> int:
    """In a task: give numba this worker's share of threads; returns the count set.

    ``numba.set_num_threads`` is per calling thread, so it is done in the task, not once per
    worker: ``MHEMS_TASK_THREADS`` (set in local workers), else numba's pool divided by the
    worker's Dask threads, never more than the pool.
    """
    import numba

    pool = int(numba.config.NUMBA_NUM_THREADS)
    env = os.environ.get("NUMBA_NUM_THREADS")
    if env is not None and env.strip() != str(pool):
        # numba was imported before the nanny applied the worker's environment (spawn first
        # re-imports the parent's main script: one that imports mhems_offline imports numba).
        # The pool is then already sized, and numba's next compile would refuse the
        # mismatch ("Cannot set NUMBA_NUM_THREADS ... once the threads have been launched"):
        # keep the pool, use only our share of it.
        os.environ["NUMBA_NUM_THREADS"] = str(pool)
    try:
        from distributed import get_worker

        dask_threads = int(get_worker().state.nthreads)
    except (ImportError, ValueError, AttributeError):  # not inside a Dask worker
        dask_threads = 1
    want = os.environ.get(TASK_THREADS_ENV)
    n = int(want) if want and want.isdigit() else pool // max(1, dask_threads)
    n = max(1, min(pool, n))
    numba.set_num_threads(n)
    return n


def call_with_threads(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)`` after ``task_threads()``: wraps a task function for a worker."""
    task_threads()
    return fn(*args, **kwargs)
