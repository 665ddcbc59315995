"""`sopra monitor`: live telemetry in the terminal, from this or another machine."""

from __future__ import annotations

import argparse
import dataclasses
import json
import threading
import time

from hw.session import DEFAULT_ENDPOINT
from webapp.cli.common import UsageError, add_common, add_zenoh_flags, robot_keys, zenoh_settings


def cmd_monitor(args: argparse.Namespace) -> int:
    import signal

    from control.description import load_description
    from control.model import channel_names
    from webapp.monitor import RobotsMonitor, render_robots

    description = load_description(args.config)
    if args.robot is not None:
        robot_keys(args)  # a bad id: exit 2
    if args.seconds is not None and args.seconds <= 0:
        raise UsageError("--seconds must be > 0")
    if args.interval <= 0:
        raise UsageError("--interval must be > 0")
    settings = zenoh_settings(args)
    if not settings.listen:
        # A Zenoh client: whatever it connects to (a router, or a server's peer) forwards
        # it everything; a peer behind a router would get only what reaches it directly.
        settings = dataclasses.replace(settings, mode="client")
    monitor = RobotsMonitor(settings, description.n_channels, args.robot)
    names = channel_names(description)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    monitor.start()
    deadline = None if args.seconds is None else time.monotonic() + args.seconds
    try:
        if args.json:
            # One JSON line per interval, the last at the deadline; new robots are taken up
            # every 0.1 s in between.
            next_line = time.monotonic() + args.interval
            while not stop.is_set():
                now = time.monotonic()
                due = next_line if deadline is None else min(next_line, deadline)
                if now >= due:
                    print(json.dumps(monitor.snapshot()), flush=True)
                    next_line += args.interval
                    if deadline is not None and now >= deadline:
                        break
                monitor.poll()
                stop.wait(min(0.1, max(0.0, due - now)))
            return 0
        from rich.live import Live

        with Live(render_robots(monitor.snapshot(), names), refresh_per_second=10) as live:
            while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
                stop.wait(0.1)
                live.update(render_robots(monitor.snapshot(), names))
    except (KeyboardInterrupt, BrokenPipeError):
        pass
    finally:
        monitor.close()
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "monitor",
        help="live telemetry of every robot on the network, in the terminal",
        description="Shows each robot's server telemetry and events and its bridges' mocap "
        "frames and valve state, with their rates and ages. Without --robot it lists every "
        "robot whose server or bridges are alive (Zenoh liveliness) and shows each. From "
        "another machine: --zenoh-connect tcp/HOST:7447 (the server, or `sopra router`).",
    )
    add_common(p, all_robots=True)
    add_zenoh_flags(p, connect=DEFAULT_ENDPOINT, listen=None)
    p.add_argument("--seconds", type=float, default=None, metavar="S", help="stop after S s")
    p.add_argument(
        "--json",
        action="store_true",
        help='print one JSON line per --interval ({"t_ns", "robots": {ID: state}}) '
        "instead of the live display",
    )
    p.add_argument(
        "--interval", type=float, default=1.0, metavar="S", help="--json line interval (1 s)"
    )
    p.set_defaults(func=cmd_monitor)
