"""``mhems solve``, ``paper``, ``converge`` and ``tradeoff`` (dispatched here by the top-level
``mhems`` command).

Bad input (unknown cycle or setting, bad parameter or grid file) ends with exit code 2 and
one line on stderr naming the culprit; no traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Sequence

from mhems import strict_json
from mhems.cli_support import Progress, guard, parse
from mhems.limits import (MAX_DWELL_S, MAX_ERROR_LEVELS, MAX_GRID_E_STEP_J, MAX_GRID_THETA_STEP_K, MAX_JOBS,
                          MAX_GRID_SIGMA_STEP, MAX_LEVELS, MAX_PENALTY_G, MIN_GRID_STEP, bounded_float, bounded_int,
                          document, number_list)
from mhems.outputs import add_force_argument, check_output, plant_inputs

#: What ``mhems paper --out DIR`` writes into DIR (an existing DIR may hold only these).
PAPER_FILES = ("results.csv", "results.md", "results.json", "fig6.png", "fig7.png")


#: argparse types of the grid steps (mhems.limits); too fine a grid is refused by the grids'
#: per-axis limit and by check_memory, before anything is allocated
_E_STEP = bounded_float("MAX_GRID_E_STEP_J", MIN_GRID_STEP, MAX_GRID_E_STEP_J)
_THETA_STEP = bounded_float("MAX_GRID_THETA_STEP_K", MIN_GRID_STEP, MAX_GRID_THETA_STEP_K)
_SIGMA_STEP = bounded_float("MAX_GRID_SIGMA_STEP", MIN_GRID_STEP, MAX_GRID_SIGMA_STEP)


def _grid_steps(text: str) -> str:
    """``--grid E,THETA,SIGMA``: three steps, each in range (the text is kept: ``_grids`` splits it)."""
    parts = str(text).split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected E_STEP_J,THETA_STEP_K,SIGMA_STEP (three numbers), got "
                                         f"{str(text)[:60]!r}")
    for t, p in zip((_E_STEP, _THETA_STEP, _SIGMA_STEP), parts):
        t(p)
    return text


def _grid_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--grid", type=_grid_steps, metavar="E_STEP_J,THETA_STEP_K,SIGMA_STEP",
                    help="grid steps, e.g. 1000,2,0.05 (default: params/dp.yaml)")
    ap.add_argument("--e-step", type=_E_STEP, metavar="J", help="rotor-energy grid step [J]")
    ap.add_argument("--theta-step", type=_THETA_STEP, metavar="K", help="temperature grid step [K]")
    ap.add_argument("--sigma-step", type=_SIGMA_STEP, metavar="-", help="power-split grid step [-]")
    ap.add_argument("--dp-params", metavar="FILE", help="DP grid YAML (default params/dp.yaml)")
    ap.add_argument("--params", metavar="FILE", action="append",
                    help="plant parameter YAML; repeat for overlays, later wins (default params/plant.yaml)")


def _grids(args: argparse.Namespace):
    from mhems.errors import ParameterError
    from mhems_offline.dp.problem import load_dp_grids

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


def _command(name: str, argv: Sequence[str] | None) -> str:
    """The command line of ``mhems NAME`` as run (for a generated block's header)."""
    from mhems_offline.studies.docs_report import command_line

    return command_line(name, sys.argv[1:] if argv is None else argv)


def solve_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mhems solve",
                                 description="DP-optimal policy for a cycle and a Table II setting.")
    ap.add_argument("--cycle", required=True, help="cycle name (cycles/) or CSV path")
    ap.add_argument("--setting", required=True,
                    help="conventional-cold, conventional-warm, hybrid-cold or hybrid-warm")
    ap.add_argument("--no-theta", action="store_true",
                    help="solve the warm model without the temperature state; run its policy on the real plant")
    _grid_args(ap)
    ap.add_argument("--lookup", choices=("lookahead", "nearest"), default="lookahead",
                    help="how the forward simulation picks controls: the feasible control of least stage cost + "
                         "cost-to-go at the actual state (default), or the control map at the nearest grid point")
    ap.add_argument("--out", required=True, metavar="FILE",
                    help="policy file to write (.npz); an existing file is kept when the solve fails")
    add_force_argument(ap)
    ap.add_argument("--json", action="store_true", help="print the summary as JSON")
    document(ap)
    return ap


