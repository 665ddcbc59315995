"""`sopra experiment tasks`: the paper's two pick tasks in simulation, through the served path.

(1) `pick_place_table`: the object from one spot on the table to another;
(2) `pick_from_container`: the object out of `tape_roll_1` into `tape_roll_2`.

Each run goes through the same `TaskRunner` the REST API uses, on a live `Runtime` (Zenoh
link and control loop in real time), against the simulated plant as a bridge in a child
process (`webapp.experiments.live_cell.LiveCell`), linked over Zenoh on loopback like
`sopra serve` and `sopra bridge sim`, with a pipe that reads the plant's true object pose.
Success is judged from that pose, not from the task's status: the object must rest inside
the target roll (`Scene.inside`) or within `PLACE_TOLERANCE_M` of the place point on the
table (the tolerance the task checks against the mocap).

Like the paper ("object location was hardcoded"), the task is given the nominal pick point;
each run moves the object's true start position by up to `JITTER_M` (seeded, uniform in a
disc), which the grasp must tolerate. Between runs the object is put back by moving it in
the plant's scene (the gripper open, nothing held).

Then the same runs with the prismatic joint locked fully contracted (q_p = 0, as the arm
without it): expected to fail, with the task's reason (a waypoint out of reach).
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from control.description import RobotDescription
from hw.scene import Scene, default_scene
from hw.sim.config import PlantConfig
from webapp.core.task_runner import PLACE_TOLERANCE_M
from webapp.experiments.live_cell import OBJECT, LiveCell
from webapp.experiments.plant_summary import plant_lines

Array = NDArray[np.float64]
Progress = Callable[[str], None]

JITTER_M = 0.004
"""Largest offset of the object's true start from its nominal position [m]."""
RUN_TIMEOUT_S = 90.0
PAPER_RESULT = {"runs": 10, "successes": 10}
"""The paper's hardware result for each task (10 of 10)."""


@dataclass(frozen=True)
class PickTask:
    """One of the paper's pick tasks: where the object starts and where it must end."""

    name: str
    start_xy_m: tuple[float, float]
    """Nominal start of the object's bottom centre (x, y) on the table [m]."""
    place_xy_m: tuple[float, float]
    """Place point (x, y) on the table [m]."""
    target_container: str | None = None
    """The roll the object must end inside (None: within tolerance of the place point)."""
    description: str = ""


def paper_tasks(scene: Scene | None = None) -> dict[str, PickTask]:
    """The two tasks, at the nominal positions of `scene` (default: `default_scene()`; never
    pass a live scene, its object has moved). Chosen: the object's default spot, a free
    spot 8 cm away from it, and the two tape rolls."""
    scene = scene or default_scene()
    obj = scene.get(OBJECT).position_m
    roll_1 = scene.get("tape_roll_1").position_m
    roll_2 = scene.get("tape_roll_2").position_m
    return {
        "pick_place_table": PickTask(
            "pick_place_table",
            (float(obj[0]), float(obj[1])),
            (0.02, -0.06),
            None,
            "object from the table to another spot on the table",
        ),
        "pick_from_container": PickTask(
            "pick_from_container",
            (float(roll_1[0]), float(roll_1[1])),
            (float(roll_2[0]), float(roll_2[1])),
            "tape_roll_2",
            "object out of tape_roll_1 into tape_roll_2",
        ),
    }


def judge(scene: Scene, task: PickTask) -> tuple[bool, str, float]:
    """Success from the plant's scene (`LiveCell.scene` after a snapshot): (success, reason
    if not, distance of the object from the place point [m])."""
    obj = scene.get(OBJECT).position_m
    place = np.array(task.place_xy_m)
    distance = float(np.linalg.norm(obj[:2] - place))
    if scene.held == OBJECT:
        return False, "the object is still in the gripper", distance
    if task.target_container is not None:
        if scene.inside(OBJECT, task.target_container):
            return True, "", distance
        where = "on the table" if obj[2] < scene.table_z_m + 1e-6 else f"at z {obj[2]:.3f} m"
        return (
            False,
            f"the object is not inside {task.target_container} ({distance * 100:.1f} cm from its "
            f"centre, {where})",
            distance,
        )
    on_table = abs(obj[2] - scene.table_z_m) < 1e-6
    if distance <= PLACE_TOLERANCE_M and on_table:
        return True, "", distance
    return (
        False,
        f"the object rests {distance * 100:.1f} cm from the place point"
        + ("" if on_table else f" at z {obj[2]:.3f} m, not on the table"),
        distance,
    )


async def run_pick_task(
    cell: LiveCell,
    task: PickTask,
    start_xy_m: Array,
    pick_xy_m: Array | None = None,
) -> dict[str, Any]:
    """One run: the object put at `start_xy_m`, the task told to pick at `pick_xy_m` (default:
    the nominal start) and place at the task's place point; judged from the plant."""
    await cell.place_object(start_xy_m)
    z = cell.scene.table_z_m
    pick = np.array(task.start_xy_m if pick_xy_m is None else pick_xy_m, dtype=float)
    spec = {
        "kind": "pick_place",
        "pick_m": [float(pick[0]), float(pick[1]), z],
        "place_m": [float(task.place_xy_m[0]), float(task.place_xy_m[1]), z],
    }
    t0 = time.monotonic()
    done, fault = await cell.run_task(spec, RUN_TIMEOUT_S)
    snap = await cell.snapshot()
    success, reason, distance = judge(cell.scene, task)
    if not success and fault:
        reason = f"the safe state latched during the task ({fault}): run stopped"
    elif not success and done.error:
        reason = f"task {done.status.value}: {done.error}"
    elif not success:
        reason = f"task reported {done.status.value}, but {reason}"
    return {
        "success": success,
        "reason": reason,
        "task_status": done.status.value,
        "task_error": done.error,
        "task_result": done.result,
        "latched_fault": fault,
        "object_start_m": [float(start_xy_m[0]), float(start_xy_m[1]), z],
        "object_final_m": snap.object_m.tolist(),
        "distance_to_place_m": distance,
        "seconds": time.monotonic() - t0,
    }


