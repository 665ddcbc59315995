"""Task runner: a queue of scripted tasks, one at a time, on the runtime's loop.

Tasks: the paper's trajectories (helix, circle, line) and pick-and-place (approach above,
descend with the prismatic joint, close the gripper, lift, carry, place, release, retreat).
Every waypoint is checked for reachability before the arm moves toward it; an unreachable
one fails the task with the planner's reason. Cancelling holds the arm where it is. An
e-stop or the safe state during a task fails it with that reason.
"""

from __future__ import annotations

import asyncio
import math
import time
import uuid
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from control.trajectories import PAPER_SHAPES, PointToPoint, Trajectory
from webapp.runtime import Runtime

Array = NDArray[np.float64]
APPROACH_M = 0.04
"""Height above the grasp and place points from which the arm descends [m]."""
DEFAULT_OBJECT_HEIGHT_M = 0.03


class TaskStatus(StrEnum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"
    interrupted = "interrupted"


FINAL = {TaskStatus.succeeded, TaskStatus.failed, TaskStatus.cancelled, TaskStatus.interrupted}


class TaskFailedError(Exception):
    """A task cannot go on; the message says why."""


@dataclass
class Task:
    """One submitted task and its life cycle."""

    kind: str
    spec: dict[str, Any]
    id: str = field(default_factory=lambda: uuid.uuid4().hex[:12])
    status: TaskStatus = TaskStatus.queued
    created_ns: int = field(default_factory=time.time_ns)
    started_ns: int | None = None
    finished_ns: int | None = None
    error: str | None = None
    progress: str = "queued"
    result: dict[str, Any] = field(default_factory=dict)


class TaskRunner:
    """Runs tasks in submission order; `run()` is a long-lived task on the loop."""

    def __init__(self, runtime: Runtime) -> None:
        self.runtime = runtime
        self.tasks: dict[str, Task] = {}
        self._queue: asyncio.Queue[str] = asyncio.Queue()
        self._current: tuple[Task, asyncio.Task[None]] | None = None

    # --- API -------------------------------------------------------------------------------
    def submit(self, kind: str, spec: dict[str, Any]) -> Task:
        task = Task(kind=kind, spec=spec)
        self.tasks[task.id] = task
        self._queue.put_nowait(task.id)
        self.runtime.event("task", f"task {task.id} ({kind}) queued", id=task.id)
        return task

    def cancel(self, task_id: str) -> Task:
        """Cancel a queued or running task (KeyError for an unknown id)."""
        task = self.tasks[task_id]
        if task.status == TaskStatus.queued:
            self._finish(task, TaskStatus.cancelled, "cancelled before it started")
        elif task.status == TaskStatus.running and self._current is not None:
            self._current[1].cancel()
        return task

    def list(self) -> list[Task]:
        return list(self.tasks.values())

    # --- running ---------------------------------------------------------------------------
    async def run(self) -> None:
        while True:
            task = self.tasks[await self._queue.get()]
            if task.status != TaskStatus.queued:
                continue
            task.status = TaskStatus.running
            task.started_ns = time.time_ns()
            task.progress = "starting"
            self.runtime.event("task", f"task {task.id} running", id=task.id)
            job = asyncio.create_task(self._execute(task))
            self._current = (task, job)
            try:
                await job
                self._finish(task, TaskStatus.succeeded, None)
            except asyncio.CancelledError:
                self._hold()
                if job.cancelled() and not asyncio.current_task().cancelling():  # type: ignore[union-attr]
                    self._finish(task, TaskStatus.cancelled, "cancelled")
                else:
                    self._finish(task, TaskStatus.interrupted, "server stopping")
                    raise
            except TaskFailedError as exc:
                self._hold()
                self._finish(task, TaskStatus.failed, str(exc))
            except Exception as exc:  # a bug in a task must not stop the runner
                self._hold()
                self._finish(task, TaskStatus.failed, f"internal error: {exc!r}")
            finally:
                self._current = None

    def _finish(self, task: Task, status: TaskStatus, error: str | None) -> None:
        task.status = status
        task.error = error
        task.finished_ns = time.time_ns()
        task.progress = status.value
        detail = f"task {task.id} {status.value}" + (f": {error}" if error else "")
        self.runtime.event("task", detail, id=task.id, status=status.value)

    def _hold(self) -> None:
        control = self.runtime.control
        if control is not None and control.estimator.estimate is not None:
            control.set_target(control.estimator.estimate.p_world_tip)

    async def _execute(self, task: Task) -> None:
        if task.kind == "trajectory":
            await self._trajectory(task)
        elif task.kind == "pick_place":
            await self._pick_place(task)
        else:
            raise TaskFailedError(f"unknown task kind {task.kind!r}")

    # --- building blocks -------------------------------------------------------------------
    def _check_running(self) -> None:
        control = self.runtime.control
        assert control is not None
        if control.estop:
            raise TaskFailedError("e-stop latched")
        if control.mode == "safe":
            reason = "; ".join(control.faults) or "safe state"
            raise TaskFailedError(f"the arm went to the safe state ({reason})")

    def _tip(self) -> Array:
        control = self.runtime.control
        assert control is not None
        est = control.estimator.estimate
        if est is None:
            raise TaskFailedError("no mocap estimate: cannot plan from the current pose")
        return est.p_world_tip

    async def _require_reachable(self, target: Array, what: str) -> None:
        reach = await self.runtime.check_reach(target)
        if not reach.reachable:
            raise TaskFailedError(
                f"{what} {np.round(target, 4).tolist()} m unreachable: {reach.reason}"
            )

    async def _play(self, task: Task, trajectory: Trajectory) -> list[float]:
        """Follow a trajectory to its end, sampling the tip error; returns the errors [m]."""
        control = self.runtime.control
        assert control is not None
        control.play(trajectory)
        t0 = time.monotonic()
        errors = []
        while time.monotonic() - t0 < trajectory.duration_s:
            await asyncio.sleep(0.02)
            self._check_running()
            ref = trajectory.sample(time.monotonic() - t0).position_m
            errors.append(float(np.linalg.norm(ref - self._tip())))
        return errors

    async def _move(self, task: Task, target: Array, what: str, settle_s: float = 0.6) -> None:
        await self._require_reachable(target, what)
        task.progress = what
        move = PointToPoint.between(self._tip(), target, speed_m_s=0.05)
        await self._play(task, move)
        control = self.runtime.control
        assert control is not None
        control.set_target(target)
        t0 = time.monotonic()
        while time.monotonic() - t0 < settle_s or (
            np.linalg.norm(self._tip() - target) > 0.004 and time.monotonic() - t0 < 3.0
        ):
            await asyncio.sleep(0.02)
            self._check_running()

    async def _wait(self, seconds: float) -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            await asyncio.sleep(0.02)
            self._check_running()

    # --- tasks -----------------------------------------------------------------------------
    async def _trajectory(self, task: Task) -> None:
        shape = task.spec["shape"]
        traj = PAPER_SHAPES[shape](**task.spec.get("params", {}))
        points = traj.positions(30)
        for p in points:
            await self._require_reachable(p, f"{shape} point")
        await self._move(task, traj.sample(0.0).position_m, f"moving to the {shape}'s start")
        task.progress = f"tracking the {shape}"
        errors = await self._play(task, traj)
        task.result = {
            "mean_tip_error_m": float(np.mean(errors)) if errors else math.nan,
            "max_tip_error_m": float(np.max(errors)) if errors else math.nan,
        }

    def _object_height(self, near_m: Array) -> float:
        for obj in self.runtime.scene_objects():
            if obj.kind == "object" and math.dist(obj.position_m[:2], near_m[:2]) < 0.03:
                return obj.size_m[2]
        return DEFAULT_OBJECT_HEIGHT_M

    async def _pick_place(self, task: Task) -> None:
        pick = np.asarray(task.spec["pick_m"], dtype=float)
        place = np.asarray(task.spec["place_m"], dtype=float)
        height = self._object_height(pick)
        up = np.array([0.0, 0.0, APPROACH_M])
        grasp = pick + np.array([0.0, 0.0, height])
        release = place + np.array([0.0, 0.0, height + 0.005])
        for point, what in (
            (grasp, "grasp point"),
            (grasp + up, "approach point"),
            (release, "place point"),
            (release + up, "place approach"),
        ):
            await self._require_reachable(point, what)
        self.runtime.set_gripper(False)
        await self._move(task, grasp + up, "approaching above the object")
        await self._move(task, grasp, "descending to the object")
        self.runtime.set_gripper(True)
        task.progress = "closing the gripper"
        await self._wait(0.5)
        await self._move(task, grasp + up, "lifting")
        await self._move(task, release + up, "carrying")
        await self._move(task, release, "descending to the place point")
        self.runtime.set_gripper(False)
        task.progress = "releasing"
        await self._wait(0.4)
        await self._move(task, release + up, "retreating")
