"""``mhems emulate``, ``mhems policy`` and ``mhems bag pause|resume``: the ROS 2 side of the
``mhems`` command line.

The application (``mhems_app.cli``, ``mhems_app.bag_cli``) calls ``main(argv)`` for them;
``python -m mhems_ros.cli <argv>`` works too.

    mhems emulate --cycle NAME --setting SETTING [--strategy NAME] [--policy FILE]
                  --clock lockstep|realtime [--rtf X] [--params FILE] [--json] [--domain-id N]
                  [--record FILE | --no-record] [--replay BAG] [--run-id ID] [--max-misses N]
                  [--speed-noise SIGMA --seed N] [--preview NAME [--horizon S] [--preview-seed N]
                  [--preview-sigma-kmh X] [--route FILE.json]]
    mhems policy load [--strategy NAME] [--policy FILE] [--domain-id N] [--run-id ID] [--timeout S]
    mhems bag pause|resume [--domain-id N] [--timeout S]   (here: bag pause|resume)
    mhems live --run-id ID [--port PORT] [--host HOST] [--domain-id N]
    (mhems emulate ... --live [HOST:]PORT serves the run to Foxglove, see mhems_ros.transport.live)

Exit codes: 0 ok, 1 a node failed or the run did not finish (``emulate``) / the policy was
refused (``policy load``), 2 bad input (one line on stderr naming it), 130 interrupted.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any, Sequence

from mhems import strict_json
from mhems import limits as L
from mhems.limits import bounded_float, bounded_int, document
from mhems.errors import MhemsError

_ROLES = ("player", "plant", "ems", "recorder", "live")


def _node_param(text: str) -> tuple[str, str, Any]:
    """``NODE.NAME=VALUE`` (VALUE parsed as YAML, as ``-p`` would) for ``--set``."""
    import yaml

    key, sep, value = text.partition("=")
    node, dot, name = key.partition(".")
    if not sep or not dot or not name or node not in _ROLES:
        raise argparse.ArgumentTypeError(
            f"expected NODE.NAME=VALUE with NODE one of {', '.join(_ROLES)}, got {text!r}")
    try:
        parsed = yaml.safe_load(value) if value else ""
    except yaml.YAMLError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: value is not valid YAML: {exc}") from None
    return node, name, parsed


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mhems", description="closed-loop emulation over ROS 2")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    e = sub.add_parser("emulate", help="run player, plant and EMS as ROS 2 nodes over a cycle",
                       description="Run the cycle player, the plant simulator and the EMS controller as "
                                   "separate ROS 2 processes over a cycle and print the summary.")
    src = e.add_mutually_exclusive_group(required=True)
    src.add_argument("--cycle", help="cycle name (cycles/) or CSV path")
    src.add_argument("--replay", metavar="BAG", help="take the reference from a recorded MCAP bag")
    e.add_argument("--setting", required=True, help="setting of params/settings.yaml, e.g. hybrid-cold")
    from mhems.strategies import strategy_names

    e.add_argument("--strategy", default="dp-policy", metavar="NAME",
                   help=f"EMS strategy: {', '.join(strategy_names())} (default %(default)s)")
    e.add_argument("--policy", help="the strategy's file: a policy (mhems solve) for dp-policy, a strategy file "
                                    "(mhems train), a thresholds YAML for rule-based (default params/strategies.yaml)")
    e.add_argument("--speed-noise", type=bounded_float("MAX_SPEED_NOISE_M_S", 0.0, L.MAX_SPEED_NOISE_M_S), default=0.0, metavar="SIGMA", dest="speed_noise",
                   help="driver speed error [m/s]: the player's reference deviates from the cycle by a seeded "
                        "first-order error of this standard deviation (default 0)")
    e.add_argument("--seed", type=bounded_int("MAX_SEED", 0, L.MAX_SEED), default=0, help="seed of --speed-noise (default 0)")
    from mhems.preview import provider_names

    e.add_argument("--preview", metavar="NAME",
                   help=f"route preview the player publishes on /mhems/preview: {', '.join(provider_names())} "
                        f"(needed by --strategy mpc; with another strategy it is only recorded; markov forecasts "
                        f"with the chain of --policy)")
    e.add_argument("--horizon", type=bounded_float("MAX_HORIZON_S", 0.0, L.MAX_HORIZON_S, lo_open=True), metavar="S",
                   help="preview horizon [s], a whole number of steps (default 15; a replay: the bag's)")
    e.add_argument("--preview-seed", type=bounded_int("MAX_SEED", 0, L.MAX_SEED), metavar="N", help="seed of the noisy preview")
    e.add_argument("--preview-sigma-kmh", type=bounded_float("MAX_PREVIEW_SIGMA_KMH", 0.0, L.MAX_PREVIEW_SIGMA_KMH), metavar="X",
                   help="noisy preview: error standard deviation at 15 s of look-ahead [km/h]")
    e.add_argument("--route", metavar="FILE.json", help="route preview: the route (mhems route --out; "
                                                        "default: extracted from the cycle)")
    e.add_argument("--lookup", choices=("lookahead", "nearest"), default="lookahead",
                   help="EMS rule: the feasible control of least stage cost + cost-to-go at the actual state "
                        "(default), or the control map at the nearest grid point")
    e.add_argument("--clock", required=True, choices=("lockstep", "realtime"))
    e.add_argument("--rtf", type=bounded_float("MAX_RTF", L.MIN_RTF, L.MAX_RTF), help="real-time factor for --clock realtime (default: params/nodes.yaml)")
    e.add_argument("--params", help="plant parameter YAML (default params/plant.yaml)")
    e.add_argument("--nodes-params", dest="nodes_file", help="node defaults YAML (default params/nodes.yaml)")
    e.add_argument("--json", action="store_true", help="print the summary as JSON")
    e.add_argument("--domain-id", type=bounded_int("MAX_DOMAIN_ID", 0, L.MAX_DOMAIN_ID), help="ROS_DOMAIN_ID of the run (default: the environment's)")
    e.add_argument("--run-id", help="the run's id: its nodes, topics and services live under /mhems/RUN_ID "
                                    "(default: a fresh random id; runs in one domain never mix)")
    e.add_argument("--max-misses", type=bounded_int("MAX_MISSES", 0, L.MAX_MISSES), help="exit 1 if the run has more deadline misses than this "
                                                  "(default: realtime.max_deadline_misses of params/nodes.yaml, 0)")
    rec = e.add_mutually_exclusive_group()
    rec.add_argument("--record", metavar="FILE", help="record the run to this MCAP file "
                                                      "(default: bags/<timestamp>_<cycle>_<setting>.mcap)")
    rec.add_argument("--no-record", action="store_true", help="do not record")
    e.add_argument("--live", nargs="?", const="127.0.0.1:8765", metavar="[HOST:]PORT",
                   help="serve the run to Foxglove over WebSocket (default 127.0.0.1:8765; PORT 0: a free one, "
                        "printed; a HOST other than the loopback, e.g. 0.0.0.0, exposes the run to the network)")
    e.add_argument("--timeout", type=bounded_float("MAX_TIMEOUT_S", 0.0, L.MAX_TIMEOUT_S, lo_open=True), dest="timeout_s", help="give up after this many seconds")
    e.add_argument("--log-dir", help="keep the node logs here (default: a temporary dir, kept on failure)")
    e.add_argument("--force", action="store_true",
                   help="replace an existing --record file that is not a bag (never an input, never through a link)")
    e.add_argument("--log-level", choices=("debug", "info", "warn", "error", "fatal"),
                   help="ROS log level of the nodes")
    e.add_argument("--set", dest="node_params", action="append", default=[], type=_node_param,
                   metavar="NODE.NAME=VALUE", help="extra ROS parameter of a node, e.g. ems.delay_ms=20 "
                                                   "or plant.command_timeout_s=0.5 (repeatable)")
    e.set_defaults(func=_cmd_emulate)
    p = sub.add_parser("policy", help="policy of a running emulation")
    psub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    pl = psub.add_parser("load", help="validate a policy / strategy file and swap it in at the next step")
    pl.add_argument("--policy", default="", help="the file (a policy, a strategy file, a thresholds YAML; "
                                                 "empty for rule-based: params/strategies.yaml)")
    pl.add_argument("--strategy", default="", metavar="NAME",
                    help="swap to this strategy of the registry (default: the running one)")
    pl.add_argument("--domain-id", type=bounded_int("MAX_DOMAIN_ID", 0, L.MAX_DOMAIN_ID), help="ROS_DOMAIN_ID of the emulation")
    pl.add_argument("--run-id", help="the emulation's run id (default: the only one running in the domain)")
    pl.add_argument("--timeout", type=bounded_float("MAX_TIMEOUT_S", 0.0, L.MAX_TIMEOUT_S, lo_open=True), default=10.0, help="wait this long for the EMS [s]")
    pl.add_argument("--json", action="store_true")
    pl.set_defaults(func=_cmd_policy_load)
    from mhems_ros.transport.live import add_live_arguments

    lv = sub.add_parser("live", help="serve a running emulation to Foxglove over WebSocket",
                        description="Attach the live bridge (Foxglove WebSocket, foxglove.sdk.v1) to a run "
                                    "that is already going; Ctrl-C ends it, the run goes on.")
    add_live_arguments(lv)
    lv.set_defaults(func=_cmd_live)
    b = sub.add_parser("bag", help="control a running bag player (mhems bag play)")
    bsub = b.add_subparsers(dest="action", required=True, metavar="ACTION")
    for action in ("pause", "resume"):
        ba = bsub.add_parser(action, help=f"{action} the bag player")
        ba.add_argument("--domain-id", type=bounded_int("MAX_DOMAIN_ID", 0, L.MAX_DOMAIN_ID), help="ROS_DOMAIN_ID of the player")
        ba.add_argument("--timeout", type=bounded_float("MAX_TIMEOUT_S", 0.0, L.MAX_TIMEOUT_S, lo_open=True), default=10.0, help="wait this long for the player [s]")
        ba.set_defaults(func=_cmd_bag_set_paused)
    document(ap)
    return ap


def _cmd_emulate(args: argparse.Namespace) -> int:
    from mhems_ros.launch.launcher import EmulationRequest, Launcher, format_summary

    node_params: dict[str, dict[str, Any]] = {}
    for node, name, value in args.node_params:
        node_params.setdefault(node, {})[name] = value
    req = EmulationRequest(
        setting=args.setting, policy=args.policy, clock=args.clock, cycle=args.cycle, replay=args.replay,
        rtf=args.rtf, params=args.params, nodes_file=args.nodes_file, domain_id=args.domain_id,
        record=args.record, no_record=args.no_record, timeout_s=args.timeout_s, log_dir=args.log_dir,
        log_level=args.log_level, lookup=args.lookup, run_id=args.run_id, max_misses=args.max_misses,
        node_params=node_params, strategy=args.strategy, speed_noise_m_s=args.speed_noise,
        speed_noise_seed=args.seed, force=args.force, preview=args.preview, horizon_s=args.horizon,
        preview_seed=args.preview_seed, preview_sigma_kmh=args.preview_sigma_kmh, route_file=args.route,
        live=args.live)
    launcher = Launcher(req)  # validates: raises MhemsError (exit 2)
    summary = launcher.run()
    if launcher.config.live_port is not None:
        summary["live_port"] = launcher.config.live_port
    if args.json:
        print(strict_json.dumps(summary, indent=2))
    else:
        print(format_summary(summary))
    return int(summary["exit_code"])


def _cmd_live(args: argparse.Namespace) -> int:
    """``mhems live``: the bridge in the foreground, attached to a run already going, until Ctrl-C."""
    from mhems_ros.transport import network
    from mhems_ros.errors import LaunchError
    from mhems_ros.transport.live import bridge_ros_args, parse_live_address, resolve_port

    host, port = parse_live_address(f"{args.host}:{args.port}", option="--host:--port")
    port = resolve_port(host, port, option="--host:--port")  # 0: a free one, printed below
    ros_args = bridge_ros_args(args.run_id, host, port)
    network.network()  # a bad MHEMS_NETWORK is an error now
    if args.domain_id is not None:
        if not 0 <= args.domain_id <= 232:
            raise LaunchError(f"--domain-id: must be in 0..232, got {args.domain_id}")
        os.environ["ROS_DOMAIN_ID"] = str(args.domain_id)
    from mhems_ros.nodes.live_bridge import main as bridge_main

    print(f"mhems live: run {args.run_id} on ws://{host}:{port} "
          f"(Foxglove: Open connection > Foxglove WebSocket)", file=sys.stderr, flush=True)
    return bridge_main(ros_args)


def _cmd_policy_load(args: argparse.Namespace) -> int:
    from mhems_ros.launch.policy_client import request_policy_load

    if not args.policy and not args.strategy:
        raise MhemsError("policy load: give --policy FILE, --strategy NAME or both")
    if args.strategy:
        from mhems.strategies import check_name

        check_name(args.strategy)
    r = request_policy_load(args.policy, domain_id=args.domain_id, timeout_s=args.timeout, run_id=args.run_id,
                            strategy=args.strategy)
    if args.json:
        print(strict_json.dumps(r.__dict__, indent=2))
    elif r.success:
        print(f"{r.strategy or 'policy'} {r.path or '(defaults)'} (sha256 {r.policy_sha256[:12]}) accepted: "
              f"takes effect at step {r.effective_step}")
    else:
        print(f"{r.strategy or 'policy'} {r.path or '(defaults)'} refused: {r.message}", file=sys.stderr)
    return 0 if r.success else 1


def _cmd_bag_set_paused(args: argparse.Namespace) -> int:
    from mhems_interfaces.srv import SetPaused
    from mhems_ros.nodes.bag_player import SET_PAUSED_SERVICE
    from mhems_ros.transport.service_client import call_service

    r = call_service(SetPaused, SET_PAUSED_SERVICE, SetPaused.Request(paused=args.action == "pause"),
                     node_name="mhems_bag_client", server="bag player (mhems bag play)",
                     domain_id=args.domain_id, timeout_s=args.timeout)
    print(f"bag player {'paused' if r.paused else 'playing'}, {r.published} messages published")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    from mhems_ros.transport.process import dump_stacks_on_sigusr1

    dump_stacks_on_sigusr1()  # a hung run: ``kill -USR1`` it for its stacks
    argv = list(sys.argv[1:] if argv is None else argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a usage error (2, its one line already printed)
        return int(exc.code or 0)
    try:
        return args.func(args)
    except MhemsError as exc:
        print(f"mhems {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"mhems {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
