"""The ``mhems`` command line.

Subcommands: ``cycles``, ``simulate``, ``demo`` (here); ``solve``, ``paper``, ``converge``,
``tradeoff`` (offline DP, ``mhems_offline.cli``); ``identify`` (thermal coefficients from rig data,
``mhems_offline.identify_cli``); ``bag`` (``mhems.bag.cli``); ``emulate``, ``policy`` (ROS 2 loop,
``mhems_ros.cli``, started as its own interpreter so that this library never imports rclpy).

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


def baseline(cycle: str, powertrain: str, start: str, params_file: str | Sequence[str] | None = None,
             trace_csv: str | os.PathLike | None = None) -> dict:
    """Forward simulation of the rule-based baseline; the summary of ``mhems simulate --json``.

    ``params_file`` may be a list (a plant file and overlays, later wins); ``trace_csv``
    receives the per-step trace (``mhems.simulate.write_trace_csv``).
    """
    from mhems.cycles import load_cycle
    from mhems.params import load_plant_params
    from mhems.settings import get_setting
    from mhems.simulate import simulate, write_trace_csv
    from mhems.strategy import RuleBased

    setting = get_setting(f"{powertrain}-{start}")
    params = setting.plant(load_plant_params(params_file))
    c = load_cycle(cycle)
    tr = simulate(c, params, setting.initial_state(params), RuleBased(params))
    out = {"setting": setting.name, "powertrain": powertrain, "start": start,
           "strategy": "rule-based" if powertrain == "hybrid" else "engine driving (mode 3)",
           **tr.summary(), "params_sha256": params.sha256, "cycle_sha256": c.sha256}
    if trace_csv is not None:
        out["trace_file"] = str(write_trace_csv(trace_csv, tr))
    return out


def _cmd_simulate(args: argparse.Namespace) -> int:
    out = baseline(args.cycle, args.powertrain, args.start, args.params, args.trace)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        w = out["warmup_s"]
        print(f"{out['cycle']} {out['setting']} ({out['strategy']}): {out['fuel_g']:.1f} g, "
              f"{out['fuel_l_per_100km']:.3f} l/100 km over {out['distance_km']:.3f} km, "
              f"warm-up {'never' if w is None else f'{w:.0f} s'}, infeasible steps {out['infeasible_steps']}")
        if "trace_file" in out:
            print(f"wrote {out['trace_file']}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from mhems.demo import run_demo

    return run_demo(args)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mhems", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("cycles", help="list the drive cycles with their statistics")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_cycles)
    p = sub.add_parser("simulate", help="forward simulation of a rule-based baseline")
    p.add_argument("--cycle", required=True, help="cycle name (file stem in cycles/) or CSV path")
    p.add_argument("--powertrain", required=True, choices=("conventional", "hybrid"))
    p.add_argument("--start", required=True, choices=("cold", "warm"))
    p.add_argument("--params", action="append", metavar="FILE",
                   help="plant parameter YAML; repeat for overlays, later wins (default params/plant.yaml)")
    p.add_argument("--trace", metavar="FILE.csv", help="write the per-step trace (states, controls, power flows)")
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
            from mhems.bag.cli import main as bag_main

            return bag_main(argv[1:])
        if argv and argv[0] in ROS_COMMANDS:
            sys.stdout.flush()
            os.execv(sys.executable, [sys.executable, "-m", "mhems_ros.cli", *argv])
        args = build_parser().parse_args(argv)
        return args.func(args)
    except MhemsError as exc:
        print(f"mhems: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mhems: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
