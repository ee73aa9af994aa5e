"""The ROS-free part of ``mhems bag``: info, export, plot and recover MCAP bags.

``add_commands(sub)`` adds these subcommands to an argparse subparsers object and
``run(args)`` executes one; ``main(argv)`` is ``mhems bag`` without the ROS commands (play,
pause, resume: ``mhems_app.bag_cli`` adds them, since they start or call ROS nodes). Exit code
0 on success, 2 on a usage error or a bad input (missing or corrupt file, unknown topic), with
one line on stderr naming the culprit.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from mhems import strict_json
from mhems.bag.errors import BagError
from mhems.errors import OutputError
from mhems.outputs import add_force_argument, check_output
from mhems.names import TOPIC_STATE

__all__ = ["COMMANDS", "add_commands", "build_parser", "main", "run"]

#: The subcommands this module runs.
COMMANDS = ("info", "export", "plot", "recover")

#: The first columns of every CSV ``mhems bag export`` writes (mhems.bag.export).
EXPORT_HEADER = "log_time_s,publish_time_s"

EXIT_OK = 0
EXIT_ERROR = 2


def add_commands(sub) -> None:
    """Add info, export, plot and recover to the subparsers object ``sub``."""
    p = sub.add_parser("info", help="duration, topics, counts, schemas, metadata, policy swaps")
    p.add_argument("file", type=Path, help="the .mcap file")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")

    p = sub.add_parser("export", help="one topic to CSV (one column per scalar field)")
    p.add_argument("file", type=Path)
    p.add_argument("--topic", required=True, help="topic to export, e.g. /mhems/state")
    p.add_argument("--csv", required=True, type=Path, help="output CSV file")
    add_force_argument(p)

    p = sub.add_parser("plot", help="PNG of v, phi, sigma, E_r, theta_p and fuel (PlantState)")
    p.add_argument("file", type=Path)
    p.add_argument("--out", required=True, type=Path, help="output PNG file")
    p.add_argument("--topic", default=TOPIC_STATE, help="PlantState topic (default %(default)s)")
    add_force_argument(p)

    p = sub.add_parser("recover", help="salvage the good chunks of a truncated or damaged bag")
    p.add_argument("file", type=Path)
    p.add_argument("--out", type=Path, help="repaired file (default FILE.recovered.mcap)")
    add_force_argument(p)


def build_parser(prog: str = "mhems bag") -> tuple[argparse.ArgumentParser, object]:
    """The argument parser of the ROS-free ``mhems bag`` commands, and its subparsers object
    (to add more commands to)."""
    parser = argparse.ArgumentParser(prog=prog, description="Inspect, export, plot, recover and replay MCAP bags.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add_commands(sub)
    return parser, sub


def _default_recovered(path: Path) -> Path:
    return path.with_name(f"{path.stem}.recovered{path.suffix or '.mcap'}")


def run(args: argparse.Namespace) -> int:
    """Execute one of ``COMMANDS``; returns the exit code (BagError becomes exit 2, one line)."""
    try:
        if args.command == "info":
            from mhems.bag.info import bag_info, format_info

            info = bag_info(args.file)
            print(strict_json.dumps(info, indent=2) if args.json else format_info(info))
        elif args.command == "export":
            from mhems.bag.export import export_csv

            check_output(args.csv, kind="csv", what="--csv", inputs=[args.file], force=args.force,
                         header=EXPORT_HEADER)
            rows = export_csv(args.file, args.topic, args.csv)
            print(f"wrote {rows} rows of {args.topic} to {args.csv}")
        elif args.command == "plot":
            from mhems.bag.plot import plot_run

            check_output(args.out, kind="png", inputs=[args.file], force=args.force)
            n = plot_run(args.file, args.out, topic=args.topic)
            print(f"plotted {n} messages of {args.topic} to {args.out}")
        elif args.command == "recover":
            from mhems.bag.recover import recover

            out = args.out or _default_recovered(args.file)
            check_output(out, kind="bag", inputs=[args.file], force=args.force)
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
        else:
            raise ValueError(f"not a command of mhems.bag.cli: {args.command}")  # programming error
    except (BagError, OutputError) as exc:
        print(f"mhems bag {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except BrokenPipeError:  # e.g. `mhems bag info x --json | head`
        return EXIT_OK
    return EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    """``mhems bag info|export|plot|recover`` with ``argv`` (without the ``mhems bag`` words)."""
    parser, _ = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # usage error or --help
        return int(exc.code or 0) if not isinstance(exc.code, str) else EXIT_ERROR
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
