"""`GET /api/state`: the telemetry/state message, fresh, plus the control loop's timing."""

from __future__ import annotations

import asyncio
import time
from typing import Annotated, Any

import msgspec
from fastapi import APIRouter, Depends, Query, Request, Response
from starlette.types import ASGIApp, Receive, Scope, Send

from webapp.api.deps import ControlDep, RuntimeDep
from webapp.api.schemas import LoopTimingPublic, StatePublic
from webapp.core.control_loop import ControlLoop
from webapp.core.loop_stats import LoopStats
from webapp.core.runtime import Runtime

router = APIRouter(tags=["state"])
LOOP_SUMMARY_TTL_S = 0.5
"""The loop statistics in a state are at most this old [s]."""


class LoopSummaryCache:
    """`LoopStats.summary()` off the loop thread, reused for `LOOP_SUMMARY_TTL_S`.

    On full windows (20 000 steps) the percentiles take ~6 ms: on the loop that would be more
    than a control period per request. Here the API's thread only copies the windows
    (`LoopStats.copy`, ~0.5 ms) and a worker thread computes.
    """

    def __init__(self) -> None:
        self._value: dict[str, Any] | None = None
        self._at = -float("inf")
        self._pending: asyncio.Future[dict[str, Any]] | None = None

    async def get(self, control: ControlLoop) -> dict[str, Any]:
        if self._value is not None and time.monotonic() - self._at < LOOP_SUMMARY_TTL_S:
            return self._value
        if self._pending is None:
            copy = control.stats.copy()  # ~0.5 ms for full windows; the percentiles elsewhere
            self._pending = asyncio.ensure_future(asyncio.to_thread(copy.summary))
        pending = self._pending
        try:
            value = await asyncio.shield(pending)
        finally:
            if self._pending is pending and pending.done():
                self._pending = None
        self._value, self._at = value, time.monotonic()
        return value


async def get_loop_summary(request: Request) -> LoopSummaryCache:
    return request.app.state.loop_summary


async def state_document(
    runtime: Runtime, control: ControlLoop, loop_summary: LoopSummaryCache
) -> bytes:
    """The JSON of `GET /api/state`, encoded once per new state or loop summary."""
    loop = await loop_summary.get(control)
    # The newest telemetry/state (≤ 20 ms old) unless a command came after it: then a fresh
    # one, so a client sees its own change. Sharing it keeps the control loop's lock and the
    # CPU free for the loop while monitors poll.
    snap = runtime.snapshot
    current = snap.state if snap and snap.state.t_ns > runtime.changed_ns else runtime.state()
    cache = _encoded
    if cache[0] is not current or cache[1] is not loop:
        out = msgspec.structs.asdict(current)
        out["loop"] = loop
        # Encoded here, not by FastAPI: validating the StatePublic it documents would double
        # this endpoint's cost (the fields are the same struct's).
        cache[:] = [current, loop, msgspec.json.encode(out)]
    return cache[2]


@router.get("/state", response_model=StatePublic)
async def state(
    runtime: RuntimeDep,
    control: ControlDep,
    loop_summary: Annotated[LoopSummaryCache, Depends(get_loop_summary)],
) -> Response:
    """Configuration, tip and target [m], pressures [Pa], mode, faults, ages [s], and `loop`:
    the control loop's steps, misses and timing percentiles [µs] (at most 0.5 s old)."""
    body = await state_document(runtime, control, loop_summary)
    return Response(body, media_type="application/json")


@router.get("/loop/timing", response_model=LoopTimingPublic)
async def loop_timing(
    control: ControlDep,
    last: Annotated[
        int, Query(ge=1, description="the newest steps run to cover")
    ] = LoopStats.window,
) -> LoopTimingPublic:
    """Compute and start-lateness percentiles [µs] of the loop's last `last` steps run (at
    most its window, 20 000 by default): the figures of a phase a script just timed, where
    `GET /api/state` gives the whole window's."""
    # On a worker thread: it reads only the newest samples, the percentiles hold the GIL.
    return LoopTimingPublic(**await asyncio.to_thread(control.stats.timing, last))


class AnswerStateFirst:
    """ASGI middleware: `GET /api/state` answered before routing, dependencies and the other
    middleware, with the route's document.

    Monitors and scripts poll this endpoint; FastAPI's per-request machinery around it cost
    about twice what the answer itself does. Everything else, and this path while the loop
    is not running (503), goes on to the app; the route stays for the OpenAPI document.
    """

    def __init__(self, app: ASGIApp, runtime: Runtime, loop_summary: LoopSummaryCache) -> None:
        self.app = app
        self.runtime = runtime
        self.loop_summary = loop_summary

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        control = self.runtime.control
        if (
            control is None
            or scope["type"] != "http"
            or scope["path"] != "/api/state"
            or scope["method"] != "GET"
        ):
            await self.app(scope, receive, send)
            return
        body = await state_document(self.runtime, control, self.loop_summary)
        headers = [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(body))]
        await send({"type": "http.response.start", "status": 200, "headers": headers})
        await send({"type": "http.response.body", "body": body})


_encoded: list[Any] = [None, None, b""]
"""(state, loop summary, their JSON) of the last answer."""
