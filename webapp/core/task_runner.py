"""Task runner: a queue of scripted tasks, one at a time, on the runtime's loop.

Tasks: the paper's trajectories (helix, circle, line) and pick-and-place (approach above,
descend with the prismatic joint, close the gripper, lift, carry, place, release, retreat).
A pick-and-place watches its object in the mocap. It fails when the mocap sees no object
at the pick point (before the arm moves), when the object did not rise with the gripper,
when it fell while carried, when the gripper did not let it go, or when it lies farther
than `PLACE_TOLERANCE_M` from the place point after the release. An object the mocap does
not see when the task starts is not watched, and the figures in the task's result are None.

Every waypoint is checked for reachability before the arm moves toward it; an unreachable
one fails the task with the planner's reason. Cancelling holds the arm where it is. An
e-stop, or the safe state without a latched fault, fails the task with that reason.

A latched fault (valve bridge lost, mocap stale > 500 ms; the arm is vented) pauses the
running task instead: its status stays `running`, its `progress` reads "paused: <fault>
(POST /api/reset resumes)". After the operator re-arms, the step it was in starts over from
the measured pose (a move re-plans from the current tip; a trajectory is tracked again from
its start; a wait goes on). An e-stop while paused, or no re-arm within `PAUSE_TIMEOUT_S`,
fails it saying so.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
import uuid
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from control.trajectories import PAPER_SHAPES, PointToPoint, Trajectory
from webapp.core.recording import as_client
from webapp.core.runtime import Runtime, SceneObjectInfo
from webapp.core.task_store import RESTART_REASON, TaskStore

Array = NDArray[np.float64]
APPROACH_M = 0.04
"""Height above the grasp and place points from which the arm descends [m]."""
DEFAULT_OBJECT_HEIGHT_M = 0.03
"""Height of an object picked where the scene knows none [m]."""
PICK_RADIUS_M = 0.03
"""The object picked is the scene object whose bottom centre is this close to the pick
point, horizontally [m]."""
HELD_SAG_M = 0.015
"""A held object is seen no more than this below where the gripper holds it [m]."""
PLACE_TOLERANCE_M = 0.02
"""A placed object lies this close to the place point, horizontally [m]."""
SEEN_WAIT_S = 0.5
"""A check waits this long for the object to be seen in the mocap [s]."""
PAUSE_TIMEOUT_S = 300.0
"""A task paused by a latched fault fails when nobody re-arms within this time [s]."""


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


class _ResumedError(Exception):
    """The arm was re-armed after a pause: the current step starts over from the measured pose."""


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
    """Runs tasks in submission order; `run()` is a long-lived task on the loop.

    With a `store`, every task is saved when submitted and on every status change, and the
    tasks of earlier server runs are listed too: those left queued or running are marked
    `interrupted` ("server restarted") and never resumed."""

    def __init__(self, runtime: Runtime, store: TaskStore | None = None) -> None:
        self.runtime = runtime
        self.store = store
        self.tasks: dict[str, Task] = {}
        self._queue: asyncio.Queue[str] = asyncio.Queue()
        self._current: tuple[Task, asyncio.Task[None]] | None = None
        if store is not None:
            interrupted = store.interrupt_unfinished()
            for row in store.load():
                values = row._asdict()
                del values["run_id"]
                self.tasks[row.id] = Task(**values | {"status": TaskStatus(row.status)})
            for task_id in interrupted:
                detail = f"task {task_id} interrupted: {RESTART_REASON}"
                self.runtime.event("task", detail, id=task_id, status="interrupted")

    def _save(self, task: Task) -> None:
        """Persist `task` (raises on a storage error: the caller decides)."""
        if self.store is not None:
            self.store.save(**vars(task) | {"status": task.status.value})

    def _save_transition(self, task: Task) -> None:
        try:
            self._save(task)
        except Exception as exc:  # the arm must not stop over a full disk
            self.runtime.event("error", f"task {task.id} not stored: {exc}", id=task.id)

    # --- API -------------------------------------------------------------------------------
    def submit(self, kind: str, spec: dict[str, Any]) -> Task:
        """Queue a task; it is stored (with a store) before this returns."""
        self.runtime.recorder.command("task_submit", kind=kind, spec=spec)
        task = Task(kind=kind, spec=spec)
        self._save(task)
        self.tasks[task.id] = task
        self._queue.put_nowait(task.id)
        self.runtime.event("task", f"task {task.id} ({kind}) queued", id=task.id)
        return task

    def cancel(self, task_id: str) -> Task:
        """Cancel a queued or running task (KeyError for an unknown id)."""
        self.runtime.recorder.command("task_cancel", id=task_id)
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
            self._save_transition(task)
            self.runtime.event("task", f"task {task.id} running", id=task.id)
            with as_client(f"task {task.id}"):  # its commands are attributed to it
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
        self._save_transition(task)
        detail = f"task {task.id} {status.value}" + (f": {error}" if error else "")
        self.runtime.event("task", detail, id=task.id, status=status.value)

    def _hold(self) -> None:
        control = self.runtime.control
        if control is None:
            return
        estimate = control.estimator.estimate  # once: the loop resets it to None after a gap
        if estimate is not None:
            control.set_target(estimate.p_world_tip)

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

    async def _checkpoint(self) -> None:
        """`_check_running`, except that a latched fault pauses until re-arm (then raises
        _ResumedError) instead of failing."""
        control = self.runtime.control
        assert control is not None
        # One step's latches and mode, not two steps' (a step latches, then sets the mode).
        with control.lock:
            if not control.latched or control.estop or self._current is None:
                self._check_running()
                return
            reason = "; ".join(control.latched)
        task = self._current[0]
        before, task.progress = task.progress, f"paused: {reason} (POST /api/reset resumes)"
        self.runtime.event("task", f"task {task.id} paused: {reason}", id=task.id)
        t0 = time.monotonic()
        while control.latched or control.mode == "safe":
            if control.estop:
                raise TaskFailedError(f"e-stop latched while paused ({reason})")
            if time.monotonic() - t0 > PAUSE_TIMEOUT_S:
                raise TaskFailedError(f"paused {PAUSE_TIMEOUT_S:.0f} s, not re-armed ({reason})")
            await asyncio.sleep(0.02)
        task.progress = before
        self.runtime.event("task", f"task {task.id} resumed: {before}", id=task.id)
        raise _ResumedError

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
            await self._checkpoint()
            ref = trajectory.sample(time.monotonic() - t0).position_m
            errors.append(float(np.linalg.norm(ref - self._tip())))
        return errors

    async def _move(self, task: Task, target: Array, what: str, settle_s: float = 0.6) -> None:
        while True:
            try:
                return await self._move_once(task, target, what, settle_s)
            except _ResumedError:
                continue  # re-armed after a pause: re-plan from the measured tip

    async def _move_once(self, task: Task, target: Array, what: str, settle_s: float) -> None:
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
            await self._checkpoint()

    async def _wait(self, seconds: float) -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            await asyncio.sleep(0.02)
            with contextlib.suppress(_ResumedError):  # re-armed: holding, wait on
                await self._checkpoint()

    # --- tasks -----------------------------------------------------------------------------
    async def _trajectory(self, task: Task) -> None:
        shape = task.spec["shape"]
        traj = PAPER_SHAPES[shape](**task.spec.get("params", {}))
        points = traj.positions(30)
        for p in points:
            await self._require_reachable(p, f"{shape} point")
        while True:
            await self._move(task, traj.sample(0.0).position_m, f"moving to the {shape}'s start")
            task.progress = f"tracking the {shape}"
            try:
                errors = await self._play(task, traj)
                break
            except _ResumedError:
                continue  # re-armed after a pause: back to the start, track it again
        task.result = {
            "mean_tip_error_m": float(np.mean(errors)) if errors else math.nan,
            "max_tip_error_m": float(np.max(errors)) if errors else math.nan,
        }

    def _object_at(self, pick_m: Array) -> SceneObjectInfo | None:
        """The pickable object nearest the pick point, within `PICK_RADIUS_M`; None when there
        is none, or TaskFailedError when the mocap sees the nearest one farther away."""
        objects = [obj for obj in self.runtime.scene_objects() if obj.kind == "object"]
        if not objects:
            return None
        nearest = min(objects, key=lambda obj: math.dist(obj.position_m[:2], pick_m[:2]))
        distance = math.dist(nearest.position_m[:2], pick_m[:2])
        if distance < PICK_RADIUS_M:
            return nearest
        if (seen := self.runtime.tracked_position_m(nearest.name)) is not None:
            raise TaskFailedError(
                f"no object at the pick point: the nearest, {nearest.name!r}, is seen "
                f"{distance * 100:.1f} cm from it, at {np.round(seen, 3).tolist()} m"
            )
        return None

    async def _seen_m(self, name: str | None) -> Array | None:
        """The object's position in the mocap [m], waiting up to `SEEN_WAIT_S` for it to be
        seen; None for no object or one the mocap does not see."""
        if name is None:
            return None
        t0 = time.monotonic()
        while (seen := self.runtime.tracked_position_m(name)) is None:
            if time.monotonic() - t0 >= SEEN_WAIT_S:
                return None
            await asyncio.sleep(0.02)
        return seen

    async def _check_held(
        self,
        task: Task,
        name: str | None,
        lay: Array | None,
        held_m: float,
        key: str,
        *,
        failure: str,
    ) -> None:
        """The object seen no more than `HELD_SAG_M` below where the gripper holds it, `held_m`
        above where it lay (`lay`); how far above that it is seen is the result's `key`. Else
        TaskFailedError(`failure`). Nothing to check for an object not watched (None)."""
        if lay is None or (seen := await self._seen_m(name)) is None:
            return
        risen = task.result[key] = float(seen[2] - lay[2])
        if risen < held_m - HELD_SAG_M:
            raise TaskFailedError(
                f"{failure}: it is seen {risen * 100:.1f} cm above where it lay, not "
                f"{held_m * 100:.1f} cm as held, at {np.round(seen, 3).tolist()} m"
            )

    async def _pick_place(self, task: Task) -> None:
        pick = np.asarray(task.spec["pick_m"], dtype=float)
        place = np.asarray(task.spec["place_m"], dtype=float)
        obj = self._object_at(pick)
        name = obj.name if obj is not None else None
        height = obj.size_m[2] if obj is not None else DEFAULT_OBJECT_HEIGHT_M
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
        task.result = {
            "object": name,
            "lifted_m": None,
            "carried_m": None,
            "place_error_m": None,
            "released_m": None,
        }
        # Tracked at the start or never: an untracked object costs no waits later.
        seen_first = await self._seen_m(name)
        watched = name if seen_first is not None else None
        self.runtime.set_gripper(False)
        await self._move(task, grasp + up, "approaching above the object")
        await self._move(task, grasp, "descending to the object")
        # Where it lies, as the gripper reaches it (its markers may be hidden now: then as
        # the task found it).
        before = await self._seen_m(watched)
        lay = before if before is not None else seen_first
        held_carried = float((release + up - grasp)[2])  # above where it lay, while carried
        self.runtime.set_gripper(True)
        task.progress = "closing the gripper"
        await self._wait(0.5)
        await self._move(task, grasp + up, "lifting")
        failure = f"the gripper did not hold the {watched}"
        await self._check_held(task, watched, lay, APPROACH_M, "lifted_m", failure=failure)
        await self._move(task, release + up, "carrying")
        failure = f"the {watched} fell while carried"
        await self._check_held(task, watched, lay, held_carried, "carried_m", failure=failure)
        await self._move(task, release, "descending to the place point")
        self.runtime.set_gripper(False)
        task.progress = "releasing"
        await self._wait(0.4)
        await self._move(task, release + up, "retreating")
        if (placed := await self._seen_m(watched)) is None or lay is None:
            return
        risen = task.result["released_m"] = float(placed[2] - lay[2])
        error = task.result["place_error_m"] = math.dist(placed[:2], place[:2])
        if risen > held_carried - HELD_SAG_M / 2:  # still where the gripper holds it
            raise TaskFailedError(
                f"the gripper did not release the {watched}: after the retreat it is seen "
                f"{risen * 100:.1f} cm above where it lay, at {np.round(placed, 3).tolist()} m"
            )
        if error > PLACE_TOLERANCE_M:
            raise TaskFailedError(
                f"the {watched} lies {error * 100:.1f} cm from the place point "
                f"(tolerance {PLACE_TOLERANCE_M * 100:.0f} cm), seen at "
                f"{np.round(placed, 3).tolist()} m"
            )
