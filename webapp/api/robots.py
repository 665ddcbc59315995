"""`GET /api/robots`: the robots whose servers are alive on this Zenoh network, and how to
reach each one's page (the landing page lists them). What another server advertises is
checked here: a malformed entry is listed without its addresses, never passed on."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from hw.addresses import machine_id, valid_host
from webapp.api.deps import RuntimeDep
from webapp.api.schemas import RobotListPublic, RobotPublic

router = APIRouter(tags=["health"])


def _port(value: Any) -> int | None:
    return (
        value
        if isinstance(value, int) and not isinstance(value, bool) and 0 < value < 65536
        else None
    )


def _entry(robot: str, info: dict[str, Any], this: str, here: str) -> RobotPublic:
    hosts = info.get("hosts")
    token = info.get("token_required")
    machine = info.get("machine")
    return RobotPublic(
        robot=robot,
        this=robot == this,
        same_machine=isinstance(machine, str) and machine == here,
        hosts=[h for h in hosts if isinstance(h, str) and valid_host(h)]
        if isinstance(hosts, list)
        else [],
        viewer_port=_port(info.get("viewer_port")),
        api_port=_port(info.get("api_port")),
        token_required=token if isinstance(token, bool) else None,
    )


@router.get("/robots", response_model=RobotListPublic)
async def robots(runtime: RuntimeDep) -> RobotListPublic:
    """Every robot with a live server on the network (this one included), from Zenoh
    liveliness; each with the hosts and ports its server gave (none when it did not
    answer in time) and whether it runs on this server's machine."""
    found = runtime.robots()
    this = runtime.settings.robot
    found[this] = runtime.reach_info()
    here = machine_id()
    return RobotListPublic(
        robots=[_entry(robot, info, this, here) for robot, info in sorted(found.items())]
    )
