"""Flags every command shares, the usage error (exit code 2) and stderr output."""

from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from control.description import DEFAULT_DESCRIPTION_PATH
from hw.keys import DEFAULT_ROBOT, Keys
from hw.session import ZenohSettings

if TYPE_CHECKING:
    from hw.sim.config import PlantConfig


class UsageError(ValueError):
    """A flag's value is wrong (exit code 2)."""


def stderr(message: str) -> None:
    """Progress and errors go to stderr, so `--json` keeps stdout to one document."""
    print(message, file=sys.stderr, flush=True)


def add_common(
    parser: argparse.ArgumentParser, json_output: bool = False, all_robots: bool = False
) -> None:
    """--config and --robot, which every command takes; --json for those that print results.
    `all_robots`: no --robot means every robot on the network (its value is then None)."""
    if json_output:
        parser.add_argument("--json", action="store_true", help="print one JSON document on stdout")
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="PATH",
        help=f"robot description TOML (default: the shipped {DEFAULT_DESCRIPTION_PATH.name})",
    )
    parser.add_argument(
        "--robot",
        default=None if all_robots else DEFAULT_ROBOT,
        metavar="ID",
        help="robot id in the Zenoh namespace sopra/<ID> (default "
        + ("every robot on the network)" if all_robots else f"{DEFAULT_ROBOT})"),
    )


def add_data_dir_flag(parser: argparse.ArgumentParser) -> None:
    """--data-dir: where `sopra serve` keeps its recordings and task store."""
    parser.add_argument(
        "--data-dir",
        type=Path,
        default=Path("sopra-data"),
        metavar="DIR",
        help="recordings and task store (default ./sopra-data)",
    )


def add_realtime_flag(parser: argparse.ArgumentParser, bridge: bool = False) -> None:
    """--no-realtime: of the control loop's thread, or (`bridge`) of a whole bridge process."""
    what, where = ("this bridge", " below the server's loop") if bridge else ("the loop", "")
    parser.add_argument(
        "--no-realtime",
        action="store_true",
        help=f"run {what} under normal scheduling (by default it asks the OS for SCHED_FIFO"
        f"{where}, which needs root or CAP_SYS_NICE, and runs normally without)",
    )


def bridge_scheduling(args: argparse.Namespace, prog: str) -> str:
    """Put this bridge process (every thread it starts after) under SCHED_FIFO
    `BRIDGE_PRIORITY` unless `--no-realtime`; say which scheduling it runs under. Also
    freezes the heap its imports built (`webapp.core.collector`): call it before any thread
    starts."""
    from webapp.core.collector import freeze_imported_heap
    from webapp.core.scheduling import NOT_ASKED, raise_process_priority

    freeze_imported_heap()
    label = NOT_ASKED if args.no_realtime else raise_process_priority()
    stderr(f"{prog}: {label}")
    return label


def add_zenoh_flags(
    parser: argparse.ArgumentParser, connect: str | None, listen: str | None
) -> None:
    """--zenoh-connect / --zenoh-listen with this command's defaults (read by `zenoh_settings`)."""
    parser.add_argument(
        "--zenoh-connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to connect to, repeatable (default: {connect or 'none'})",
    )
    parser.add_argument(
        "--zenoh-listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to listen on, repeatable (default: {listen or 'none'})",
    )
    parser.set_defaults(zenoh_default_connect=connect, zenoh_default_listen=listen)


def zenoh_settings(args: argparse.Namespace) -> ZenohSettings:
    """Zenoh settings from the `--zenoh-*` flags (one clear error for a bad endpoint)."""
    connect = args.zenoh_connect or (
        [args.zenoh_default_connect] if args.zenoh_default_connect else []
    )
    listen = args.zenoh_listen or ([args.zenoh_default_listen] if args.zenoh_default_listen else [])
    try:
        return ZenohSettings(listen=tuple(listen), connect=tuple(connect))
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def robot_keys(args: argparse.Namespace) -> Keys:
    """The key expressions of `--robot` (a bad id is a usage error)."""
    try:
        return Keys(args.robot)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def add_parent_pid_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--parent-pid",
        type=int,
        default=None,
        metavar="PID",
        help="stop when process PID (our parent) ends, even by kill -9 (Linux; sopra serve "
        "passes its own)",
    )