def solve_main(argv: Sequence[str] | None = None) -> int:
    """``mhems solve ...``; returns the exit code."""
    args = parse(solve_parser(), sys.argv[1:] if argv is None else argv)
    if isinstance(args, int):
        return args

    def run() -> int:
        from mhems.cycles import load_cycle
        from mhems.params import load_plant_params
        from mhems.settings import get_setting
        from mhems_offline.dp.problem import DPProblem
        from mhems_offline.dp.solver import solve

        cycle = load_cycle(args.cycle)
        # the output rule before the solve: never an input, a link or a file of another kind
        check_output(args.out, kind="policy", inputs=[cycle.path, args.dp_params, *plant_inputs(args.params)],
                     force=args.force)
        problem = DPProblem(cycle, get_setting(args.setting), load_plant_params(args.params),
                            _grids(args), not args.no_theta)
        res = solve(problem, progress=Progress(f"solve {problem.cycle.name} {problem.setting.name}"),
                    lookup=args.lookup)
        good = bool(res.success and res.feasible)
        out = res.summary()
        path = None
        if good:  # a failed or infeasible solve never replaces a good policy already at --out
            path = res.policy.save(args.out)
            out.update(policy_file=str(path), policy_bytes=os.path.getsize(path), policy_sha256=res.policy.sha256)
        else:
            out.update(policy_file=None, policy_bytes=None, policy_sha256=None,
                       policy_not_written=f"{args.out} not written: the solve "
                                          f"{'failed' if not res.success else 'is infeasible'}")
        if args.json:
            print(strict_json.dumps(out, indent=2))
        else:
            w = out["warmup_s"]
            fmt = lambda x, nd: "-" if x is None else f"{x:.{nd}f}"  # noqa: E731 - None: no distance, no DP
            print(f"{out['cycle']} {out['setting']}{'' if problem.with_theta else ' (no theta)'}: "
                  f"fuel {out['fuel_g']:.2f} g = {fmt(out['fuel_l_per_100km'], 3)} l/100 km, comfort penalties "
                  f"{fmt(out['penalty_g'], 2)} g (objective {fmt(out['objective_g'], 2)} g; DP optimum J_0 "
                  f"{fmt(out['dp_objective_g'], 2)} g), solve {out['solve_s']:.2f} s, "
                  f"{out['states_per_stage']} states x {out['controls']} controls per stage, infeasible steps "
                  f"{out['infeasible_steps']}, warm-up {'never' if w is None else f'{w:.0f} s'}, engine starts "
                  f"{out['engine_starts']} ({out['mode_switches']} mode switches); "
                  + (f"policy {path} ({out['policy_bytes']} bytes)" if path else out["policy_not_written"]))
        if not good:
            print(f"mhems solve: {'FAILED' if not res.success else 'INFEASIBLE'}: {res.message}", file=sys.stderr)
        return 0 if good else 1

    return guard(run)


def paper_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mhems paper", description="Reproduce the paper's Section VI (Fig. 6, 7).")
    ap.add_argument("--out", required=True, metavar="DIR", help="output directory")
    add_force_argument(ap)
    ap.add_argument("--json", action="store_true", help="print the table as JSON")
    ap.add_argument("--report-into", metavar="FILE.md", action="append", default=[],
                    help="also write the tables into FILE's generated blocks (<!-- mhems-report:paper-...:begin --> "
                         "... end; docs/DP.md, README.md: `make docs`), each headed by commit, solver version, "
                         "date (repeatable)")
    ap.add_argument("--no-rule-toggle", action="store_true",
                    help="skip the hybrid runs with the Fig. 7 rule (modes.flywheel_engage_min_j) toggled")
    ap.add_argument("--jobs", type=bounded_int("MAX_JOBS", 1, MAX_JOBS), default=None, metavar="N",
                    help="parallel processes (default: cores)")
    ap.add_argument("--cycles", metavar="A,B,...", help="subset of the paper's cycles (default: all five)")
    ap.add_argument("--no-cache", action="store_true", help="do not store the policies in the policy cache")
    ap.add_argument("--allow-infeasible", action="store_true",
                    help="exit 0 even if a run of the table has an infeasible step (it is still marked)")
    ap.add_argument("--error-levels", type=bounded_int("MAX_ERROR_LEVELS", 0, MAX_ERROR_LEVELS), default=1,
                    metavar="N",
                    help="refinements per cycle for the discretisation error of each figure (hybrid cold and warm, "
                         "and without theta, on grids with E and theta steps halved N times; 0: none; default 1)")
    ap.add_argument("--scheduler", metavar="ADDRESS",
                    help="run the solves on a Dask scheduler (tcp://host:8786 or a scheduler file) instead of "
                         "local processes")
    _grid_args(ap)
    document(ap)
    return ap


