"""`GET /api/workspace`: the reachable workspace of a mode (volumes, bounds) and its hull mesh.

Computed once per mode after startup (`WorkspaceCache`); until then 503 with `Retry-After`.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Response, status

from webapp.api.deps import RuntimeDep, WorkspaceDep
from webapp.api.schemas import INVALID, BoundsPublic, ErrorPublic, WorkspacePublic
from webapp.api.workspace_cache import (
    WorkspaceCache,
    WorkspacePendingError,
    WorkspaceResult,
    WorkspaceUnavailableError,
)
from webapp.core.runtime import Runtime

router = APIRouter(prefix="/workspace", tags=["workspace"])
RETRY_AFTER_S = 3
PrismaticQuery = Annotated[
    bool | None,
    Query(description="with the prismatic joint (true) or locked (false); default: current mode"),
]
_UNAVAILABLE = {
    **INVALID,
    503: {"model": ErrorPublic, "description": "still being computed (retry), or unavailable"},
}


def _result(runtime: Runtime, cache: WorkspaceCache, prismatic: bool | None) -> WorkspaceResult:
    if prismatic is None:
        control = runtime.control
        prismatic = control.controller.prismatic_enabled if control is not None else True
    try:
        return cache.get(prismatic)
    except WorkspacePendingError as exc:
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE,
            str(exc),
            headers={"Retry-After": str(RETRY_AFTER_S)},
        ) from None
    except WorkspaceUnavailableError as exc:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, str(exc)) from None


@router.get("", response_model=WorkspacePublic, responses=_UNAVAILABLE)
async def workspace(
    runtime: RuntimeDep, cache: WorkspaceDep, prismatic: PrismaticQuery = None
) -> WorkspacePublic:
    """Volumes [m³] by voxel occupancy and by shell fit, and bounds [m] of the sampled tips."""
    r = _result(runtime, cache, prismatic)
    return WorkspacePublic(
        prismatic=r.prismatic,
        samples=r.samples,
        voxel_m=r.voxel_m,
        volume_voxel_m3=r.volume_voxel_m3,
        volume_shell_m3=r.volume_shell_m3,
        bounds=BoundsPublic(min_m=list(r.bounds_min_m), max_m=list(r.bounds_max_m)),
        mesh_url=f"/api/workspace/mesh.glb?prismatic={'true' if r.prismatic else 'false'}",
        mesh_vertices=r.mesh_vertices,
        mesh_faces=r.mesh_faces,
        seconds=r.seconds,
    )


@router.get(
    "/mesh.glb",
    response_class=Response,
    responses={
        200: {"content": {"model/gltf-binary": {}}, "description": "the hull as binary glTF"},
        **_UNAVAILABLE,
    },
)
async def workspace_mesh(
    runtime: RuntimeDep, cache: WorkspaceDep, prismatic: PrismaticQuery = None
) -> Response:
    """The surface of the sampled workspace (voxel occupancy, not a convex hull) as GLB."""
    r = _result(runtime, cache, prismatic)
    name = f"workspace-{'prismatic' if r.prismatic else 'locked'}.glb"
    return Response(
        r.mesh_glb,
        media_type="model/gltf-binary",
        headers={"Content-Disposition": f'inline; filename="{name}"'},
    )
