"""`sopra bridge …`: the processes at the hardware end of the Zenoh wire."""

from __future__ import annotations

import argparse
import dataclasses

from hw.session import DEFAULT_ENDPOINT
from webapp.cli.common import (
    UsageError,
    add_common,
    add_zenoh_flags,
    robot_keys,
    stderr,
    zenoh_settings,
)


def cmd_bridge_sim(args: argparse.Namespace) -> int:
    import signal

    from control.description import load_description
    from hw.sim.bridge import BridgeSettings, SimBridge
    from hw.sim.config import PlantConfig

    if args.parent_pid is not None:
        from webapp.core.lifetime import end_with_parent

        try:
            # SIGKILL, not SIGTERM: a Python handler runs only between bytecodes, and the
            # main thread may be inside a blocking native call (a Zenoh open toward the dead
            # server) for long. Orphaned, the plant has nothing to serve or vent.
            if not end_with_parent(args.parent_pid, signal.SIGKILL):
                stderr(f"sopra bridge sim: parent {args.parent_pid} is gone; not starting")
                return 1
        except OSError as exc:
            raise UsageError(f"--parent-pid: {exc}") from None
    description = load_description(args.config)
    try:
        base = PlantConfig.exact() if args.exact else PlantConfig()
        plant = dataclasses.replace(
            base,
            **{
                name: value
                for name, value in (
                    ("mocap_position_noise_m", args.mocap_noise_m),
                    ("mocap_latency_s", args.mocap_latency_s),
                    ("mocap_drop_rate", args.mocap_drop_rate),
                    ("payload_kg", args.payload_kg),
                )
                if value is not None
            },
        )
        settings = BridgeSettings(
            mocap_rate_hz=args.mocap_rate,
            valve_rate_hz=args.valve_rate,
            valve_timeout_s=args.valve_timeout,
            seed=args.seed,
            fault_injection=args.fault_injection,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    bridge = SimBridge(description, zenoh_settings(args), robot_keys(args), plant, settings)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: bridge.stop())
    endpoints = ", ".join(bridge.link.settings.connect) or "nothing"
    stderr(
        f"sopra bridge sim: robot {args.robot}, connecting to {endpoints}; mocap "
        f"{settings.mocap_rate_hz:g} Hz, valve state {settings.valve_rate_hz:g} Hz, watchdog "
        f"{settings.valve_timeout_s * 1e3:g} ms; plant {'exact' if args.exact else 'with mismatch'}"
    )
    bridge.run()
    stderr("sopra bridge sim: stopped")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    bridge = sub.add_parser("bridge", help="run a hardware bridge process")
    bridge_sub = bridge.add_subparsers(dest="bridge", metavar="KIND", required=True)
    p = bridge_sub.add_parser(
        "sim",
        help="the simulated plant: valve and mocap bridge in one process",
        description="Simulated arm, valves and motion capture speaking the bridges' Zenoh "
        "protocol. Applies valves/cmd, publishes valves/state and mocap/frame; vents all "
        "channels when commands stop for --valve-timeout.",
    )
    add_common(p)
    # Listening on a free local port lets monitors reach the bridge directly (Zenoh peers
    # learn each other's endpoints by gossip); peers don't forward for other peers.
    add_zenoh_flags(p, connect=DEFAULT_ENDPOINT, listen="tcp/127.0.0.1:0")
    p.add_argument("--mocap-rate", type=float, default=200.0, metavar="HZ", help="default 200")
    p.add_argument("--valve-rate", type=float, default=100.0, metavar="HZ", help="default 100")
    p.add_argument(
        "--valve-timeout", type=float, default=0.1, metavar="S", help="watchdog (default 0.1 s)"
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument(
        "--parent-pid",
        type=int,
        default=None,
        metavar="PID",
        help="stop when process PID (our parent) ends, even by kill -9 (Linux; sopra serve "
        "passes its own)",
    )
    p.add_argument(
        "--exact", action="store_true", help="no mismatch, friction or noise (plant = model)"
    )
    p.add_argument("--mocap-noise-m", type=float, default=None, metavar="M", help="position σ")
    p.add_argument("--mocap-latency-s", type=float, default=None, metavar="S")
    p.add_argument("--mocap-drop-rate", type=float, default=None, metavar="P")
    p.add_argument("--payload-kg", type=float, default=None, metavar="KG", help="mass at the tip")
    p.add_argument(
        "--fault-injection",
        action="store_true",
        help="tests only: obey sopra/<robot>/sim/fault requests to drop, delay or freeze mocap "
        "frames (hw/sim/faults.py)",
    )
    p.set_defaults(func=cmd_bridge_sim)
