"""`PUT /api/target`: hold the tip at a point, after the planner says it is reachable."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, status

from webapp.api.deps import ControlDep, OperatorDep, RuntimeDep, require_arm_free, require_armed
from webapp.api.schemas import INVALID, UNAUTHORIZED, ErrorPublic, TargetPublic, TargetUpdate
from webapp.core.runtime import UnreachableTargetError

router = APIRouter(tags=["target"])


@router.put(
    "/target",
    response_model=TargetPublic,
    dependencies=[OperatorDep, Depends(require_armed), Depends(require_arm_free)],
    responses={
        **INVALID,
        **UNAUTHORIZED,
        409: {
            "model": ErrorPublic,
            "description": "unreachable in the current mode (the planner's reason), "
            "e-stop latched, a task owns the arm, or another client holds the lease",
        },
    },
)
async def put_target(body: TargetUpdate, runtime: RuntimeDep, control: ControlDep) -> TargetPublic:
    """Set the tip target [m] in the world frame (z up, origin at the mount)."""
    try:
        await runtime.set_target(np.array(body.position_m, dtype=float))
    except UnreachableTargetError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
    except ValueError as exc:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT, f"invalid request: {exc}"
        ) from None
    target = control.target_m if control.target_m is not None else body.position_m
    return TargetPublic(position_m=[float(v) for v in target], mode=control.mode)


@router.get("/target", response_model=TargetPublic)
async def get_target(runtime: RuntimeDep, control: ControlDep) -> TargetPublic:
    """The target held now (the tip itself before the first estimate)."""
    state = runtime.state()
    return TargetPublic(position_m=state.target_position_m, mode=state.mode)
