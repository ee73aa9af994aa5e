"""``mhems bag ...``: the ROS-free commands of ``mhems.bag.cli`` (info, export, plot,
recover) plus those that start or call ROS nodes: ``play`` (the bag player node) and
``pause`` / ``resume`` (its service, through ``mhems_ros.cli``).

``main(argv)`` returns the exit code: 0 on success, 2 on a usage error or a bad input
(missing or corrupt file, unknown topic), with one line on stderr naming the culprit.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

from mhems.bag import cli as bag_cli
from mhems.bag.errors import BagError
from mhems.limits import (MAX_BAG_RATE, MAX_DOMAIN_ID, MAX_TIMEOUT_S, MIN_BAG_RATE, bounded_float, bounded_int,
                          document)

__all__ = ["build_parser", "main"]


def build_parser(prog: str = "mhems bag") -> argparse.ArgumentParser:
    """The argument parser of ``mhems bag``."""
    parser, sub = bag_cli.build_parser(prog)
    p = sub.add_parser("play", help="republish a bag onto its topics (ROS 2 node)")
    p.add_argument("file", type=Path)
    p.add_argument("--rate", type=bounded_float("MAX_BAG_RATE", MIN_BAG_RATE, MAX_BAG_RATE), default=1.0,
                   help="speed factor (default %(default)s)")
    p.add_argument("--loop", action="store_true", help="start again at the end")
    p.add_argument("--topics", nargs="+", metavar="TOPIC", help="only these topics")
    p.add_argument("--clock", action="store_true", help="publish /clock from the log times")
    p.add_argument("--start-paused", action="store_true",
                   help="hold before the first message until `mhems bag resume`")
    for name, hlp in (("pause", "pause a running `mhems bag play`"), ("resume", "resume a paused `mhems bag play`")):
        p = sub.add_parser(name, help=hlp)
        p.add_argument("--domain-id", type=bounded_int("MAX_DOMAIN_ID", 0, MAX_DOMAIN_ID),
                       help="ROS_DOMAIN_ID of the player (default: the environment's)")
        p.add_argument("--timeout", type=bounded_float("MAX_TIMEOUT_S", 0.0, MAX_TIMEOUT_S, lo_open=True), default=10.0,
                       help="wait this long for the player [s]")
    document(parser)  # the limits in --help
    return parser


def _play(args: argparse.Namespace) -> int:
    from mhems.bag.reader import topics_and_types
    from mhems.bag.check import verify_bag
    from mhems_ros.launch.commands import player_command

    if args.rate <= 0:
        raise BagError(f"--rate must be > 0, got {args.rate}")
    available = topics_and_types(args.file)  # checks the file before starting ROS
    verify_bag(args.file)  # every chunk, so a bad one stops us before anything is published
    if args.topics:
        missing = [t for t in args.topics if t not in available]
        if missing:
            raise BagError(
                f"{args.file}: topic {', '.join(missing)} not in the bag (topics: "
                f"{', '.join(sorted(available))})"
            )
    env = os.environ.copy()
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    proc = subprocess.Popen(
        player_command(args.file.resolve(), args.rate, args.loop, args.topics, args.clock, args.start_paused),
        env=env,
    )

    def forward(signum: int, _frame: object) -> None:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)

    # explicit handlers (not KeyboardInterrupt): SIGINT may be ignored by inheritance
    # in a background job, and SIGTERM has no Python default
    old = {sig: signal.signal(sig, forward) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        return proc.wait()
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _set_paused(args: argparse.Namespace) -> int:
    """``mhems bag pause|resume``: the service call of ``mhems_ros.cli``."""
    from mhems_ros.cli import main as ros_main

    cmd = ["bag", args.command, "--timeout", repr(args.timeout)]
    if args.domain_id is not None:
        cmd += ["--domain-id", str(args.domain_id)]
    return ros_main(cmd)


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``mhems bag`` with ``argv`` (without the ``mhems bag`` words); returns the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # usage error or --help
        return int(exc.code or 0) if not isinstance(exc.code, str) else bag_cli.EXIT_ERROR
    if args.command in bag_cli.COMMANDS:
        return bag_cli.run(args)
    try:
        return _play(args) if args.command == "play" else _set_paused(args)
    except BagError as exc:
        print(f"mhems bag {args.command}: error: {exc}", file=sys.stderr)
        return bag_cli.EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
