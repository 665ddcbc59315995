"""`GET /api/health`: liveness and link status, cheap enough to poll."""

from __future__ import annotations

import time

from fastapi import APIRouter

from hw.link import age_s
from webapp.api.deps import ControlDep, RuntimeDep
from webapp.api.schemas import HealthPublic

router = APIRouter(tags=["health"])


@router.get("/health", response_model=HealthPublic)
async def health(runtime: RuntimeDep, control: ControlDep) -> HealthPublic:
    """The server answers; are the valve and mocap bridges there, how old is mocap?"""
    link = runtime.link
    now = time.monotonic_ns()
    measured = link.latest_valve_state if link is not None else None
    age = control.frame_age_s(now)  # of fresh frames: a frozen mocap source shows as stale
    if age is None and link is not None:
        age = link.mocap_age_s(now)
    alive = {"valves": bool(link and link.valves_alive), "mocap": bool(link and link.mocap_alive)}
    return HealthPublic(
        valves_alive=alive["valves"],
        mocap_alive=alive["mocap"],
        missing_bridges=[name for name, up in alive.items() if not up],
        mocap_age_s=age,
        valve_state_age_s=age_s(now, measured[1]) if measured else None,
        mode=control.mode,
        faults=list(control.faults),
        robot=runtime.settings.robot,
        uptime_s=(time.time_ns() - runtime.started_ns) * 1e-9,
    )
