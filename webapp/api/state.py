"""`GET /api/state`: the telemetry/state message, fresh, plus the control loop's timing."""

from __future__ import annotations

import asyncio
import time
from typing import Annotated, Any

import msgspec
from fastapi import APIRouter, Depends, Request, Response

from webapp.api.deps import ControlDep, RuntimeDep
from webapp.api.schemas import StatePublic
from webapp.core.control_loop import ControlLoop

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


@router.get("/state", response_model=StatePublic)
async def state(
    runtime: RuntimeDep,
    control: ControlDep,
    loop_summary: Annotated[LoopSummaryCache, Depends(get_loop_summary)],
) -> Response:
    """Configuration, tip and target [m], pressures [Pa], mode, faults, ages [s], and `loop`:
    the control loop's steps, misses and timing percentiles [µs] (at most 0.5 s old)."""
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
    return Response(cache[2], media_type="application/json")


_encoded: list[Any] = [None, None, b""]
"""(state, loop summary, their JSON) of the last answer."""
