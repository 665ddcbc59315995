"""`create_app(runtime, runner)`: the FastAPI application of `sopra serve`.

It runs on the runtime's loop (uvicorn as a task), so handlers call the runtime directly;
all of them are `async` for that reason. Routes live under `/api` (one router per
resource), the landing page at `/`, the OpenAPI document at `/openapi.json`, docs at `/docs`.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from importlib import metadata, resources
from pathlib import Path

from fastapi import APIRouter, FastAPI, HTTPException
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from webapp.api import (
    config,
    errors,
    gripper,
    health,
    lease,
    prismatic,
    robots,
    safety,
    scene,
    state,
    target,
    tasks,
    telemetry,
    workspace,
)
from webapp.api.deps import CLIENT_HEADER
from webapp.api.recording import RecordRequests
from webapp.api.workspace_cache import WorkspaceCache
from webapp.core.runtime import Runtime
from webapp.core.task_runner import TaskRunner

STATIC_DIR = Path(str(resources.files("static")))  # the landing page, shipped as package data
"""The repository's `static/` (landing page, meshes)."""
MAX_BODY_BYTES = 64 * 1024
"""Largest request body accepted; every request here is a few hundred bytes."""
ROUTERS = (
    health,
    config,
    state,
    scene,
    target,
    prismatic,
    gripper,
    workspace,
    tasks,
    safety,
    lease,
    robots,
)
DESCRIPTION = """\
REST API of **sopra-teleop**, the teleoperation server of the SoPrA soft arm on its soft
prismatic base. SI units everywhere (m, Pa, s, rad); world frame z up, origin at the mount.

Errors are JSON `{"detail": "..."}`; validation errors (422) add `errors`, one per field.
Access: with an operator token (`sopra serve --token`, or generated and printed at
start-up whenever `--host` is not a loopback address), mutating requests need
`Authorization: Bearer <token>` (401 without, 403 wrong); reading stays open, and the
e-stop never needs a token. One client commands at a time: the control lease
(`/api/lease`); name your client with the `X-Sopra-Client` header on every command.
"""


def _version() -> str:
    try:
        return metadata.version("sopra-teleop")
    except metadata.PackageNotFoundError:
        return "0+unknown"


def close_streams(app: FastAPI) -> None:
    """End the telemetry streams (call before stopping uvicorn: it waits for open responses)."""
    app.state.streams_closing.set()


def create_app(
    runtime: Runtime, runner: TaskRunner, *, workspace_cache: WorkspaceCache | None = None
) -> FastAPI:
    """The API on `runtime` (started) and `runner`; the workspace is computed at startup."""
    cache = workspace_cache or WorkspaceCache(runtime, runtime.settings.workspace_samples)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        control = runtime.control
        cache.start(first=control.controller.prismatic_enabled if control else True)
        try:
            yield
        finally:
            close_streams(app)
            await cache.close()

    app = FastAPI(
        title="sopra-teleop",
        version=_version(),
        description=DESCRIPTION,
        lifespan=lifespan,
    )
    app.state.runtime = runtime
    app.state.runner = runner
    app.state.workspace = cache
    app.state.streams_closing = asyncio.Event()
    app.state.loop_summary = state.LoopSummaryCache()
    errors.install(app, MAX_BODY_BYTES)
    app.add_middleware(RecordRequests, recorder=runtime.recorder)
    app.add_middleware(state.AnswerStateFirst, runtime=runtime, loop_summary=app.state.loop_summary)
    origins = list(runtime.settings.cors_origins)
    if origins:  # added last, so outermost: error responses carry the headers too
        app.add_middleware(
            CORSMiddleware,
            allow_origins=origins,
            allow_methods=["GET", "POST", "PUT", "DELETE"],
            allow_headers=["Authorization", "Content-Type", CLIENT_HEADER],
        )

    api = APIRouter(prefix="/api")
    for module in ROUTERS:
        api.include_router(module.router)
    api.include_router(telemetry.router)
    app.include_router(api)

    @app.get("/", response_class=FileResponse, tags=["landing page"])
    async def landing_page() -> FileResponse:
        """Live status, links to the 3D view and to these docs."""
        page = STATIC_DIR / "index.html"
        if not page.is_file():
            raise HTTPException(404, f"landing page not found at {page}")
        return FileResponse(page, media_type="text/html")

    if STATIC_DIR.is_dir():
        app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    return app
