"""`sopra experiment tracking`: the paper's helix, inclined circle and vertical line against the
simulated plant (its default mismatch and noise), with and without the prismatic joint.

Lockstep (default): controller and plant in one process, deterministic; the tip error is the
distance from the reference to the plant's true tip at each control step. Through Zenoh:
the served data path (`ControlLoop` ↔ `sopra bridge sim`) in real time; the plant's true
tip is not on the wire, so the error is taken from mocap frames (their noise included),
against the reference at each frame's capture time. Through the hardware: the same, with
the real bridges and the emulated terminal and QTM between the loop and the plant.

Each run moves the tip to the trajectory's start first and lets it settle (not scored).
Without the prismatic joint, it is locked at the extension it had at that start.
"""

from __future__ import annotations

import asyncio
import dataclasses
import os
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from control.controller import Controller
from control.description import RobotDescription
from control.estimator import Estimator
from control.model import Robot
from control.trajectories import PAPER_MEAN_ERROR_M, PAPER_SHAPES, PointToPoint, Trajectory
from hw.frames import in_mount_frame
from hw.keys import Keys
from hw.link import Link
from hw.session import ZenohSettings
from hw.sim.config import PlantConfig
from webapp.core.bridges import bridge_commands, free_port, stop_children
from webapp.core.control_loop import ControlLoop
from webapp.core.runtime import ServeSettings
from webapp.core.scheduling import spawning_at
from webapp.experiments.lockstep import Lockstep, Log
from webapp.experiments.plant_summary import plant_lines

Array = NDArray[np.float64]
Progress = Callable[[str], None]


def _summary(log: Log) -> dict[str, float]:
    e = log.errors_m()
    return {
        "mean_tip_error_m": float(e.mean()),
        "max_tip_error_m": float(e.max()),
        "samples": int(e.size),
        "saturated_fraction": float(np.mean(log.saturated)) if log.saturated else 0.0,
    }


def run_lockstep(
    description: RobotDescription,
    shapes: list[str],
    prismatic: bool,
    plant_config: PlantConfig,
    progress: Progress,
    seed: int = 0,
) -> dict[str, tuple[Trajectory, Log]]:
    """Each shape on a fresh plant, in lockstep."""
    out = {}
    for name in shapes:
        traj = PAPER_SHAPES[name]()
        sim = Lockstep(description, plant_config, seed=seed)
        sim.settle(0.3)
        start = traj.sample(0.0).position_m
        sim.move_to(start, settle_s=1.0)
        if not prismatic:
            q_p = float(sim.estimator.estimate.q[0]) if sim.estimator.estimate else 0.0
            sim.controller.set_prismatic(False, q_p)
            sim.move_to(start, settle_s=0.5)
        progress(f"  {name} ({traj.duration_s:.0f} s simulated)…")
        out[name] = (traj, sim.follow(traj))
    return out


PATHS = {
    "lockstep": "lockstep in one process, error from the plant's true tip",
    "zenoh": "through Zenoh (sopra bridge sim), error from mocap",
    "hardware": "through the real bridges (sopra bridge festo → Modbus TCP → emulated terminal "
    "and plant → QTM RT → sopra bridge qualisys), error from mocap",
}
"""The data paths a run can take, and how the report names them."""


async def _run_live_async(
    description: RobotDescription,
    shapes: list[str],
    prismatic: bool,
    progress: Progress,
    config_path: str | None,
    bridges: tuple[str, ...],
    plant: PlantConfig,
) -> dict[str, tuple[Trajectory, Log]]:
    """Each shape in real time through the served loop and the bridge processes `bridges`
    (as `sopra serve --bridges` starts them); the tip from mocap, in the mount frame."""
    loop = asyncio.get_running_loop()
    robot = Robot(description)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys(f"tracking{os.getpid()}")
    frames: list[Any] = []
    link = Link(
        ZenohSettings(listen=(endpoint,)),
        keys,
        robot.n_channels,
        loop,
        on_mocap=lambda f, _t: frames.append(f),
    )
    # As `sopra serve` opens it: Zenoh's threads (if this is the process's first session)
    # under SCHED_FIFO below the loop, so a loaded machine does not starve the link.
    with spawning_at():
        link.start()
    settings = ServeSettings(
        zenoh_listen=(endpoint,),
        robot=keys.robot,
        bridges=bridges,
        plant=plant.arm_model,
        rod_links=plant.rod_links,
        config_path=Path(config_path) if config_path else None,
    )
    children = [
        subprocess.Popen(cmd, stderr=subprocess.DEVNULL)
        for cmd in bridge_commands(settings, os.getpid())
    ]
    out: dict[str, tuple[Trajectory, Log]] = {}
    try:
        control = ControlLoop(Controller(robot), Estimator(description), link)
        task = asyncio.create_task(control.run())
        t_wait = time.monotonic()
        while control.estimator.estimate is None:
            if time.monotonic() - t_wait > 30 or any(c.poll() is not None for c in children):
                raise RuntimeError(f"the bridges ({', '.join(bridges)}) sent no mocap frames")
            await asyncio.sleep(0.05)
        for name in shapes:
            traj = PAPER_SHAPES[name]()
            control.controller.set_prismatic(True, 0.0)
            start = traj.sample(0.0).position_m
            await _move(control, start)
            if not prismatic:
                control.controller.set_prismatic(False, float(control.estimator.estimate.q[0]))
                await _move(control, start, settle_s=0.5)
            progress(f"  {name} ({traj.duration_s:.0f} s real time)…")
            frames.clear()
            t0_wall = time.time_ns()
            control.play(traj)
            await asyncio.sleep(traj.duration_s)
            log = Log()
            for f in map(in_mount_frame, frames):
                t = (f.t_ns - t0_wall) * 1e-9
                if not 0.0 <= t <= traj.duration_s:
                    continue
                tip = next(b for b in f.bodies if b.name == "tip")
                log.t_s.append(t)
                log.reference_m.append(traj.sample(t).position_m)
                log.tip_m.append(np.asarray(tip.position_m))
            out[name] = (traj, log)
        control.stop()
        await task
    finally:
        stop_children(children)
        link.close()
    return out


