"""`GET /api/config`: what a client needs to find the rest (the 3D view's port, channels)."""

from __future__ import annotations

from fastapi import APIRouter

from webapp.api.deps import RuntimeDep
from webapp.api.schemas import ConfigPublic

router = APIRouter(tags=["config"])


@router.get("/config", response_model=ConfigPublic)
async def config(runtime: RuntimeDep) -> ConfigPublic:
    """Static facts of this server; the 3D view is at http://<this host>:<viser_port>/."""
    s = runtime.settings
    return ConfigPublic(
        robot=s.robot,
        viser_port=s.viser_port,
        api_port=s.api_port,
        rate_hz=s.rate_hz,
        channel_names=list(runtime.channel_names),
        token_required=bool(s.token),
    )