def paper_main(argv: Sequence[str] | None = None) -> int:
    """``mhems paper ...``; returns the exit code."""
    args = parse(paper_parser(), sys.argv[1:] if argv is None else argv)
    if isinstance(args, int):
        return args

    def run() -> int:
        from mhems.cycles import PAPER_CYCLES, load_cycle
        from mhems.errors import ParameterError
        from mhems_offline.studies.paper import run_paper

        cycles = tuple(c.strip() for c in args.cycles.split(",")) if args.cycles else PAPER_CYCLES
        inputs = [load_cycle(c).path for c in cycles]
        check_output(args.out, kind="dir", what="--out", inputs=[*inputs, args.dp_params, *plant_inputs(args.params)],
                     force=args.force, members=PAPER_FILES)
        if args.report_into:  # before the solves: the file must have the blocks to write
            from mhems_offline.studies.docs_report import check_blocks
            from mhems_offline.studies.paper_report import REPORT_BLOCKS

            for doc in args.report_into:
                check_blocks(doc, REPORT_BLOCKS)
        if args.jobs is not None and args.jobs < 1:
            raise ParameterError(f"--jobs: must be >= 1, got {args.jobs}")
        if args.error_levels < 0:
            raise ParameterError(f"--error-levels: must be >= 0, got {args.error_levels}")
        kw = dict(jobs=args.jobs, params_path=args.params, grids=_grids(args), cycles=cycles,
                  store_cache=not args.no_cache, progress=Progress("paper solves"), error_levels=args.error_levels,
                  rule_toggle=not args.no_rule_toggle)
        if args.scheduler:
            from mhems_offline.executor import dask_client

            with dask_client(args.scheduler) as client:
                res = run_paper(args.out, client=client, **kw)
        else:
            res = run_paper(args.out, **kw)
        if args.report_into:
            from mhems_offline.studies.docs_report import splice_all
            from mhems_offline.studies.paper_report import report_blocks

            blocks = report_blocks(res)
            for doc in args.report_into:
                splice_all(doc, blocks, _command("paper", argv))
            res.files["report_into"] = ", ".join(args.report_into)
        if args.json:
            print(strict_json.dumps(res.to_json(), indent=2))
        else:
            print(open(res.files["md"]).read())
            print(f"wrote {', '.join(res.files.values())}")
        bad = res.infeasible_runs()
        if bad:
            print(f"mhems paper: {len(bad)} run(s) with infeasible steps: {', '.join(bad)}"
                  f"{' (allowed by --allow-infeasible)' if args.allow_infeasible else ''}", file=sys.stderr)
            if not args.allow_infeasible:
                return 1
        return 0

    return guard(run)


def converge_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mhems converge",
                                 description="Grid convergence of the DP: solves on grids with the E and theta "
                                             "steps halved per level; observed order, Richardson extrapolation "
                                             "and an error estimate per level.")
    ap.add_argument("--cycle", required=True, help="cycle name (cycles/) or CSV path")
    ap.add_argument("--setting", required=True, help="a Table II setting")
    ap.add_argument("--no-theta", action="store_true", help="the warm model without the temperature state")
    ap.add_argument("--levels", type=bounded_int("MAX_LEVELS", 1, MAX_LEVELS), default=3, metavar="N",
                    help="number of grids (default 3)")
    _grid_args(ap)
    ap.add_argument("--json", action="store_true", help="print the table as JSON")
    ap.add_argument("--report-into", metavar="FILE.md",
                    help="also write the table into FILE's block <!-- mhems-report:converge-CYCLE-SETTING:begin --> "
                         "... end (docs/DP.md sec. 3: `make docs`)")
    document(ap)
    return ap


