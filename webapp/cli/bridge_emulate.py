"""`sopra bridge emulate`: the simulated plant behind an emulated Festo terminal (Modbus TCP)
and an emulated Qualisys QTM (QTM RT), for running the real bridges without the hardware."""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys

from hw.session import DEFAULT_ENDPOINT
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
from webapp.core.scheduling import GIL_SWITCH_INTERVAL_S


def cmd_bridge_emulate(args: argparse.Namespace) -> int:
    from control.description import load_description
    from hw.festo.config import load_festo_settings
    from hw.qualisys.config import load_qualisys_settings
    from hw.sim.emulator import EmulatorSettings, HardwareEmulator

    if not end_with_parent(args, "sopra bridge emulate"):
        return 1
    logging.basicConfig(level=logging.INFO, format="sopra bridge emulate: %(message)s")
    logging.getLogger("pymodbus").setLevel(logging.ERROR)  # it logs every frame it serves
    # The devices answer on their own thread while the plant steps on this one: hand the GIL
    # over quickly, not after Python's default 5 ms, so a Modbus answer is not held back.
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    description = load_description(args.config)
    festo = load_festo_settings(args.config)
    qualisys = load_qualisys_settings(args.config)
    try:
        x, y, z, yaw_deg = args.mount
        settings = EmulatorSettings(
            host=args.host,
            modbus_port=args.modbus_port,
            qtm_port=args.qtm_port,
            mocap_rate_hz=args.mocap_rate,
            seed=args.seed,
            mount_position_m=(x, y, z),
            mount_yaw_rad=math.radians(yaw_deg),
            fault_injection=args.fault_injection,
        )
        plant = plant_config(args)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    fault_link = (zenoh_settings(args), robot_keys(args)) if args.fault_injection else None
    bridge_scheduling(args, "sopra bridge emulate")  # before any thread starts: they inherit it
    emulator = HardwareEmulator(description, festo, qualisys, plant, settings, None, fault_link)
    try:
        modbus_port, qtm_port = emulator.start_devices()
    except OSError as exc:
        stderr(f"sopra: error: cannot listen ({exc.strerror or exc}); choose other ports")
        return 1
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: emulator.stop())
    stderr(
        f"sopra bridge emulate: Festo terminal on modbus tcp {args.host}:{modbus_port} (unit "
        f"any), QTM RT on {args.host}:{qtm_port}; mocap {settings.mocap_rate_hz:g} Hz, mount at "
        f"({x:g}, {y:g}, {z:g}) m turned {yaw_deg:g}°; {plant_label(plant)} "
        f"{'exact' if args.exact else 'with mismatch'} (SIMULATION)"
    )
    emulator.run()
    stderr(
        f"sopra bridge emulate: stopped (the plant fell behind the clock by "
        f"{emulator.behind_s:.2f} s in all)"
    )
    return 0


def register(bridge_sub: argparse._SubParsersAction) -> None:
    p = bridge_sub.add_parser(
        "emulate",
        help="the simulated plant behind an emulated Festo terminal and Qualisys QTM",
        description="Serves the simulated plant through the real hardware's protocols: a "
        "Modbus TCP server laid out like the Festo terminal of [bridge.festo] and a QTM RT "
        "server offering the 6D bodies of [bridge.qualisys.bodies] (plus the scene objects). "
        "Run `sopra bridge festo --host 127.0.0.1 --port P` and `sopra bridge qualisys --host "
        "127.0.0.1 --port Q` against it, or `sopra serve --bridges emulate` for all three. It "
        "has no watchdog of its own: that is the valve bridge's.",
    )
    add_common(p)
    add_zenoh_flags(p, connect=DEFAULT_ENDPOINT, listen=None)
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (127.0.0.1)")
    p.add_argument(
        "--modbus-port", type=int, default=1502, metavar="PORT", help="Modbus TCP (1502)"
    )
    p.add_argument("--qtm-port", type=int, default=22223, metavar="PORT", help="QTM RT (22223)")
    p.add_argument("--mocap-rate", type=float, default=200.0, metavar="HZ", help="default 200")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument(
        "--mount",
        type=float,
        nargs=4,
        default=(0.8, -0.5, 1.6, 30.0),
        metavar=("X", "Y", "Z", "YAW_DEG"),
        help="the mount's place in the capture frame [m] and turn about its vertical [°] "
        "(default 0.8 -0.5 1.6 30)",
    )
    add_parent_pid_flag(p)
    add_realtime_flag(p, bridge=True)
    add_plant_flags(p)
    p.add_argument(
        "--fault-injection",
        action="store_true",
        help="tests only: join Zenoh (--zenoh-connect) to obey sopra/<robot>/sim/fault requests "
        "that drop, delay or freeze QTM frames",
    )
    p.set_defaults(func=cmd_bridge_emulate)
