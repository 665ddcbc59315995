"""`POST /api/estop` latches the safe state (all channels vented); `POST /api/reset` re-arms.

The e-stop needs no operator token: anyone who can reach the server can stop the arm.
"""

from __future__ import annotations

import asyncio
import time

from fastapi import APIRouter, HTTPException, status

from webapp.api.deps import ControlDep, OperatorDep, RuntimeDep
from webapp.api.schemas import UNAUTHORIZED, ErrorPublic, SafetyPublic

router = APIRouter(tags=["safety"])
REARM_WAIT_S = 0.5
"""How long `reset` waits for the control loop to leave the e-stop mode [s]."""


@router.post("/estop", response_model=SafetyPublic)
async def estop(runtime: RuntimeDep, control: ControlDep) -> SafetyPublic:
    """Vent every channel now and keep them vented until `POST /api/reset`; fails a task."""
    runtime.estop()
    return SafetyPublic(
        mode=control.mode, detail="e-stop latched: all channels vented; POST /api/reset re-arms"
    )


@router.post(
    "/reset",
    response_model=SafetyPublic,
    dependencies=[OperatorDep],
    responses={
        **UNAUTHORIZED,
        409: {
            "model": ErrorPublic,
            "description": "no fresh measured pose to re-arm from (or no valve bridge), or "
            "another client holds the lease",
        },
    },
)
async def reset(runtime: RuntimeDep, control: ControlDep) -> SafetyPublic:
    """Re-arm from the measured state: hold the current tip (no jump to an old target), and
    clear latched faults (mocap stale, valve bridge lost); 409 without fresh mocap."""
    if not runtime.reset():
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            runtime.rearm_blocker()
            or "cannot re-arm: no mocap estimate of the arm yet (is the mocap bridge running? "
            "see GET /api/health)",
        )
    deadline = time.monotonic() + REARM_WAIT_S
    while control.mode in ("estop", "safe") and time.monotonic() < deadline:
        await asyncio.sleep(0.005)  # the next control step sets the new mode
    return SafetyPublic(mode=control.mode, detail="re-armed: holding the current pose")