def converge_main(argv: Sequence[str] | None = None) -> int:
    """``mhems converge ...``; exit 1 if a level is infeasible or fails."""
    args = parse(converge_parser(), sys.argv[1:] if argv is None else argv)
    if isinstance(args, int):
        return args

    def run() -> int:
        from mhems.cycles import load_cycle
        from mhems.errors import ParameterError
        from mhems.params import load_plant_params
        from mhems.settings import get_setting
        from mhems_offline.studies.converge import run_converge
        from mhems_offline.dp.problem import DPProblem

        if not 1 <= args.levels <= 8:
            raise ParameterError(f"--levels: must be 1..8, got {args.levels}")
        problem = DPProblem(load_cycle(args.cycle), get_setting(args.setting), load_plant_params(args.params),
                            _grids(args), not args.no_theta)
        block = f"converge-{problem.cycle.name}-{problem.setting.name}{'' if problem.with_theta else '-notheta'}"
        if args.report_into:  # before the solves
            from mhems_offline.studies.docs_report import check_blocks

            check_blocks(args.report_into, [block])
        res = run_converge(problem, args.levels, progress=Progress("converge levels"))
        out = res.to_json()
        if args.report_into:
            from mhems_offline.studies.converge import report_table
            from mhems_offline.studies.docs_report import splice

            splice(args.report_into, block, report_table(out), _command("converge", argv))
            out["report_into"] = str(args.report_into)
        if args.json:
            print(strict_json.dumps(out, indent=2))
        else:
            print(f"{out['cycle']} {out['setting']}{'' if out['with_theta'] else ' (no theta)'}")
            print(f"{'level':>5} {'E step J':>9} {'th step K':>9} {'states':>8} {'J0 g':>10} {'fuel g':>10} "
                  f"{'+- g':>8} {'vs ext %':>9} {'infeas':>6} {'solve s':>8}")
            for lv in out["levels"]:
                f = lambda x, n: "-" if x is None else f"{x:.{n}f}"  # noqa: E731
                print(f"{lv['level']:>5} {f(lv['energy_step_j'], 0):>9} {f(lv['temp_step_k'], 2):>9} "
                      f"{lv['states_per_stage']:>8} {f(lv['dp_objective_g'], 3):>10} {f(lv['fuel_g'], 3):>10} "
                      f"{f(lv['fuel_error_g'], 3):>8} {f(lv['fuel_minus_extrapolated_pct'], 3):>9} "
                      f"{lv['infeasible_steps']:>6} {lv['solve_s']:>8.2f}")
            fu, dp = out["fuel_g"], out["dp_objective_g"]
            for what, e in (("forward fuel", fu), ("DP optimum J0 (objective)", dp)):
                head = (f"{what}: observed order {e['observed_order']}, " +
                        (f"NOT IN THE ASYMPTOTIC RANGE: no extrapolated value, finest level's difference "
                         f"{e['finest_difference']} g" if e["asymptotic"] is False
                         else f"extrapolated {e['extrapolated']} g"))
                print(head + (f" ({e['note']})" if e["note"] else ""))
        if out["infeasible"] or not out["success"]:
            print("mhems converge: a level is infeasible or has no finite optimum", file=sys.stderr)
            return 1
        return 0

    return guard(run)


def _floats(text: str, what: str) -> list[float]:
    from mhems.errors import ParameterError

    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        vals = []
    if not vals:
        raise ParameterError(f"--{what}: expected comma-separated numbers, got {text!r}")
    return vals


_DWELLS = number_list(bounded_float("MAX_DWELL_S", 0.0, MAX_DWELL_S))


def tradeoff_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mhems tradeoff",
                                 description="Fuel against drivability: DP solves over a range of per-start "
                                             "penalties (and minimum engine-off / engine-on times), the Pareto "
                                             "front in (fuel, engine starts), and the free optimum for reference.")
    ap.add_argument("--cycle", required=True, help="cycle name (cycles/) or CSV path")
    ap.add_argument("--setting", required=True, help="a hybrid Table II setting")
    ap.add_argument("--no-theta", action="store_true", help="the warm model without the temperature state")
    ap.add_argument("--penalties", type=number_list(bounded_float("MAX_PENALTY_G", 0.0, MAX_PENALTY_G)),
                    default="0,1,2,5,10", metavar="G,...",
                    help="per-start penalties [g] (phi_pre 1 -> 2, 3 of modes.switch_penalty_g; default 0,1,2,5,10; "
                         "the parameters' own penalty is added)")
    ap.add_argument("--off-dwells", type=_DWELLS, metavar="S,...",
                    help="minimum engine-off times [s] to sweep as well (default: the parameters' own)")
    ap.add_argument("--on-dwells", type=_DWELLS, metavar="S,...",
                    help="minimum engine-on times [s] to sweep as well (default: the parameters' own)")
    _grid_args(ap)
    ap.add_argument("--json", action="store_true", help="print the table as JSON")
    ap.add_argument("--plot", metavar="FILE.png", help="write fuel against engine starts as a PNG")
    add_force_argument(ap)
    document(ap)
    return ap


