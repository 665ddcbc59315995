"""Scene objects at their mocap poses: the table (box), the object to pick (cylinder) and the
tape rolls (annuli). Kinds, sizes and inner diameters come from the runtime's catalog;
positions (bottom centres, as `Runtime.scene_objects` reports them) move when an object is
picked, so they are re-read on every slow update and a node moves once it drifted more than
`DEADBAND_M` (mocap noise alone does not resend poses).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
import trimesh
import viser

from webapp.core.runtime import SceneObjectInfo

DEADBAND_M = 2e-3
COLOURS = {"table": (175, 155, 125), "object": (230, 110, 30), "container": (90, 90, 190)}


class ObjectsView:
    """One node per catalog object (`catalog`: name → hw.scene.SceneObject-like)."""

    def __init__(self, server: viser.ViserServer, catalog: dict[str, Any]) -> None:
        self._nodes: dict[str, tuple[viser.SceneNodeHandle, float]] = {}
        self._drawn: dict[str, np.ndarray] = {}
        for name, obj in catalog.items():
            size = np.asarray(obj.size_m, dtype=float)
            colour = COLOURS.get(obj.kind, (180, 180, 180))
            node_name = f"/objects/{name}"
            if obj.kind == "table":
                node = server.scene.add_box(
                    node_name, color=colour, dimensions=tuple(size), receive_shadow=0.4
                )
            else:
                mesh = object_mesh(obj.kind, size, float(getattr(obj, "inner_diameter_m", 0.0)))
                node = server.scene.add_mesh_simple(
                    node_name, mesh.vertices, mesh.faces, color=colour
                )
            self._nodes[name] = (node, float(size[2]) / 2)
        self.update(
            SceneObjectInfo(n, o.kind, list(o.position_m), list(o.size_m))
            for n, o in catalog.items()
        )

    def update(self, objects: Iterable[SceneObjectInfo]) -> None:
        """Move nodes to the objects' bottom centres [m] (nodes are centred: + half height)."""
        for obj in objects:
            entry = self._nodes.get(obj.name)
            p = np.asarray(obj.position_m, dtype=float)
            if entry is None or p.shape != (3,) or not np.isfinite(p).all():
                continue
            drawn = self._drawn.get(obj.name)
            if drawn is not None and np.linalg.norm(drawn - p) < DEADBAND_M:
                continue
            node, half_height = entry
            node.position = (float(p[0]), float(p[1]), float(p[2]) + half_height)
            self._drawn[obj.name] = p


def object_mesh(kind: str, size_m: np.ndarray, inner_diameter_m: float) -> trimesh.Trimesh:
    """Centred mesh of a round object: an annulus for a tape roll with a hole, else a
    cylinder; size_m = (diameter, diameter, height) [m]."""
    radius, height = float(size_m[0]) / 2, float(size_m[2])
    if kind == "container" and 0.0 < inner_diameter_m < size_m[0]:
        return trimesh.creation.annulus(
            r_min=inner_diameter_m / 2, r_max=radius, height=height, sections=48
        )
    return trimesh.creation.cylinder(radius=radius, height=height, sections=32)
