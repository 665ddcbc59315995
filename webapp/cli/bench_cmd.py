"""`sopra bench`: speed figures measured on this machine; `sopra bench soak` the long run."""

from __future__ import annotations

import argparse
import json

from webapp.bench.suite import PARTS
from webapp.cli.common import UsageError, add_common, add_realtime_flag, stderr


def cmd_bench(args: argparse.Namespace) -> int:
    from control import load_robot
    from webapp.bench.suite import PARTS, format_report, run_bench

    if args.what == "soak":
        return cmd_bench_soak(args)
    robot = load_robot(args.config)
    if args.seconds <= 0:
        raise UsageError("--seconds must be > 0")
    only = tuple(args.only) if args.only else PARTS
    if args.isolate_cpu is not None:
        from webapp.core.scheduling import check_isolated_cpu

        try:
            check_isolated_cpu(args.isolate_cpu)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    result = run_bench(
        robot,
        loop_seconds=args.seconds,
        progress=stderr,
        only=only,
        realtime=not args.no_realtime,
        isolate_cpu=args.isolate_cpu,
    )
    print(json.dumps(result) if args.json else format_report(result))
    return 0


def cmd_bench_soak(args: argparse.Namespace) -> int:
    from webapp.bench.soak import bench_soak, format_report

    if not args.minutes > 0:
        raise UsageError("--minutes must be > 0")
    interval = min(30.0, 60.0 * args.minutes / 4)
    result = bench_soak(args.minutes, interval_s=interval, progress=stderr)
    print(json.dumps(result) if args.json else format_report(result))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench",
        help="measure model and loop speed on this machine",
        description="Speed figures measured here and now. `sopra bench soak --minutes N` "
        "instead runs the served system under steady use and reports memory, deadline misses "
        "and latencies over time.",
    )
    add_common(p, json_output=True)
    p.add_argument("what", nargs="?", choices=["soak"], help="soak: the long-run test")
    p.add_argument(
        "--minutes", type=float, default=10.0, metavar="N", help="soak length (default 10)"
    )
    p.add_argument(
        "--seconds",
        type=float,
        default=10.0,
        metavar="S",
        help="control loop run length at 500 Hz (1 kHz runs half of it), and each phase of "
        "the API load (default 10)",
    )
    p.add_argument(
        "--only",
        action="append",
        choices=list(PARTS),
        help="run only these parts (repeatable; default all)",
    )
    add_realtime_flag(p)
    p.add_argument(
        "--isolate-cpu",
        type=int,
        default=None,
        metavar="N",
        help="the served part runs `sopra serve --isolate-cpu N` (see its --help)",
    )
    p.set_defaults(func=cmd_bench)
