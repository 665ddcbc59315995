"""Dependencies of the routers: the runtime, the task runner, the workspace cache, the
operator token, the control lease, and the rules every command shares (e-stop, a task
owning the arm).

All are `async`, like every handler: FastAPI runs plain `def` ones on a worker thread, and
runtime state is only touched on the loop thread.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Header, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from webapp.api.workspace_cache import WorkspaceCache
from webapp.core.access import token_matches
from webapp.core.control_loop import ControlLoop
from webapp.core.lease import LeaseHeldError
from webapp.core.runtime import Runtime
from webapp.core.task_runner import Task, TaskRunner, TaskStatus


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
CLIENT_HEADER = "X-Sopra-Client"
"""Header naming a REST client for the control lease (`webapp.core.lease`)."""


async def require_token(
    runtime: RuntimeDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """With a token (`--token`, or any non-loopback `--host`), mutating requests must carry
    `Authorization: Bearer <token>`: 401 without it, 403 with a wrong one."""
    token = runtime.settings.token
    if not token:
        return
    if credentials is None or not credentials.credentials:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "this server needs the operator token: send `Authorization: Bearer <token>` "
            "(the value given to `sopra serve --token`, or printed when it started)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    if not token_matches(credentials.credentials, token):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "wrong operator token")


TokenDep = Depends(require_token)


async def client_id(
    request: Request,
    client: Annotated[
        str | None,
        Header(
            alias=CLIENT_HEADER,
            min_length=1,
            max_length=64,
            pattern=r"^[A-Za-z0-9._:@/+-]+$",
            description="who is commanding, for the control lease (see `/api/lease`); "
            "without it the client is `anonymous@<its address>`",
        ),
    ] = None,
) -> str:
    """The lease's id of the client sending this request."""
    if client:
        return client
    host = request.client.host if request.client is not None else "unknown"
    return f"anonymous@{host}"


ClientDep = Annotated[str, Depends(client_id)]


def lease_conflict(exc: LeaseHeldError) -> HTTPException:
    """409 naming the holder of the control lease."""
    return HTTPException(
        status.HTTP_409_CONFLICT,
        f"{exc}: wait for it to lapse, or ask its holder to DELETE /api/lease "
        f"(identify yourself with the {CLIENT_HEADER} header; GET /api/lease shows the holder)",
    )


async def require_operator(
    runtime: RuntimeDep, client: ClientDep, _token: Annotated[None, TokenDep]
) -> None:
    """A command: the operator token (if any), then the control lease (409 while another
    client holds it; a free lease is taken implicitly for a moment)."""
    try:
        runtime.lease.use(client)
    except LeaseHeldError as exc:
        raise lease_conflict(exc) from None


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
