"""`sopra bridge …`: the processes at the hardware end of the Zenoh wire."""

from __future__ import annotations

import argparse

from hw.session import DEFAULT_ENDPOINT
from webapp.cli import bridge_emulate, bridge_festo, bridge_qualisys
from webapp.cli.common import (
    UsageError,
    add_common,
    add_parent_pid_flag,
    add_plant_flags,
    add_realtime_flag,
    add_zenoh_flags,
    bridge_scheduling,
    end_with_parent,
    plant_config,
    plant_label,
    robot_keys,
    stderr,
    zenoh_settings,
)


def cmd_bridge_sim(args: argparse.Namespace) -> int:
    import signal

    from control.description import load_description
    from hw.sim.bridge import BridgeSettings, SimBridge

    if not end_with_parent(args, "sopra bridge sim"):
        return 1
    description = load_description(args.config)
    try:
        plant = plant_config(args)
        settings = BridgeSettings(
            mocap_rate_hz=args.mocap_rate,
            valve_rate_hz=args.valve_rate,
            valve_timeout_s=args.valve_timeout,
            seed=args.seed,
            fault_injection=args.fault_injection,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    zenoh, keys = zenoh_settings(args), robot_keys(args)  # bad flags: exit 2 before starting
    bridge_scheduling(args, "sopra bridge sim")  # before any thread starts: they inherit it
    bridge = SimBridge(description, zenoh, keys, plant, settings)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: bridge.stop())
    endpoints = ", ".join(bridge.link.settings.connect) or "nothing"
    stderr(
        f"sopra bridge sim: robot {args.robot}, connecting to {endpoints}; mocap "
        f"{settings.mocap_rate_hz:g} Hz, valve state {settings.valve_rate_hz:g} Hz, watchdog "
        f"{settings.valve_timeout_s * 1e3:g} ms; {plant_label(plant)} "
        f"{'exact' if args.exact else 'with mismatch'} (SIMULATION)"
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
    p.add_argument(
        "--valve-rate", type=float, default=100.0, metavar="HZ", help="default 100; 50–1000"
    )
    p.add_argument(
        "--valve-timeout", type=float, default=0.1, metavar="S", help="watchdog (default 0.1 s)"
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    add_parent_pid_flag(p)
    add_realtime_flag(p, bridge=True)
    add_plant_flags(p)
    p.add_argument(
        "--fault-injection",
        action="store_true",
        help="tests only: obey sopra/<robot>/sim/fault requests to drop, delay or freeze mocap "
        "frames (hw/sim/faults.py)",
    )
    p.set_defaults(func=cmd_bridge_sim)
    bridge_festo.register(bridge_sub)
    bridge_qualisys.register(bridge_sub)
    bridge_emulate.register(bridge_sub)
