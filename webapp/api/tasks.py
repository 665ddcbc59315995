"""`/api/tasks`: submit the paper's trajectories and pick-and-place, poll them, cancel them.

Tasks run one at a time in submission order (`TaskRunner`). A submitted task is accepted
(202) once its body is valid; reachability is checked by the runner before the arm moves,
and an unreachable waypoint fails the task with the planner's reason.
"""

from __future__ import annotations

import asyncio
import sqlite3
import time
from typing import Annotated, Any

from fastapi import APIRouter, Body, Depends, HTTPException, Query, Response, status

from webapp.api.deps import OperatorDep, RunnerDep, require_armed
from webapp.api.schemas import (
    INVALID,
    UNAUTHORIZED,
    ErrorPublic,
    PickPlaceTaskCreate,
    TaskCreate,
    TaskListPublic,
    TaskPublic,
    TaskStatusName,
)
from webapp.core.task_runner import FINAL, Task, TaskRunner

router = APIRouter(prefix="/tasks", tags=["tasks"])
CANCEL_WAIT_S = 2.0
"""How long `DELETE` waits for a running task to stop before answering [s]."""
_NOT_FOUND = {**INVALID, 404: {"model": ErrorPublic, "description": "no task with this id"}}


def task_public(task: Task) -> TaskPublic:
    return TaskPublic(
        id=task.id,
        kind=task.kind,
        status=task.status.value,
        spec=task.spec,
        progress=task.progress,
        error=task.error,
        result=task.result,
        created_ns=task.created_ns,
        started_ns=task.started_ns,
        finished_ns=task.finished_ns,
        url=f"/api/tasks/{task.id}",
    )


def _spec(body: Any) -> tuple[str, dict[str, Any]]:
    """The runner's (kind, spec) of a validated body."""
    if isinstance(body, PickPlaceTaskCreate):
        return "pick_place", {"pick_m": list(body.pick_m), "place_m": list(body.place_m)}
    params = body.params.model_dump(exclude_none=True) if body.params is not None else {}
    # the trajectory dataclasses take tuples for their vector fields
    params = {k: tuple(v) if isinstance(v, list) else v for k, v in params.items()}
    return "trajectory", {"shape": body.shape, "params": params}


def _get(runner: TaskRunner, task_id: str) -> Task:
    task = runner.tasks.get(task_id)
    if task is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            f"no task with id {task_id!r} (GET /api/tasks lists the known tasks)",
        )
    return task


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=TaskPublic,
    dependencies=[OperatorDep, Depends(require_armed)],
    responses={
        **INVALID,
        **UNAUTHORIZED,
        409: {
            "model": ErrorPublic,
            "description": "e-stop latched, or another client holds the lease",
        },
        503: {"model": ErrorPublic, "description": "the task store cannot be written"},
    },
)
async def create_task(
    body: Annotated[TaskCreate, Body()], runner: RunnerDep, response: Response
) -> TaskPublic:
    """Queue a trajectory (`shape`, optional `params` overriding its geometry and timing)
    or a pick-and-place (`pick_m`: the object's bottom centre, `place_m`: where it goes)."""
    kind, spec = _spec(body)
    try:
        task = runner.submit(kind, spec)  # stored before the 202
    except sqlite3.Error as exc:
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE,
            f"the task could not be stored ({exc}); nothing was queued: check the data "
            "directory (sopra serve --data-dir) and retry",
        ) from None
    response.headers["Location"] = f"/api/tasks/{task.id}"
    return task_public(task)


@router.get("", response_model=TaskListPublic, responses=INVALID)
async def list_tasks(
    runner: RunnerDep, status_: Annotated[TaskStatusName | None, Query(alias="status")] = None
) -> TaskListPublic:
    """All tasks, oldest first, with those stored by earlier server runs (a task a restart
    cut short is `interrupted`); optionally only those in one status."""
    tasks = [t for t in runner.list() if status_ is None or t.status.value == status_]
    return TaskListPublic(tasks=[task_public(t) for t in tasks])


@router.get("/{task_id}", response_model=TaskPublic, responses=_NOT_FOUND)
async def get_task(task_id: str, runner: RunnerDep) -> TaskPublic:
    return task_public(_get(runner, task_id))


@router.delete(
    "/{task_id}",
    response_model=TaskPublic,
    dependencies=[OperatorDep],
    responses={
        **_NOT_FOUND,
        **UNAUTHORIZED,
        409: {
            "model": ErrorPublic,
            "description": "the task has already finished, or another client holds the lease",
        },
    },
)
async def cancel_task(task_id: str, runner: RunnerDep) -> TaskPublic:
    """Cancel a queued or running task; the arm holds where it is. Answers once it stopped."""
    task = _get(runner, task_id)
    if task.status in FINAL:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"task {task_id} already {task.status.value}: there is nothing to cancel",
        )
    runner.cancel(task_id)
    deadline = time.monotonic() + CANCEL_WAIT_S
    while task.status not in FINAL and time.monotonic() < deadline:
        await asyncio.sleep(0.01)
    return task_public(task)
