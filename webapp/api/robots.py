"""`GET /api/robots`: the robots whose servers are alive on this Zenoh network, and how to
reach each one's page (the landing page lists them)."""

from __future__ import annotations

from fastapi import APIRouter

from webapp.api.deps import RuntimeDep
from webapp.api.schemas import RobotListPublic, RobotPublic

router = APIRouter(tags=["health"])


@router.get("/robots", response_model=RobotListPublic)
async def robots(runtime: RuntimeDep) -> RobotListPublic:
    """Every robot with a live server on the network (this one included), from Zenoh
    liveliness; each with the hosts and ports its server gave (none when it did not
    answer within half a second)."""
    found = await runtime.robots()
    this = runtime.settings.robot
    found.setdefault(this, runtime.reach_info())
    return RobotListPublic(
        robots=[
            RobotPublic(
                robot=robot,
                this=robot == this,
                hosts=[str(h) for h in info.get("hosts", [])],
                viewer_port=info.get("viewer_port"),
                api_port=info.get("api_port"),
                token_required=info.get("token_required"),
            )
            for robot, info in sorted(found.items())
        ]
    )
