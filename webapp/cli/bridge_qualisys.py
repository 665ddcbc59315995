"""`sopra bridge qualisys`: the Qualisys QTM mocap bridge (hw/qualisys, docs/hardware.md)."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
from typing import Any

from hw.qualisys.config import LAB_QTM_HOST, QTM_PORT, QualisysConfigError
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

PROG = "sopra bridge qualisys"


def cmd_bridge_qualisys(args: argparse.Namespace) -> int:
    """Load `[bridge.qualisys]`, apply the flags, run the bridge until SIGINT/SIGTERM."""
    # SIGTERM: the bridge's own handler makes it safe before it leaves.
    if not end_with_parent(args, "sopra bridge qualisys", signal.SIGTERM):
        return 1
    from control.description import load_description
    from hw.qualisys.bridge import run
    from hw.qualisys.config import load_qualisys_settings

    description = load_description(args.config)  # a bad description is exit 2 (main)
    settings = load_qualisys_settings(args.config)
    overrides: dict[str, Any] = {
        name: value for name in ("host", "port") if (value := getattr(args, name)) is not None
    }
    try:
        settings = dataclasses.replace(settings, **overrides)
    except QualisysConfigError as exc:
        raise UsageError(f"--{exc.key}: {exc.reason}") from None
    zenoh, keys = zenoh_settings(args), robot_keys(args)
    arm = ["mount", "stage", *[f"seg{i}" for i in range(1, description.n_segments)], "tip"]
    unmapped = [name for name in arm if name not in settings.bodies.values()]
    logging.basicConfig(level=logging.INFO, format=f"{PROG}: %(message)s", stream=sys.stderr)
    logging.getLogger("qtm_rt").setLevel(logging.WARNING)  # its INFO repeats ours
    bodies = ", ".join(f"{q} → {w}" for q, w in settings.bodies.items())
    stderr(
        f"{PROG}: robot {keys.robot}, QTM at {settings.host}:{settings.port} (RT protocol "
        f"{settings.version}), bodies {bodies}; Zenoh to {', '.join(zenoh.connect) or 'nothing'}"
    )
    if unmapped:
        stderr(f"{PROG}: warning: no QTM body is mapped to {', '.join(unmapped)}")
    bridge_scheduling(args, PROG)
    code = run(settings, zenoh, keys)
    stderr(f"{PROG}: stopped" if code == 0 else f"{PROG}: exit {code}")
    return code


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port must be in 1…65535, got {port}")
    return port


def register(bridge_sub: argparse._SubParsersAction) -> None:
    """Add `qualisys` to the `sopra bridge` sub-commands."""
    p = bridge_sub.add_parser(
        "qualisys",
        help="the Qualisys QTM motion-capture bridge (QTM RT → mocap/frame)",
        description="Streams QTM's 6D rigid bodies over the QTM RT protocol and publishes them "
        "as mocap/frame on Zenoh, in QTM's own frame (m, unit quaternion wxyz), one frame per "
        "QTM frame; a body QTM lost is sent invalid. QTM body names map to wire names in "
        "[bridge.qualisys.bodies] of the robot description (the lab's: 0 mount, 1 stage, "
        "2 seg1, 3 tip). Reconnects with back-off; alive/mocap is up while streaming. "
        "Exit codes: 0 stopped, 2 bad flags or description or a configured body QTM does "
        "not offer, 1 anything else.",
        epilog="Flags override the description's [bridge.qualisys] values. See docs/hardware.md.",
    )
    add_common(p)
    add_parent_pid_flag(p)
    add_realtime_flag(p, bridge=True)
    # Listening on a free local port lets monitors reach the bridge directly (as bridge sim).
    add_zenoh_flags(p, connect=DEFAULT_ENDPOINT, listen="tcp/127.0.0.1:0")
    p.add_argument(
        "--host",
        default=None,
        metavar="HOST",
        help=f"QTM's host name or IP (default: [bridge.qualisys] host; the lab's {LAB_QTM_HOST})",
    )
    p.add_argument(
        "--port",
        type=_port,
        default=None,
        metavar="PORT",
        help=f"QTM's little-endian RT port (default: [bridge.qualisys] port, {QTM_PORT})",
    )
    p.set_defaults(func=cmd_bridge_qualisys)
