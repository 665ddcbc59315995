"""`PUT /api/gripper`: open or close the gripper (for scripts; tasks drive it themselves)."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from webapp.api.deps import ControlDep, OperatorDep, RuntimeDep, require_arm_free
from webapp.api.schemas import ARM_BUSY, INVALID, UNAUTHORIZED, GripperPublic, GripperUpdate

router = APIRouter(tags=["gripper"])


@router.put(
    "/gripper",
    response_model=GripperPublic,
    dependencies=[OperatorDep, Depends(require_arm_free)],
    responses={
        **INVALID,
        **UNAUTHORIZED,
        **ARM_BUSY,
    },
)
async def put_gripper(
    body: GripperUpdate, runtime: RuntimeDep, control: ControlDep
) -> GripperPublic:
    runtime.set_gripper(body.closed)
    return GripperPublic(closed=control.gripper_closed)


@router.get("/gripper", response_model=GripperPublic)
async def get_gripper(control: ControlDep) -> GripperPublic:
    return GripperPublic(closed=control.gripper_closed)