def end_with_parent(
    args: argparse.Namespace, prog: str, sig: signal.Signals = signal.SIGKILL
) -> bool:
    """Arrange to get `sig` when `--parent-pid` ends; False (say why) when it is already gone.

    SIGKILL for a process with nothing to make safe (a simulator), SIGTERM for one that must
    write its safe state first (a real valve bridge's zeros)."""
    if args.parent_pid is None:
        return True
    from webapp.core.lifetime import end_with_parent as arrange

    try:
        # SIGKILL where it may: a Python handler runs only between bytecodes, and the main
        # thread may be inside a blocking native call (a Zenoh open toward the dead server)
        # for long.
        if arrange(args.parent_pid, sig):
            return True
    except OSError as exc:
        raise UsageError(f"--parent-pid: {exc}") from None
    stderr(f"{prog}: parent {args.parent_pid} is gone; not starting")
    return False


def add_plant_flags(parser: argparse.ArgumentParser) -> None:
    """The simulated plant's mismatch and noise overrides (`sopra bridge sim`, `… emulate`)."""
    parser.add_argument(
        "--exact", action="store_true", help="no mismatch, friction or noise (plant = model)"
    )
    add_arm_model_flags(parser)
    parser.add_argument("--mocap-noise-m", type=float, default=None, metavar="M", help="position σ")
    parser.add_argument("--mocap-latency-s", type=float, default=None, metavar="S")
    parser.add_argument("--mocap-drop-rate", type=float, default=None, metavar="P")
    parser.add_argument(
        "--payload-kg", type=float, default=None, metavar="KG", help="mass at the tip"
    )


def add_arm_model_flags(parser: argparse.ArgumentParser) -> None:
    """`--plant pcc|rod` and `--rod-links N`: the simulated arm's model."""
    parser.add_argument(
        "--plant",
        choices=["pcc", "rod"],
        default="pcc",
        help="the simulated arm: pcc, the controller's constant-curvature model with the "
        "plant's parameters (default), or rod, each segment N elastic links whose curvature "
        "under gravity and load is not constant",
    )
    parser.add_argument(
        "--rod-links",
        type=int,
        default=10,
        metavar="N",
        help="links per segment of --plant rod (10)",
    )


def arm_model_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """PlantConfig fields of `add_arm_model_flags`' flags."""
    return {"arm_model": args.plant, "rod_links": args.rod_links}


def default_plant(args: argparse.Namespace) -> PlantConfig:
    """The default plant (mismatch and noise) with `add_arm_model_flags`' arm (UsageError
    when wrong)."""
    from hw.sim.config import PlantConfig

    try:
        return PlantConfig(**arm_model_overrides(args))
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def plant_label(config: PlantConfig) -> str:
    """What the simulated plant is, in a few words, for start-up lines and reports."""
    model = f"rod ({config.rod_links} links/segment)" if config.arm_model == "rod" else "pcc"
    return f"{model} plant"


def plant_config(args: argparse.Namespace) -> PlantConfig:
    """The plant's configuration from `add_plant_flags`' flags (ValueError when wrong)."""
    from hw.sim.config import PlantConfig

    base = PlantConfig.exact() if args.exact else PlantConfig()
    overrides = {
        "mocap_position_noise_m": args.mocap_noise_m,
        "mocap_latency_s": args.mocap_latency_s,
        "mocap_drop_rate": args.mocap_drop_rate,
        "payload_kg": args.payload_kg,
        **arm_model_overrides(args),
    }
    return dataclasses.replace(base, **{k: v for k, v in overrides.items() if v is not None})
