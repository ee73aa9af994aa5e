"""The ``mhems`` command line (the application layer: it may import every package below it).

Subcommands: ``cycles``, ``simulate``, ``route``, ``demo`` (here); ``solve``, ``paper``, ``converge``,
``identify``, ``sweep``, ``tradeoff``, ``train``, ``evaluate``, ``preview``, ``causal`` (offline,
``OFFLINE_COMMANDS``); ``bag`` (``mhems_app.bag_cli``); ``emulate``,
``policy`` (ROS 2 loop, ``mhems_ros.cli``, imported only when one of them runs: the other
commands start without rclpy).

Bad input ends with exit code 2 and one line on stderr naming the culprit.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Sequence

from mhems import strict_json
from mhems.cli_support import guard, parse
from mhems.limits import MAX_GAP_S, MAX_ZONE_LENGTH_M, MIN_GAP_S, bounded_float, document

ROS_COMMANDS = ("emulate", "policy", "live")
#: Subcommands of the offline package (``_offline_main``: plain imports, loaded when one runs).
OFFLINE_COMMANDS = ("solve", "paper", "converge", "tradeoff", "identify", "sweep", "train", "evaluate", "preview",
                    "causal")


def _offline_main(name: str, argv: list[str]) -> int:
    """Run the offline subcommand ``name`` with its arguments (its module imported only now:
    the other commands start without numba and the DP)."""
    if name in ("solve", "paper", "converge", "tradeoff"):
        from mhems_offline.cli import dp as cli

        return {"solve": cli.solve_main, "paper": cli.paper_main, "converge": cli.converge_main,
                "tradeoff": cli.tradeoff_main}[name](argv)
    if name == "identify":
        from mhems_offline.cli.identify import main as identify_main

        return identify_main(argv)
    if name == "sweep":
        from mhems_offline.cli.sweep import sweep_main

        return sweep_main(argv)
    from mhems_offline.cli import causal as causal_cli

    return {"train": causal_cli.train_main, "evaluate": causal_cli.evaluate_main,
            "preview": causal_cli.preview_main, "causal": causal_cli.causal_main}[name](argv)


def _cmd_cycles(args: argparse.Namespace) -> int:
    from mhems.cycles import MISSING, available_cycles, load_cycle

    rows = [load_cycle(n).stats() for n in available_cycles()]
    if args.json:
        print(strict_json.dumps({"cycles": rows, "missing": [{"name": k, "reason": v} for k, v in MISSING.items()]},
                         indent=2))
        return 0
    print(f"{'cycle':<28}{'duration_s':>11}{'distance_km':>13}{'v_max_kmh':>11}{'v_mean_kmh':>12}")
    for r in rows:
        print(f"{r['name']:<28}{r['duration_s']:>11.0f}{r['distance_km']:>13.4f}{r['v_max_kmh']:>11.1f}"
              f"{r['v_mean_kmh']:>12.2f}")
    for k, v in MISSING.items():
        print(f"{k:<28}  not available: {v}")
    return 0


def _cmd_cycles_import(args: argparse.Namespace) -> int:
    from mhems.cycle_import import check_output_path, import_log, summary_lines, write_cycle_csv

    check_output_path(args.log, args.out, force=args.force)  # before any work: nothing written on error
    name = os.path.splitext(os.path.basename(args.out))[0]  # named by its file, as load_cycle will
    cycle, report = import_log(args.log, time_col=args.time_col, speed_col=args.speed_col,
                               speed_unit=args.speed_unit, max_gap_s=args.max_gap_s, name=name)
    write_cycle_csv(args.out, cycle, report)
    if args.json:
        print(strict_json.dumps({"out": args.out, **report}, indent=2))
        return 0
    print("\n".join(summary_lines(args.out, report)))
    return 0


def _add_cycles_import(cycles: argparse.ArgumentParser) -> None:
    """``mhems cycles import``: a sub-action, so ``mhems cycles [--json]`` stays as it was."""
    acts = cycles.add_subparsers(dest="cycles_action", metavar="ACTION")
    p = acts.add_parser("import", help="make a 1 Hz cycle CSV from a GPS log (docs/DRIVES.md)",
                        description="Make a 1 Hz cycle CSV (time_s,speed_kmh) from a GPS log: resampled, "
                                    "dropouts filled, ends brought to standstill, impossible accelerations "
                                    "clipped, every change reported and written as provenance comments.")
    p.add_argument("log", metavar="LOG.csv", help="the GPS log: a CSV with a time and a speed column")
    p.add_argument("--out", required=True, metavar="FILE.csv", help="the cycle CSV to write")
    p.add_argument("--time-col", metavar="C", help="time column (seconds or ISO 8601; default: detected)")
    p.add_argument("--speed-col", metavar="C", help="speed column (default: detected)")
    p.add_argument("--speed-unit", choices=("kmh", "mph", "m/s"), help="default: the speed column's suffix")
    p.add_argument("--max-gap-s", type=bounded_float("MAX_GAP_S", MIN_GAP_S, MAX_GAP_S), default=5.0,
                   metavar="S",
                   help="longest dropout that is interpolated; longer ones are refused (default %(default)g)")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_cycles_import)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from mhems.baseline import baseline, overrides_text
    from mhems.cycles import load_cycle
    from mhems.model import SIGNALS
    from mhems.outputs import check_output, plant_inputs
    from mhems.simulate import TRACE_STATE_COLUMNS

    if args.trace:  # the output rule before the run
        check_output(args.trace, kind="csv", what="--trace", force=args.force,
                     inputs=[load_cycle(args.cycle).path, args.policy, *plant_inputs(args.params)],
                     header=",".join((*TRACE_STATE_COLUMNS, *SIGNALS)))
    from mhems.cli_support import Progress

    out = baseline(args.cycle, args.powertrain, args.start, args.params, args.trace, strategy=args.strategy,
                   policy=args.policy, progress=Progress("simulate"))  # drawn on a terminal only
    if args.json:
        print(strict_json.dumps(out, indent=2))
    else:
        w = out["warmup_s"]
        per_100km = out["fuel_l_per_100km"]  # None for a cycle that does not move
        print(f"{out['cycle']} {out['setting']} ({out['strategy']}): {out['fuel_g']:.1f} g, "
              f"{'-' if per_100km is None else f'{per_100km:.3f}'} l/100 km over {out['distance_km']:.3f} km, "
              f"warm-up {'never' if w is None else f'{w:.0f} s'}, infeasible steps {out['infeasible_steps']}, "
              f"{overrides_text(out['overrides'], out['trace_miss'])}, fuel {'valid' if out['fuel_valid'] else 'INVALID'}")
        if "trace_file" in out:
            print(f"wrote {out['trace_file']}")
    if not out["fuel_valid"]:  # a trace miss beyond params/overrides.yaml; overrides alone are fine
        print(f"mhems simulate: {out['fuel_note']}", file=sys.stderr)
        return 1
    return 0


def _cmd_route(args: argparse.Namespace) -> int:
    from mhems.cycles import load_cycle
    from mhems.route import extract_route, save_route

    cycle = load_cycle(args.cycle)
    if args.out:
        from mhems.outputs import check_output

        check_output(args.out, kind="json", inputs=[cycle.path])  # before any work: nothing written on error
    route = extract_route(cycle, zone_length_m=args.zone_length_m or None)
    if args.out:
        save_route(route, args.out)
    if args.json:
        print(strict_json.dumps(route.to_dict(), indent=2))
        return 0
    print(f"route of {cycle.name}: {route.n_stops} stops over {route.length_m / 1000.0:.3f} km; typical "
          f"acceleration {route.accel_m_s2:.3f} m/s2, braking {route.decel_m_s2:.3f} m/s2")
    print(f"{'stop':>4}{'distance_m':>12}{'dwell_s':>9}   {'next segment':<14}{'cruise_kmh':>10}")
    for i, (d, w) in enumerate(zip(route.stop_distance_m, route.dwell_s)):
        seg = (f"   {route.stop_distance_m[i + 1] - d:>9.1f} m   {route.cruise_speed_m_s[i] * 3.6:>9.1f}"
               if i + 1 < route.n_stops else "   (destination)")
        print(f"{i:>4}{d:>12.1f}{w:>9.0f}{seg}")
    if route.zone_start_m is not None:
        zs, zv = route.speed_zones()
        print(f"speed zones ({len(zs)}, about {args.zone_length_m:g} m): "
              + ", ".join(f"{x:.0f} m {v * 3.6:.1f}" for x, v in zip(zs, zv)) + " km/h")
    if args.out:
        print(f"wrote {args.out}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from mhems_app.demo import run_demo

    return run_demo(args)


def build_parser() -> argparse.ArgumentParser:
    from mhems.route import ZONE_LENGTH_M

    ap = argparse.ArgumentParser(prog="mhems", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("cycles", help="list the drive cycles with their statistics; import a GPS log")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_cycles)
    _add_cycles_import(p)
    from mhems.outputs import add_force_argument
    from mhems.strategies import strategy_names

    p = sub.add_parser("simulate", help="forward simulation of an EMS strategy (default: the rule-based baseline)")
    p.add_argument("--cycle", required=True, help="cycle name (file stem in cycles/) or CSV path")
    p.add_argument("--powertrain", required=True, choices=("conventional", "hybrid"))
    p.add_argument("--start", required=True, choices=("cold", "warm"))
    p.add_argument("--params", action="append", metavar="FILE",
                   help="plant parameter YAML; repeat for overlays, later wins (default params/plant.yaml)")
    p.add_argument("--trace", metavar="FILE.csv", help="write the per-step trace (states, controls, power flows)")
    p.add_argument("--strategy", default="rule-based", metavar="NAME",
                   help=f"EMS strategy: {', '.join(strategy_names())} (default %(default)s)")
    p.add_argument("--policy", metavar="FILE", help="policy file of the dp-policy strategy (mhems solve --out)")
    p.add_argument("--json", action="store_true")
    add_force_argument(p)
    p.set_defaults(func=_cmd_simulate)
    p = sub.add_parser("route", help="the route of a cycle: stops, segment speeds, typical rates (preview map)")
    p.add_argument("cycle", metavar="CYCLE", help="cycle name (file stem in cycles/) or CSV path")
    p.add_argument("--json", action="store_true")
    p.add_argument("--out", metavar="FILE.json", help="write the route JSON (for --preview route --route FILE)")
    p.add_argument("--zone-length-m", type=bounded_float("MAX_ZONE_LENGTH_M", 0.0, MAX_ZONE_LENGTH_M),
                   metavar="M", default=ZONE_LENGTH_M,
                   help="shortest speed zone [m]: zones start at the trace's speed changes and are at least "
                        "M metres long, 0: one speed per segment (default %(default)s, as --preview route "
                        "draws the map)")
    p.set_defaults(func=_cmd_route)
    p = sub.add_parser("demo", help="the quick-start demo on built-in defaults")
    p.add_argument("--cycle", default="nedc")
    p.add_argument("--params", help="plant parameter YAML")
    p.set_defaults(func=_cmd_demo)
    for name, hlp in (("solve", "DP-optimal policy for a cycle and setting"),
                      ("paper", "reproduce the paper's Section VI"),
                      ("converge", "grid convergence of the DP, Richardson extrapolation"),
                      ("tradeoff", "fuel against engine starts over a range of comfort constraints"),
                      ("identify", "fit the thermal coefficients to rig data (paper Sec. II.D)"),
                      ("sweep", "design-space sweep of DP solves on Dask (resumable)"),
                      ("train", "train a causal EMS (stochastic DP or adaptive ECMS) on a set of cycles"),
                      ("evaluate", "run a causal EMS on any cycle beside the DP optimum"),
                      ("preview", "the SDP with a perfect preview of H seconds: what foresight is worth"),
                      ("causal", "leave-one-cycle-out table of the causal EMS"),
                      ("bag", "MCAP bag tools: info, play, export, plot"),
                      ("emulate", "closed-loop emulation over ROS 2"),
                      ("policy", "swap the policy of a running emulation"),
                      ("live", "serve a running emulation to Foxglove over WebSocket")):
        sub.add_parser(name, help=hlp, add_help=False)
    document(ap)  # the limits in --help
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

    def run() -> int:
        if argv and argv[0] in OFFLINE_COMMANDS:
            return _offline_main(argv[0], argv[1:])
        if argv and argv[0] == "bag":
            from mhems_app.bag_cli import main as bag_main

            return bag_main(argv[1:])
        if argv and argv[0] in ROS_COMMANDS:
            from mhems_ros.cli import main as ros_main

            return ros_main(argv)
        args = parse(build_parser(), argv)  # a usage error: its exit code (2), one line printed
        if isinstance(args, int):
            return args
        return args.func(args)

    return guard(run)  # the one guard (mhems.cli_support): bad input is exit 2 and one line


if __name__ == "__main__":
    sys.exit(main())
