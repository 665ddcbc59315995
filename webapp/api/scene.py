"""`GET /api/scene`: the table, the object and the tape rolls, at their newest mocap poses."""

from __future__ import annotations

from fastapi import APIRouter

from webapp.api.deps import RuntimeDep
from webapp.api.schemas import SceneObjectPublic, ScenePublic

router = APIRouter(tags=["scene"])


@router.get("/scene", response_model=ScenePublic)
async def scene(runtime: RuntimeDep) -> ScenePublic:
    """Scene objects: kind `table`, `object` (can be picked) or `container` (a tape roll)."""
    return ScenePublic(
        objects=[
            SceneObjectPublic(name=o.name, kind=o.kind, position_m=o.position_m, size_m=o.size_m)
            for o in runtime.scene_objects()
        ]
    )
