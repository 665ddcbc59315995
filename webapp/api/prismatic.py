"""`PUT /api/prismatic`: enable the prismatic joint, or lock it at its current extension."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from webapp.api.deps import ControlDep, OperatorDep, RuntimeDep, require_arm_free
from webapp.api.schemas import ARM_BUSY, INVALID, UNAUTHORIZED, PrismaticPublic, PrismaticUpdate
from webapp.core.control_loop import ControlLoop

router = APIRouter(tags=["prismatic"])


def _public(control: ControlLoop) -> PrismaticPublic:
    ctl = control.controller
    return PrismaticPublic(
        enabled=ctl.prismatic_enabled,
        q_p_lock_m=None if ctl.prismatic_enabled else float(ctl.q_p_lock_m),
    )


@router.put(
    "/prismatic",
    response_model=PrismaticPublic,
    dependencies=[OperatorDep, Depends(require_arm_free)],
    responses={
        **INVALID,
        **UNAUTHORIZED,
        **ARM_BUSY,
    },
)
async def put_prismatic(
    body: PrismaticUpdate, runtime: RuntimeDep, control: ControlDep
) -> PrismaticPublic:
    """Locking holds the joint where it is; the controller then uses the 4 arm coordinates."""
    runtime.set_prismatic(body.enabled)
    return _public(control)


@router.get("/prismatic", response_model=PrismaticPublic)
async def get_prismatic(control: ControlDep) -> PrismaticPublic:
    return _public(control)