def tradeoff_main(argv: Sequence[str] | None = None) -> int:
    """``mhems tradeoff ...``; exit 1 if a point is infeasible or fails."""
    args = parse(tradeoff_parser(), sys.argv[1:] if argv is None else argv)
    if isinstance(args, int):
        return args

    def run() -> int:
        from mhems.cycles import load_cycle
        from mhems.errors import ParameterError
        from mhems.params import load_plant_params
        from mhems.settings import get_setting
        from mhems_offline.dp.problem import DPProblem
        from mhems_offline.studies.tradeoff import plot_tradeoff, run_tradeoff

        setting = get_setting(args.setting)
        if setting.powertrain != "hybrid":
            raise ParameterError(f"--setting: {setting.name} is {setting.powertrain}: it never switches modes "
                                 f"(use a hybrid setting)")
        cycle = load_cycle(args.cycle)
        if args.plot:
            check_output(args.plot, kind="png", what="--plot", force=args.force,
                         inputs=[cycle.path, args.dp_params, *plant_inputs(args.params)])
        problem = DPProblem(cycle, setting, load_plant_params(args.params), _grids(args), not args.no_theta)
        res = run_tradeoff(problem, _floats(args.penalties, "penalties"),
                           off_dwells_s=_floats(args.off_dwells, "off-dwells") if args.off_dwells else None,
                           on_dwells_s=_floats(args.on_dwells, "on-dwells") if args.on_dwells else None,
                           progress=Progress("tradeoff solves"))
        out = res.to_json()
        if args.plot:
            out["plot_file"] = str(plot_tradeoff(args.plot, res))
        if args.json:
            print(strict_json.dumps(out, indent=2))
        else:
            f = lambda x, n: "-" if x is None else f"{x:.{n}f}"  # noqa: E731
            print(f"{out['cycle']} {out['setting']}{'' if out['with_theta'] else ' (no theta)'}: fuel against "
                  f"engine starts (other comfort constraints as in the parameters)")
            print(f"{'constraint':<34} {'fuel g':>9} {'cost g':>7} {'cost %':>7} {'starts':>6} {'/km':>6} "
                  f"{'switches':>8} {'min on s':>8} {'min off s':>9} {'pareto':>6}")
            r = out["reference"]
            print(f"{r['label']:<34} {f(r['fuel_g'], 2):>9} {'':>7} {'':>7} {r['engine_starts']:>6} "
                  f"{f(r['engine_starts_per_km'], 2):>6} {r['mode_switches']:>8} {f(r['min_engine_on_s'], 0):>8} "
                  f"{f(r['min_engine_off_s'], 0):>9}")
            for p in out["points"]:
                print(f"{p['label']:<34} {f(p['fuel_g'], 2):>9} {f(p['fuel_cost_g'], 2):>7} "
                      f"{f(p['fuel_cost_pct'], 2):>7} {p['engine_starts']:>6} {f(p['engine_starts_per_km'], 2):>6} "
                      f"{p['mode_switches']:>8} {f(p['min_engine_on_s'], 0):>8} {f(p['min_engine_off_s'], 0):>9} "
                      f"{'yes' if p['pareto'] else '':>6}")
            if args.plot:
                print(f"wrote {out['plot_file']}")
        if res.infeasible:
            print("mhems tradeoff: a point is infeasible or has no finite optimum", file=sys.stderr)
            return 1
        return 0

    return guard(run)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m mhems_offline.cli.dp solve|paper|converge|tradeoff ...`` (the same as ``mhems ...``)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = {"solve": solve_main, "paper": paper_main, "converge": converge_main, "tradeoff": tradeoff_main}
    if not argv or argv[0] not in commands:
        print("usage: python -m mhems_offline.cli.dp {solve,paper,converge,tradeoff} ...", file=sys.stderr)
        return 2
    return commands[argv[0]](argv[1:])


if __name__ == "__main__":
    sys.exit(main())
