"""`sopra bridge festo`: the real valve bridge, the Festo valve terminal over Modbus TCP
(hw/festo; facts in docs/hardware.md)."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal

from hw.session import DEFAULT_ENDPOINT
from webapp.cli.common import (
    UsageError,
    add_common,
    add_parent_pid_flag,
    add_realtime_flag,
    add_zenoh_flags,
    bridge_scheduling,
    end_with_parent,
    robot_keys,
    stderr,
    zenoh_settings,
)

_DESCRIPTION = """\
The valve bridge for the lab's Festo valve terminal (CPX/MPA with VPPM regulators), over
Modbus TCP. It applies valves/cmd and publishes valves/state like `sopra bridge sim`, so the
server cannot tell them apart. Each tick it writes all setpoints with one FC16 and reads all
inputs with one FC03; pressures are integer mbar on the terminal, Pa on the wire.

Settings come from the [bridge.festo] table of the robot description (--config; the lab's
values when the table is absent); the flags below override it. Per-channel pressure limits
come from the description: every setpoint is clamped to [0, limit].

Safety: no valid command for watchdog_s (0.1 s) -> zeros to every valve; SIGTERM/SIGINT ->
zeros, then exit 0. When the terminal stops answering the bridge withdraws its alive/valves
token, reports a fault and reconnects (back-off 0.1 s up to 2 s); after a reconnection it
writes zeros until a new command arrives. It also keeps retrying at start-up, so it may be
started before the terminal is powered.

Exit codes: 0 stopped by a signal; 2 bad flags, robot description or register map (the
terminal's Modbus exception names the function code and wire address); 1 anything else."""


def cmd_bridge_festo(args: argparse.Namespace) -> int:
    """Run `sopra bridge festo` with parsed flags; the exit code."""
    # SIGTERM: the bridge's own handler makes it safe before it leaves.
    if not end_with_parent(args, "sopra bridge festo", signal.SIGTERM):
        return 1
    from control.description import load_description
    from hw.festo import load_festo_settings
    from hw.festo.bridge import format_map, run

    description = load_description(args.config)
    settings = load_festo_settings(args.config)
    overrides = {
        key: value
        for key, value in (
            ("host", args.host),
            ("port", args.port),
            ("unit_id", args.unit_id),
            ("rate_hz", args.rate),
        )
        if value is not None
    }
    try:
        settings = dataclasses.replace(settings, **overrides)
    except ValueError as exc:
        # Name the flag, not the TOML key it overrides.
        flags = {"host": "--host", "port": "--port", "unit_id": "--unit-id", "rate_hz": "--rate"}
        message = str(exc)
        for key, flag in flags.items():
            message = message.replace(f"bridge.festo.{key}:", f"{flag}:")
        raise UsageError(message) from None
    zenoh = zenoh_settings(args)
    keys = robot_keys(args)
    logging.basicConfig(level=logging.INFO, format="sopra bridge festo: %(message)s")
    # The bridge reports the terminal's failures itself, one line each; pymodbus would add
    # its frame dumps to every missed answer.
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    if args.dry_run:
        stderr("sopra bridge festo: dry run (reads once, writes nothing)")
    else:
        endpoints = ", ".join(zenoh.connect) or "nothing"
        stderr(
            f"sopra bridge festo: robot {args.robot}, Zenoh to {endpoints}; "
            f"{settings.rate_hz:g} Hz, timeout {settings.timeout_s * 1e3:g} ms, "
            f"watchdog {settings.watchdog_s * 1e3:g} ms"
        )
        stderr(format_map(settings, description))
        bridge_scheduling(args, "sopra bridge festo")
    code = run(settings, zenoh, keys, description=description, dry_run=args.dry_run)
    if not args.dry_run:
        stderr(f"sopra bridge festo: stopped (exit code {code})")
    return code


def register(bridge_sub: argparse._SubParsersAction) -> None:
    """Add `festo` to the `sopra bridge` sub-commands."""
    p = bridge_sub.add_parser(
        "festo",
        help="the real valve bridge: the Festo valve terminal over Modbus TCP",
        description=_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_common(p)
    add_parent_pid_flag(p)
    add_realtime_flag(p, bridge=True)
    # As `sopra bridge sim`: a local listening port lets monitors on this machine reach it.
    add_zenoh_flags(p, connect=DEFAULT_ENDPOINT, listen="tcp/127.0.0.1:0")
    p.add_argument(
        "--host",
        default=None,
        metavar="HOST",
        help="the terminal's IP address or name (default: [bridge.festo] host, the lab's "
        "192.168.0.100)",
    )
    p.add_argument(
        "--port",
        type=int,
        default=None,
        metavar="N",
        help="Modbus TCP port (default: [bridge.festo] port, 502)",
    )
    p.add_argument(
        "--unit-id",
        type=int,
        default=None,
        metavar="N",
        help="Modbus unit id (default: [bridge.festo] unit_id, 255 as the lab's libmodbus)",
    )
    p.add_argument(
        "--rate",
        type=float,
        default=None,
        metavar="HZ",
        help="ticks per second, one FC16 write + one FC03 read each (default: [bridge.festo] "
        "rate_hz, 200)",
    )
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="connect, read once, print the map (channel -> valve -> wire registers) and the "
        "actual pressures; write nothing, no Zenoh",
    )
    p.set_defaults(func=cmd_bridge_festo)
