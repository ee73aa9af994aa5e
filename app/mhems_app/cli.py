"""The ``mhems`` command line (the application layer: it may import every package below it).

Subcommands: ``cycles``, ``simulate``, ``demo`` (here); ``solve``, ``paper``, ``converge``,
``identify``, ``sweep``, ``tradeoff``, ``train``, ``evaluate``, ``preview``, ``causal`` (offline,
``OFFLINE_COMMANDS``); ``bag`` (``mhems_app.bag_cli``); ``emulate``,
``policy`` (ROS 2 loop, ``mhems_ros.cli``, imported only when one of them runs: the other
commands start without rclpy).

Bad input ends with exit code 2 and one line on stderr naming the culprit.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Sequence

from mhems.errors import MhemsError

ROS_COMMANDS = ("emulate", "policy")
#: Subcommands of the offline package: name -> "module:function" (the function takes argv).
OFFLINE_COMMANDS = {
    "solve": "mhems_offline.cli:solve_main",
    "paper": "mhems_offline.cli:paper_main",
    "converge": "mhems_offline.cli:converge_main",
    "tradeoff": "mhems_offline.cli:tradeoff_main",
    "identify": "mhems_offline.identify_cli:main",
    "sweep": "mhems_offline.sweep_cli:sweep_main",
    "train": "mhems_offline.causal_cli:train_main",
    "evaluate": "mhems_offline.causal_cli:evaluate_main",
    "preview": "mhems_offline.causal_cli:preview_main",
    "causal": "mhems_offline.causal_cli:causal_main",
}


def _cmd_cycles(args: argparse.Namespace) -> int:
    from mhems.cycles import MISSING, available_cycles, load_cycle

    rows = [load_cycle(n).stats() for n in available_cycles()]
    if args.json:
        print(json.dumps({"cycles": rows, "missing": [{"name": k, "reason": v} for k, v in MISSING.items()]},
                         indent=2))
        return 0
    print(f"{'cycle':<28}{'duration_s':>11}{'distance_km':>13}{'v_max_kmh':>11}{'v_mean_kmh':>12}")
    for r in rows:
        print(f"{r['name']:<28}{r['duration_s']:>11.0f}{r['distance_km']:>13.4f}{r['v_max_kmh']:>11.1f}"
              f"{r['v_mean_kmh']:>12.2f}")
    for k, v in MISSING.items():
        print(f"{k:<28}  not available: {v}")
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    from mhems.baseline import baseline

    out = baseline(args.cycle, args.powertrain, args.start, args.params, args.trace, strategy=args.strategy,
                   policy=args.policy)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        w = out["warmup_s"]
        per_100km = out["fuel_l_per_100km"]  # None for a cycle that does not move
        print(f"{out['cycle']} {out['setting']} ({out['strategy']}): {out['fuel_g']:.1f} g, "
              f"{'-' if per_100km is None else f'{per_100km:.3f}'} l/100 km over {out['distance_km']:.3f} km, "
              f"warm-up {'never' if w is None else f'{w:.0f} s'}, infeasible steps {out['infeasible_steps']}")
        if "trace_file" in out:
            print(f"wrote {out['trace_file']}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from mhems_app.demo import run_demo

    return run_demo(args)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mhems", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("cycles", help="list the drive cycles with their statistics")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_cycles)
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
    p.set_defaults(func=_cmd_simulate)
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
                      ("policy", "swap the policy of a running emulation")):
        sub.add_parser(name, help=hlp, add_help=False)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    try:
        if argv and argv[0] in OFFLINE_COMMANDS:
            import importlib

            module, func = OFFLINE_COMMANDS[argv[0]].split(":")
            return getattr(importlib.import_module(module), func)(argv[1:])
        if argv and argv[0] == "bag":
            from mhems_app.bag_cli import main as bag_main

            return bag_main(argv[1:])
        if argv and argv[0] in ROS_COMMANDS:
            from mhems_ros.cli import main as ros_main

            return ros_main(argv)
        args = build_parser().parse_args(argv)
        return args.func(args)
    except MhemsError as exc:
        print(f"mhems: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mhems: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `mhems ... --json | head`: the reader left, nothing is wrong
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