async def _move(control: ControlLoop, target: Array, settle_s: float = 1.0) -> None:
    est = control.estimator.estimate
    assert est is not None
    move = PointToPoint.between(est.p_world_tip, target)
    control.play(move)
    await asyncio.sleep(move.duration_s)
    control.set_target(target)
    await asyncio.sleep(settle_s)


def run_tracking(
    description: RobotDescription,
    *,
    path: str = "lockstep",
    shapes: list[str] | None = None,
    locked: bool = True,
    out_dir: Path | None = None,
    progress: Progress = lambda _m: None,
    config_path: str | None = None,
    plant: PlantConfig | None = None,
) -> dict[str, Any]:
    """All shapes with the prismatic joint and (`locked`) without it, along `path` (`PATHS`),
    against `plant` (default mismatch and noise, PCC arm); the JSON document of the command."""
    if path not in PATHS:
        raise ValueError(f"path must be one of {', '.join(PATHS)}, got {path!r}")
    shapes = shapes or list(PAPER_SHAPES)
    plant = plant or PlantConfig()
    result: dict[str, Any] = {
        "simulation": True,
        "path": path,
        "mode": PATHS[path],
        "plant_model": plant.arm_model,
        "plant": dataclasses.asdict(plant),
        "without_prismatic": {},
    }
    for prismatic in (True, False) if locked else (True,):
        progress("with the prismatic joint:" if prismatic else "prismatic joint locked:")
        if path != "lockstep":
            bridges = ("sim",) if path == "zenoh" else ("emulate",)
            runs = asyncio.run(
                _run_live_async(
                    description, shapes, prismatic, progress, config_path, bridges, plant
                )
            )
        else:
            runs = run_lockstep(description, shapes, prismatic, plant, progress)
        target = result if prismatic else result["without_prismatic"]
        for name, (traj, log) in runs.items():
            entry = _summary(log)
            entry["paper_mean_tip_error_m"] = PAPER_MEAN_ERROR_M[name]
            entry["duration_s"] = traj.duration_s
            target[name] = entry
            if out_dir is not None:
                from webapp.experiments.plots import plot_tracking

                suffix = ("" if prismatic else "_locked") + (
                    "_rod" if plant.arm_model == "rod" else ""
                )
                png = out_dir / f"tracking_{name}{suffix}.png"
                plot_tracking(traj, log, png, locked=not prismatic)
                entry["plot"] = str(png)
    return result


def format_report(result: dict[str, Any]) -> str:
    """Human-readable table of a tracking result."""
    p = result["plant"]
    lines = [
        f"Tracking (SIMULATION, {result['mode']})",
        *plant_lines(p),
        "",
        f"{'shape':8} {'mean':>8} {'max':>8} {'paper (hw)':>11} {'locked mean':>12} "
        f"{'locked max':>11}",
    ]
    for name in PAPER_SHAPES:
        if name not in result:
            continue
        r, lk = result[name], result["without_prismatic"].get(name, {})
        lines.append(
            f"{name:8} {r['mean_tip_error_m'] * 100:7.2f}c {r['max_tip_error_m'] * 100:7.2f}c "
            f"{r['paper_mean_tip_error_m'] * 100:10.1f}c "
            f"{lk.get('mean_tip_error_m', float('nan')) * 100:11.2f}c "
            f"{lk.get('max_tip_error_m', float('nan')) * 100:10.2f}c"
        )
    lines.append("(c = cm; paper figures are hardware results)")
    return "\n".join(lines)
