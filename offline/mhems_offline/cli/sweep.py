"""``mhems sweep SPEC.yaml --out DIR``: a design-space sweep of DP solves on Dask.

Bad input (an unknown key, a value outside its range, an empty product, an unreachable
scheduler) ends with exit code 2 and one line ``mhems: error: ...`` before anything runs;
exit code 1 when a point failed (its row holds the error; the others still ran); 0 else.
docs/SWEEPS.md describes the spec, the executor and resumption.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from mhems import strict_json
from mhems.outputs import add_force_argument, check_outputs
from mhems.cli_support import guard, parse
from mhems.limits import MAX_THREADS, MAX_WORKERS, bounded_int, document

#: What ``mhems sweep --out DIR`` writes into DIR (a rerun resumes it; an existing DIR may hold only these).
SWEEP_FILES = (".lock", "parts", "spec.yaml", "results.parquet", "results.csv", "report.md", "sweep.json",
               "sweep-*.png")


class SweepProgress:
    """One line on stderr (a terminal only): points done / total, failures, rate, ETA."""

    def __init__(self, label: str = "sweep", stream=None, enabled: bool | None = None, width: int = 24):
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.label, self.width = label, width
        self.t0 = time.perf_counter()
        self._last = -1.0

    @staticmethod
    def _dur(s: float) -> str:
        s = int(round(s))
        return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"

    def __call__(self, done: int, total: int, failed: int = 0) -> None:
        if not self.enabled or total <= 0:
            return
        now = time.perf_counter()
        if done == 0 and self._last < 0:
            self.t0 = now  # the rate counts from the first task, not from the cluster's start-up
        if done < total and now - self._last < 0.2 and done:
            return
        self._last = now
        el = now - self.t0
        n = int(round(done / total * self.width))
        rate = done / el * 60.0 if el > 0 and done else 0.0
        eta = f" eta {self._dur((total - done) / rate * 60.0)}" if 0 < done < total and rate > 0 else ""
        fail = f", {failed} failed" if failed else ""
        self.stream.write(f"\r{self.label} [{'#' * n}{'.' * (self.width - n)}] {done}/{total} points{fail}, "
                          f"{rate:.1f}/min, {self._dur(el)}{eta}   ")
        if done >= total:
            self.stream.write("\n")
        self.stream.flush()


def sweep_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mhems sweep",
                                 description="Design-space sweep: DP solves over cycles, settings and plant "
                                             "parameters, on a local Dask cluster or your scheduler; resumable.")
    ap.add_argument("spec", metavar="SPEC.yaml", help="sweep spec (docs/SWEEPS.md)")
    ap.add_argument("--out", metavar="DIR", help="output directory (a rerun resumes it); required unless --dry-run")
    ap.add_argument("--scheduler", metavar="ADDRESS",
                    help="a running Dask scheduler (tcp://host:8786) or its scheduler file (default: a local cluster)")
    ap.add_argument("--workers", type=bounded_int("MAX_WORKERS", 1, MAX_WORKERS), metavar="N",
                    help="local cluster: worker processes (default: cores)")
    ap.add_argument("--threads", type=bounded_int("MAX_THREADS", 1, MAX_THREADS), metavar="T",
                    help="local cluster: numba threads per worker (default: cores // workers)")
    ap.add_argument("--dashboard", default=None, metavar="HOST:PORT",
                    help="local cluster: dashboard address (default 127.0.0.1:8787, another port if taken)")
    ap.add_argument("--json", action="store_true", help="print the outcome as JSON")
    ap.add_argument("--plot", action="store_true", help="a PNG per swept parameter in DIR")
    ap.add_argument("--report", action="store_true", help="write DIR/report.md (the study's Markdown tables)")
    ap.add_argument("--report-into", metavar="FILE",
                    help="also replace the sweep's marked block in FILE (e.g. docs/SWEEPS.md) by the report")
    ap.add_argument("--keep-failed", action="store_true", help="do not solve again the points that failed before")
    ap.add_argument("--dry-run", action="store_true", help="validate and list the points; solve nothing")
    add_force_argument(ap)
    document(ap)
    return ap


def _plan_json(plan) -> dict[str, Any]:
    runs = plan.runs
    return {"points": len(runs), "spec_points": plan.spec_points, "solves": len(plan.groups()),
            "baselines": sum(1 for r in runs if r.role == "baseline"), "plan_s": round(plan.plan_s, 3),
            "states_per_stage": {"min": min(r.problem.states_per_stage for r in runs),
                                 "max": max(r.problem.states_per_stage for r in runs)},
            "runs": [{k: v for k, v in r.meta().items() if k not in ("solve_key", "baseline_key", "warm_key")}
                     for r in runs]}


def _check_memory(plan) -> None:
    """Refuse the sweep, before any cluster starts, if its largest DP solve would not fit in
    memory (``mhems_offline.dp.memory.check_memory``: the same refusal as ``mhems solve``)."""
    from mhems_offline.dp.memory import check_memory, memory_estimate_bytes

    if plan.runs:
        check_memory(max((r.problem for r in plan.runs), key=memory_estimate_bytes))


def _usage_error(ap: argparse.ArgumentParser, msg: str) -> int:
    ap.print_usage(sys.stderr)
    print(f"{ap.prog}: error: {msg}", file=sys.stderr)
    return 2


def sweep_main(argv: Sequence[str] | None = None) -> int:
    """``mhems sweep ...``; returns the exit code."""
    ap = sweep_parser()
    args = parse(ap, sys.argv[1:] if argv is None else argv)
    if isinstance(args, int):
        return args
    if args.out is None and not args.dry_run:
        return _usage_error(ap, "the following arguments are required: --out")

    def run() -> int:
        from mhems_offline import executor
        from mhems_offline.errors import ExecutorError
        from mhems_offline.sweep.run import run_sweep
        from mhems_offline.sweep.spec import load_spec
        from mhems.atomic import atomic_write_bytes
        from mhems_offline.sweep.table import read_rows

        if args.scheduler is None:
            executor.default_layout(args.workers, args.threads)  # a bad layout fails before the plan
        elif args.workers is not None or args.threads is not None:
            raise ExecutorError("--workers/--threads set up a local cluster; with --scheduler the "
                                         "cluster's own workers run the tasks")
        spec = load_spec(args.spec)
        plan = spec.plan()
        _check_memory(plan)  # a point too large for this machine fails here, not in a worker
        if args.dry_run:
            d = _plan_json(plan)
            if args.json:
                print(strict_json.dumps(d, indent=2))
            else:
                print(f"{d['points']} points ({d['spec_points']} in the spec, {d['baselines']} baselines), "
                      f"{d['solves']} DP solves, {d['states_per_stage']['min']}..{d['states_per_stage']['max']} "
                      f"states per stage; validated in {d['plan_s']:.2f} s")
            return 0
        out = Path(args.out)
        inputs = [args.spec, *spec.cycles]
        check_outputs([(out, "dir", "--out", {"members": SWEEP_FILES}), (args.report_into, "md", "--report-into")],
                      inputs=inputs, force=args.force)

        def connect():
            kw = {} if args.dashboard is None else {"dashboard_address": args.dashboard}
            return executor.dask_client(args.scheduler, workers=args.workers, threads=args.threads, **kw)

        def on_connect(client) -> dict:
            info = executor.describe(client)
            link = executor.dashboard_link(client)
            info["dashboard"] = link
            info["local"] = args.scheduler is None
            if args.scheduler is None:
                info["threads_per_worker"] = executor.default_layout(args.workers, args.threads)[1]
            print(f"mhems sweep: {info['workers']} Dask worker(s) at {info['scheduler']}"
                  + (f"; dashboard {link}" if link else ""), file=sys.stderr)
            return info

        outcome = run_sweep(plan, out, connect=connect, on_connect=on_connect,
                            progress=SweepProgress(f"sweep {spec.name}"), retry_failed=not args.keep_failed)
        files = outcome.files
        rows = read_rows(files["parquet"]) if "parquet" in files else []
        if args.plot and rows:
            from mhems_offline.sweep.report import plot_sweep

            for i, p in enumerate(plot_sweep(out, rows, list(spec.swept_keys), mode=spec.mode)):
                files[f"plot{i}" if len(spec.swept_keys) > 1 else "plot"] = str(p)
        if (args.report or args.report_into) and rows:
            from mhems_offline.sweep.report import report_markdown, splice_report

            text = report_markdown(rows, name=spec.name, keys=list(spec.swept_keys), window_s=spec.window_s,
                                   source=f"from `mhems sweep {Path(spec.path).as_posix()}`")
            files["report"] = str(atomic_write_bytes(out / "report.md", text.encode()))
            if args.report_into:
                files["report_into"] = str(splice_report(args.report_into, spec.name, text))
        d = outcome.to_json()
        atomic_write_bytes(out / "sweep.json", (strict_json.dumps(d, indent=2) + "\n").encode())
        if args.json:
            print(strict_json.dumps(d, indent=2))
        else:
            print(f"{spec.name}: {d['points']} points: {d['done']} solved, {d['skipped']} already done, "
                  f"{d['failed']} failed, in {d['wall_s']:.1f} s ({d['solves']} DP solves); table {d['table']}")
            for f in d["failures"][:10]:
                print(f"  failed: point {f['point']} {f['cycle']} {f['setting']}: {f['error']}", file=sys.stderr)
        return 1 if outcome.failed else 0

    return guard(run)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m mhems_offline.cli.sweep SPEC --out DIR`` (the same as ``mhems sweep``)."""
    return sweep_main(argv)


if __name__ == "__main__":
    sys.exit(main())