def _summary(runs: list[dict[str, Any]]) -> dict[str, Any]:
    failures = [
        {"run": i, "reason": r["reason"], "task_status": r["task_status"]}
        for i, r in enumerate(runs)
        if not r["success"]
    ]
    reasons: dict[str, int] = {}
    for f in failures:
        reasons[f["reason"]] = reasons.get(f["reason"], 0) + 1
    return {
        "runs": len(runs),
        "successes": sum(r["success"] for r in runs),
        "failures": failures,
        "failure_reasons": reasons,
        "paper": dict(PAPER_RESULT),
        "details": runs,
    }


def start_offsets(runs: int, seed: int, jitter_m: float = JITTER_M) -> Array:
    """Seeded start offsets (runs, 2), uniform in a disc of radius `jitter_m` [m]."""
    rng = np.random.default_rng(seed)
    r = jitter_m * np.sqrt(rng.random(runs))
    a = rng.random(runs) * 2.0 * math.pi
    return np.stack([r * np.cos(a), r * np.sin(a)], axis=1)


async def _run_async(
    description: RobotDescription,
    runs: int,
    seed: int,
    plant: PlantConfig,
    names: list[str],
    progress: Progress,
) -> dict[str, Any]:
    offsets = start_offsets(runs, seed)
    result: dict[str, Any] = {"without_prismatic": {}}
    async with LiveCell(description, plant, seed=seed) as cell:
        tasks = paper_tasks()
        for locked in (False, True):
            if locked:
                q_p = await cell.lock_prismatic_contracted()
                result["without_prismatic"]["locked_extension_m"] = q_p
                progress(f"prismatic joint locked contracted (plant q_p {q_p * 1e3:.1f} mm):")
            else:
                progress("with the prismatic joint:")
            for name in names:
                task = tasks[name]
                out = []
                for i in range(runs):
                    start = np.array(task.start_xy_m) + offsets[i]
                    r = await run_pick_task(cell, task, start)
                    out.append(r)
                    progress(
                        f"  {name} run {i + 1}/{runs}: "
                        + ("success" if r["success"] else f"FAILED ({r['reason']})")
                        + f" [{r['seconds']:.1f} s]"
                    )
                entry = _summary(out)
                entry["task"] = task.description
                (result["without_prismatic"] if locked else result)[name] = entry
        assert cell.runtime.control is not None
        stats = cell.runtime.control.stats.summary()
        result["loop"] = {k: stats[k] for k in ("steps", "misses", "deadline_miss_fraction")}
        result["loop"]["bridge_watchdog_vents"] = (await cell.snapshot()).watchdog_vents
    return result


def run_tasks(
    description: RobotDescription,
    *,
    runs: int = 10,
    seed: int = 0,
    names: list[str] | None = None,
    progress: Progress = lambda _m: None,
    plant: PlantConfig | None = None,
) -> dict[str, Any]:
    """Both tasks `runs` times with and without the prismatic joint against `plant` (default
    mismatch and noise, PCC arm); the command's JSON."""
    if runs < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    plant = plant or PlantConfig()
    names = names or list(paper_tasks())
    result = asyncio.run(_run_async(description, runs, seed, plant, names, progress))
    result.update(
        {
            "simulation": True,
            "mode": "through Zenoh: Runtime + TaskRunner (real time) ↔ simulated plant bridge",
            "seed": seed,
            "start_jitter_m": JITTER_M,
            "place_tolerance_m": PLACE_TOLERANCE_M,
            "plant": dataclasses.asdict(plant),
        }
    )
    return result


def format_report(result: dict[str, Any]) -> str:
    """Human-readable table of a tasks result."""

    lines = [
        f"Pick tasks (SIMULATION, {result['mode']})",
        *plant_lines(result["plant"]),
        f"object start varied by up to {result['start_jitter_m'] * 1e3:.0f} mm (seed "
        f"{result['seed']}); success judged from the plant's object pose",
        "",
        f"{'task':22} {'with prismatic':>15} {'locked (q_p=0)':>15} {'paper (hw)':>11}",
    ]
    locked = result["without_prismatic"]
    reasons = []
    for name in ("pick_place_table", "pick_from_container"):
        if name not in result:
            continue
        r, lk = result[name], locked.get(name, {})
        paper = r["paper"]
        lines.append(
            f"{name:22} {r['successes']:>9}/{r['runs']:<5} "
            f"{lk.get('successes', 0):>9}/{lk.get('runs', 0):<5} "
            f"{paper['successes']:>6}/{paper['runs']}"
        )
        for label, entry in (("with prismatic", r), ("locked", lk)):
            for reason, n in entry.get("failure_reasons", {}).items():
                reasons.append(f"  {name} {label}, {n}×: {reason}")
    if reasons:
        lines += ["failures:", *reasons]
    loop = result.get("loop")
    if loop:
        lines.append(
            f"control loop: {loop['misses']} deadline misses in {loop['steps']} steps; bridge "
            f"watchdog vents (control stalls > valve timeout): {loop['bridge_watchdog_vents']}"
        )
    lines.append("(the paper's figures are hardware results; it reports no runs without the joint)")
    return "\n".join(lines)
