"""``mhems solve`` and ``mhems paper`` (dispatched here by the top-level ``mhems`` command).

Bad input (unknown cycle or setting, bad parameter or grid file) ends with exit code 2 and
one line on stderr naming the culprit; no traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Callable, Sequence

from mhems.errors import MhemsError


class Progress:
    """A one-line progress bar on stderr, drawn only when stderr is a terminal."""

    def __init__(self, label: str, stream=None, enabled: bool | None = None, width: int = 30):
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.label, self.width = label, width
        self.t0 = time.perf_counter()
        self._last = -1.0

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled or total <= 0:
            return
        now = time.perf_counter()
        if done < total and now - self._last < 0.1:
            return
        self._last = now
        f = done / total
        n = int(round(f * self.width))
        el = now - self.t0
        eta = f" eta {el / f - el:5.1f} s" if 0 < f < 1 else ""
        self.stream.write(f"\r{self.label} [{'#' * n}{'.' * (self.width - n)}] {100 * f:5.1f}% "
                          f"{done}/{total} {el:6.1f} s{eta}   ")
        if done >= total:
            self.stream.write("\n")
        self.stream.flush()


def _grid_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--grid", metavar="E_STEP_J,THETA_STEP_K,SIGMA_STEP",
                    help="grid steps, e.g. 1000,2,0.05 (default: params/dp.yaml)")
    ap.add_argument("--e-step", type=float, metavar="J", help="rotor-energy grid step [J]")
    ap.add_argument("--theta-step", type=float, metavar="K", help="temperature grid step [K]")
    ap.add_argument("--sigma-step", type=float, metavar="-", help="power-split grid step [-]")
    ap.add_argument("--dp-params", metavar="FILE", help="DP grid YAML (default params/dp.yaml)")
    ap.add_argument("--params", metavar="FILE", help="plant parameter YAML (default params/plant.yaml)")


def _grids(args: argparse.Namespace):
    from mhems.errors import ParameterError
    from mhems_offline.problem import load_dp_grids

    g = load_dp_grids(args.dp_params)
    steps: list[float | None] = [args.e_step, args.theta_step, args.sigma_step]
    if args.grid:
        parts = args.grid.split(",")
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            vals = []
        if len(vals) != 3:
            raise ParameterError(f"--grid: expected E_STEP_J,THETA_STEP_K,SIGMA_STEP (three numbers), got {args.grid!r}")
        steps = [s if s is not None else v for s, v in zip(steps, vals)]
    if any(s is not None for s in steps):
        g = g.with_steps(*steps)
    return g


def _parse(ap: argparse.ArgumentParser, argv: Sequence[str]) -> argparse.Namespace | int:
    try:
        return ap.parse_args(list(argv))
    except SystemExit as exc:  # argparse already printed usage and the error
        return int(exc.code or 0)


def _guard(fn: Callable[[], int]) -> int:
    try:
        return fn()
    except MhemsError as exc:
        print(f"mhems: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mhems: interrupted", file=sys.stderr)
        return 130


def solve_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mhems solve",
                                 description="DP-optimal policy for a cycle and a Table II setting.")
    ap.add_argument("--cycle", required=True, help="cycle name (cycles/) or CSV path")
    ap.add_argument("--setting", required=True,
                    help="conventional-cold, conventional-warm, hybrid-cold or hybrid-warm")
    ap.add_argument("--no-theta", action="store_true",
                    help="solve the warm model without the temperature state; run its policy on the real plant")
    _grid_args(ap)
    ap.add_argument("--out", required=True, metavar="FILE", help="policy file to write (.npz)")
    ap.add_argument("--json", action="store_true", help="print the summary as JSON")
    return ap


def solve_main(argv: Sequence[str] | None = None) -> int:
    """``mhems solve ...``; returns the exit code."""
    args = _parse(solve_parser(), sys.argv[1:] if argv is None else argv)
    if isinstance(args, int):
        return args

    def run() -> int:
        from mhems.cycles import load_cycle
        from mhems.params import load_plant_params
        from mhems.settings import get_setting
        from mhems_offline.problem import DPProblem
        from mhems_offline.solver import solve

        problem = DPProblem(load_cycle(args.cycle), get_setting(args.setting), load_plant_params(args.params),
                            _grids(args), not args.no_theta)
        res = solve(problem, progress=Progress(f"solve {problem.cycle.name} {problem.setting.name}"))
        path = res.policy.save(args.out)
        out = res.summary()
        out.update(policy_file=str(path), policy_bytes=os.path.getsize(path), policy_sha256=res.policy.sha256)
        if args.json:
            print(json.dumps(out, indent=2))
        else:
            w = out["warmup_s"]
            print(f"{out['cycle']} {out['setting']}{'' if problem.with_theta else ' (no theta)'}: "
                  f"{out['fuel_g']:.2f} g = {out['fuel_l_per_100km']:.3f} l/100 km (DP optimum "
                  f"{out['dp_fuel_g']:.2f} g), solve {out['solve_s']:.2f} s, {out['states_per_stage']} states x "
                  f"{out['controls']} controls per stage, infeasible steps {out['infeasible_steps']}, warm-up "
                  f"{'never' if w is None else f'{w:.0f} s'}; policy {path} ({out['policy_bytes']} bytes)")
            if not res.success:
                print(f"warning: {res.message}", file=sys.stderr)
        return 0 if res.success else 1

    return _guard(run)


def paper_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mhems paper", description="Reproduce the paper's Section VI (Fig. 6, 7).")
    ap.add_argument("--out", required=True, metavar="DIR", help="output directory")
    ap.add_argument("--json", action="store_true", help="print the table as JSON")
    ap.add_argument("--jobs", type=int, default=None, metavar="N", help="parallel processes (default: cores)")
    ap.add_argument("--cycles", metavar="A,B,...", help="subset of the paper's cycles (default: all five)")
    ap.add_argument("--no-cache", action="store_true", help="do not store the policies in the policy cache")
    ap.add_argument("--scheduler", metavar="ADDRESS",
                    help="run the solves on a Dask scheduler (tcp://host:8786 or a scheduler file) instead of "
                         "local processes")
    _grid_args(ap)
    return ap


def paper_main(argv: Sequence[str] | None = None) -> int:
    """``mhems paper ...``; returns the exit code."""
    args = _parse(paper_parser(), sys.argv[1:] if argv is None else argv)
    if isinstance(args, int):
        return args

    def run() -> int:
        from mhems.cycles import PAPER_CYCLES, load_cycle
        from mhems.errors import ParameterError
        from mhems_offline.experiments import run_paper

        cycles = tuple(c.strip() for c in args.cycles.split(",")) if args.cycles else PAPER_CYCLES
        for c in cycles:
            load_cycle(c)
        if args.jobs is not None and args.jobs < 1:
            raise ParameterError(f"--jobs: must be >= 1, got {args.jobs}")
        kw = dict(jobs=args.jobs, params_path=args.params, grids=_grids(args), cycles=cycles,
                  store_cache=not args.no_cache, progress=Progress("paper solves"))
        if args.scheduler:
            from mhems_offline.executor import dask_client

            with dask_client(args.scheduler) as client:
                res = run_paper(args.out, client=client, **kw)
        else:
            res = run_paper(args.out, **kw)
        if args.json:
            print(json.dumps(res.to_json(), indent=2))
        else:
            print(open(res.files["md"]).read())
            print(f"wrote {', '.join(res.files.values())}")
        return 0

    return _guard(run)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m mhems_offline.cli solve|paper ...`` (the same as ``mhems solve|paper``)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = {"solve": solve_main, "paper": paper_main}
    if not argv or argv[0] not in commands:
        print("usage: python -m mhems_offline.cli {solve,paper} ...", file=sys.stderr)
        return 2
    return commands[argv[0]](argv[1:])


if __name__ == "__main__":
    sys.exit(main())
