"""`GET /api/telemetry/stream`: server-sent events, one `data: {json}` per telemetry state;
`GET /api/telemetry/events`: the newest mode changes, faults and task transitions.

Each stream has its own bounded queue (`Runtime.subscribe`); a slow client loses its oldest
states, never slows the control loop. States go out in time order: the first is taken fresh
when the stream starts, and states queued before it are dropped. A comment line is sent when
no state came for `HEARTBEAT_S`, so proxies and clients can tell a quiet stream from a dead
one.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request
from fastapi.sse import EventSourceResponse, ServerSentEvent

from hw.messages import TelemetryState
from webapp.api.deps import RuntimeDep
from webapp.api.schemas import INVALID, EventListPublic, EventPublic
from webapp.core.runtime import Runtime

router = APIRouter(prefix="/telemetry", tags=["telemetry"])
HEARTBEAT_S = 2.0
"""Longest silence on a stream before a heartbeat comment [s]."""
RETRY_MS = 1000
"""Reconnection delay the stream asks `EventSource` clients for [ms]."""
SORT_WINDOW_S = 0.5
"""States older than the first are dropped only this long after the stream starts [s]: the
states queued before it arrive within milliseconds, and `t_ns` is wall-clock time, which
may step back (NTP), so a filter kept for good could silence the stream."""


async def subscription(runtime: RuntimeDep) -> AsyncIterator[asyncio.Queue[TelemetryState]]:
    """A telemetry queue for one stream, unsubscribed when the response ends (disconnects
    included: the dependency's exit runs when the request finishes, whatever ended it)."""
    queue = runtime.subscribe()
    try:
        yield queue
    finally:
        runtime.unsubscribe(queue)


def _event(state: TelemetryState) -> ServerSentEvent:
    fields = {name: getattr(state, name) for name in state.__struct_fields__}
    return ServerSentEvent(data=fields)


@router.get(
    "/stream",
    response_class=EventSourceResponse,
    responses={200: {"description": "`data: {telemetry state as JSON}` per state, ~50 Hz"}},
)
async def stream(
    request: Request,
    runtime: RuntimeDep,
    queue: Annotated[asyncio.Queue[TelemetryState], Depends(subscription)],
) -> AsyncIterator[ServerSentEvent]:
    """The telemetry/state messages as they are published (same fields as GET /api/state)."""
    closing: asyncio.Event = request.app.state.streams_closing
    try:
        yield ServerSentEvent(comment="sopra telemetry", retry=RETRY_MS)
        first_ns, sorting_until = 0, time.monotonic() + SORT_WINDOW_S
        if runtime.control is not None:
            first = runtime.state()
            first_ns = first.t_ns
            yield _event(first)
        while not closing.is_set():
            try:
                state = await asyncio.wait_for(queue.get(), HEARTBEAT_S)
            except TimeoutError:
                yield ServerSentEvent(comment="heartbeat")
                continue
            if state.t_ns <= first_ns and time.monotonic() < sorting_until:
                continue  # queued before the fresh first state was taken: older than it
            yield _event(state)
    finally:
        runtime.unsubscribe(queue)


def _runtime_events(runtime: Runtime, limit: int) -> list[EventPublic]:
    events = list(runtime.events)[-limit:]
    return [EventPublic(t_ns=e.t_ns, kind=e.kind, detail=e.detail, data=e.data) for e in events]


@router.get("/events", response_model=EventListPublic, responses=INVALID)
async def events(
    runtime: RuntimeDep, limit: Annotated[int, Query(ge=1, le=200)] = 50
) -> EventListPublic:
    """The newest `limit` events, oldest first (also published on telemetry/events)."""
    return EventListPublic(events=_runtime_events(runtime, limit))
