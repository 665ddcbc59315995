"""`sopra monitor`: live telemetry in the terminal, from this or another machine."""

from __future__ import annotations

import argparse
import json
import threading
import time

from hw.session import DEFAULT_ENDPOINT
from webapp.cli.common import UsageError, add_common, add_zenoh_flags, robot_keys, zenoh_settings


def cmd_monitor(args: argparse.Namespace) -> int:
    import signal

    from control.description import load_description
    from control.model import channel_names
    from webapp.monitor import Monitor, render

    description = load_description(args.config)
    keys = robot_keys(args)
    if args.seconds is not None and args.seconds <= 0:
        raise UsageError("--seconds must be > 0")
    monitor = Monitor(zenoh_settings(args), keys, description.n_channels)
    names = channel_names(description)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    monitor.start()
    deadline = None if args.seconds is None else time.monotonic() + args.seconds
    try:
        if args.json:
            stop.wait(args.seconds if args.seconds is not None else 2.0)
            print(json.dumps(monitor.snapshot()))
            return 0
        from rich.live import Live

        with Live(render(monitor.snapshot(), args.robot, names), refresh_per_second=10) as live:
            while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
                stop.wait(0.1)
                live.update(render(monitor.snapshot(), args.robot, names))
    except KeyboardInterrupt:
        pass
    finally:
        monitor.close()
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "monitor",
        help="live telemetry in the terminal (this or another machine)",
        description="Shows the server's telemetry and events and the bridges' mocap frames "
        "and valve state, with their rates and ages. From another machine: "
        "--zenoh-connect tcp/HOST:7447.",
    )
    add_common(p)
    add_zenoh_flags(p, connect=DEFAULT_ENDPOINT, listen=None)
    p.add_argument("--seconds", type=float, default=None, metavar="S", help="stop after S s")
    p.add_argument(
        "--json", action="store_true", help="print one snapshot (after --seconds, default 2 s)"
    )
    p.set_defaults(func=cmd_monitor)
