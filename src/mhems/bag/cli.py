"""``mhems bag ...``: info, export, plot, play and recover MCAP bags.

``main(argv)`` returns the exit code: 0 on success, 2 on a usage error or a bad input
(missing or corrupt file, unknown topic), with one line on stderr naming the culprit.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

from mhems.bag.errors import BagError

__all__ = ["build_parser", "main", "player_command"]

EXIT_OK = 0
EXIT_ERROR = 2


def build_parser(prog: str = "mhems bag") -> argparse.ArgumentParser:
    """The argument parser of ``mhems bag``."""
    parser = argparse.ArgumentParser(prog=prog, description="Inspect, export, plot and replay MCAP bags.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("info", help="duration, topics, counts, schemas, metadata, policy swaps")
    p.add_argument("file", type=Path, help="the .mcap file")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")

    p = sub.add_parser("export", help="one topic to CSV (one column per scalar field)")
    p.add_argument("file", type=Path)
    p.add_argument("--topic", required=True, help="topic to export, e.g. /mhems/state")
    p.add_argument("--csv", required=True, type=Path, help="output CSV file")

    p = sub.add_parser("plot", help="PNG of v, phi, sigma, E_r, theta_p and fuel (PlantState)")
    p.add_argument("file", type=Path)
    p.add_argument("--out", required=True, type=Path, help="output PNG file")
    p.add_argument("--topic", default="/mhems/state", help="PlantState topic (default %(default)s)")

    p = sub.add_parser("play", help="republish a bag onto its topics (ROS 2 node)")
    p.add_argument("file", type=Path)
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (default %(default)s)")
    p.add_argument("--loop", action="store_true", help="start again at the end")
    p.add_argument("--topics", nargs="+", metavar="TOPIC", help="only these topics")
    p.add_argument("--clock", action="store_true", help="publish /clock from the log times")
    p.add_argument("--start-paused", action="store_true",
                   help="hold before the first message until `mhems bag resume`")

    for name, hlp in (("pause", "pause a running `mhems bag play`"), ("resume", "resume a paused `mhems bag play`")):
        p = sub.add_parser(name, help=hlp)
        p.add_argument("--domain-id", type=int, help="ROS_DOMAIN_ID of the player (default: the environment's)")
        p.add_argument("--timeout", type=float, default=10.0, help="wait this long for the player [s]")

    p = sub.add_parser("recover", help="salvage the good chunks of a truncated or damaged bag")
    p.add_argument("file", type=Path)
    p.add_argument("--out", type=Path, help="repaired file (default FILE.recovered.mcap)")
    return parser


def player_command(file: Path, rate: float, loop: bool, topics: Sequence[str] | None, clock: bool,
                   start_paused: bool = False) -> list[str]:
    """Command line of the bag player node for these options."""
    flag = lambda b: "true" if b else "false"  # noqa: E731
    cmd = [
        sys.executable, "-m", "mhems_ros.bag_player_node", "--ros-args",
        "-p", f"bag:={file}",
        "-p", f"rate:={float(rate)!r}",
        "-p", f"loop:={flag(loop)}",
        "-p", f"publish_clock:={flag(clock)}",
        "-p", f"start_paused:={flag(start_paused)}",
    ]
    if topics:
        cmd += ["-p", "topics:=[" + ",".join(json.dumps(t) for t in topics) + "]"]
    return cmd


def _play(args: argparse.Namespace) -> int:
    from mhems.bag.reader import topics_and_types
    from mhems.bag.verify import verify_bag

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
    """``mhems bag pause|resume``: the service call runs in ``mhems_ros.cli`` (rclpy)."""
    cmd = [sys.executable, "-m", "mhems_ros.cli", "bag", args.command, "--timeout", repr(args.timeout)]
    if args.domain_id is not None:
        cmd += ["--domain-id", str(args.domain_id)]
    return subprocess.call(cmd)


def _default_recovered(path: Path) -> Path:
    return path.with_name(f"{path.stem}.recovered{path.suffix or '.mcap'}")


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``mhems bag`` with ``argv`` (without the ``mhems bag`` words); returns the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # usage error or --help
        return int(exc.code or 0) if not isinstance(exc.code, str) else EXIT_ERROR
    try:
        if args.command == "info":
            from mhems.bag.info import bag_info, format_info

            info = bag_info(args.file)
            print(json.dumps(info, indent=2) if args.json else format_info(info))
        elif args.command == "export":
            from mhems.bag.export import export_csv

            rows = export_csv(args.file, args.topic, args.csv)
            print(f"wrote {rows} rows of {args.topic} to {args.csv}")
        elif args.command == "plot":
            from mhems.bag.plot import plot_run

            n = plot_run(args.file, args.out, topic=args.topic)
            print(f"plotted {n} messages of {args.topic} to {args.out}")
        elif args.command == "play":
            return _play(args)
        elif args.command in ("pause", "resume"):
            return _set_paused(args)
        elif args.command == "recover":
            from mhems.bag.recover import recover

            out = args.out or _default_recovered(args.file)
            report = recover(args.file, out)
            state = "file was complete" if report.complete else f"stopped at: {report.reason}"
            dropped = report.describe_dropped()
            print(
                f"recovered {report.messages} messages ({report.chunks} good chunks, "
                f"{len(report.dropped)} bad record{'' if len(report.dropped) == 1 else 's'} dropped, "
                f"{report.dropped_bytes} bytes not used; {state}) to {out}"
            )
            for line in dropped:
                print(f"  dropped {line}")
    except BagError as exc:
        print(f"mhems bag {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except BrokenPipeError:  # e.g. `mhems bag info x --json | head`
        return EXIT_OK
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
