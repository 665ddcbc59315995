"""Dependencies of the routers: the runtime, the task runner, the workspace cache, the
operator token, and the rules every command shares (e-stop, a task owning the arm).

All are `async`, like every handler: FastAPI runs plain `def` ones on a worker thread, and
runtime state is only touched on the loop thread.
"""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from webapp.api.workspace_cache import WorkspaceCache
from webapp.control_loop import ControlLoop
from webapp.runtime import Runtime
from webapp.tasks import Task, TaskRunner, TaskStatus


async def get_runtime(request: Request) -> Runtime:
    return request.app.state.runtime


async def get_runner(request: Request) -> TaskRunner:
    return request.app.state.runner


async def get_workspace(request: Request) -> WorkspaceCache:
    return request.app.state.workspace


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]
RunnerDep = Annotated[TaskRunner, Depends(get_runner)]
WorkspaceDep = Annotated[WorkspaceCache, Depends(get_workspace)]


async def get_control(runtime: RuntimeDep) -> ControlLoop:
    """The running control loop (503 before `Runtime.start()`)."""
    if runtime.control is None:
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE, "the control loop is not running yet; retry"
        )
    return runtime.control


ControlDep = Annotated[ControlLoop, Depends(get_control)]

_bearer = HTTPBearer(auto_error=False, description="the token `sopra serve --token` was given")


async def require_operator(
    runtime: RuntimeDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """With `--token`, mutating requests must carry `Authorization: Bearer <token>`."""
    token = runtime.settings.token
    if not token:
        return
    given = credentials.credentials if credentials is not None else ""
    if not hmac.compare_digest(given.encode(), token.encode()):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "this server needs the operator token: send `Authorization: Bearer <token>` "
            "(the value given to `sopra serve --token`)"
            if not given
            else "wrong operator token",
            headers={"WWW-Authenticate": "Bearer"},
        )


OperatorDep = Depends(require_operator)


def running_task(runner: TaskRunner) -> Task | None:
    """The task that owns the arm right now, if any."""
    return next((t for t in runner.tasks.values() if t.status == TaskStatus.running), None)


async def require_armed(control: ControlDep) -> None:
    """409 while the e-stop is latched."""
    if control.estop:
        raise HTTPException(
            status.HTTP_409_CONFLICT, "e-stop latched: POST /api/reset to re-arm first"
        )


async def require_arm_free(runner: RunnerDep) -> None:
    """409 while a task runs: it owns the target, the prismatic joint and the gripper."""
    task = running_task(runner)
    if task is not None:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"task {task.id} ({task.kind}) is running and owns the arm: "
            f"wait for it or cancel it with DELETE /api/tasks/{task.id}",
        )
