"""Scene of the simulated plant: a table, an object to pick and two tape rolls.

Grasp rule (simple on purpose): when the gripper closes while the tip is within
`GRASP_RADIUS_M` of the object's top centre, the object is held: its top centre follows the
tip and its weight hangs on the tip. When the gripper opens, the object drops straight down
and settles at once on what is below it — the table, inside a tape roll if its centre is
within the roll's inner radius (standing on the table in the hole), or on the roll's rim
otherwise if it is over the roll. Objects never go below the table top.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

GRASP_RADIUS_M = 0.015


@dataclass
class SceneObject:
    """One thing in the scene; `position_m` is its bottom centre in the world [m]."""

    name: str
    kind: str  # "table", "object" (can be picked) or "container" (a tape roll)
    position_m: NDArray[np.float64]
    size_m: NDArray[
        np.float64
    ]  # box: (x, y, z) extents; round things: (diameter, diameter, height)
    mass_kg: float = 0.0
    inner_diameter_m: float = 0.0


@dataclass
class Scene:
    """Table top at `table_z_m`; the objects on it; which object the gripper holds."""

    table_z_m: float
    objects: list[SceneObject] = field(default_factory=list)
    held: str | None = None

    def get(self, name: str) -> SceneObject:
        for obj in self.objects:
            if obj.name == name:
                return obj
        raise KeyError(name)

    def pickable(self) -> list[SceneObject]:
        return [o for o in self.objects if o.kind == "object"]

    def held_mass_kg(self) -> float:
        return self.get(self.held).mass_kg if self.held else 0.0

    def held_height_m(self) -> float:
        """Height of the held object below the tip (its top is at the tip) [m]."""
        return float(self.get(self.held).size_m[2]) if self.held else 0.0

    def set_gripper(self, closed: bool, p_world_tip: NDArray[np.float64]) -> None:
        """Apply the grasp rule for a gripper command at the current tip position."""
        if closed and self.held is None:
            for obj in self.pickable():
                top = obj.position_m + np.array([0.0, 0.0, obj.size_m[2]])
                if np.linalg.norm(top - p_world_tip) <= GRASP_RADIUS_M:
                    self.held = obj.name
                    break
        elif not closed and self.held is not None:
            obj = self.get(self.held)
            self.held = None
            obj.position_m = np.array([obj.position_m[0], obj.position_m[1], self.support_z(obj)])

    def follow_tip(self, p_world_tip: NDArray[np.float64]) -> None:
        """Move the held object with the tip (not below the table)."""
        if self.held is None:
            return
        obj = self.get(self.held)
        bottom = p_world_tip - np.array([0.0, 0.0, obj.size_m[2]])
        bottom[2] = max(bottom[2], self.table_z_m)
        obj.position_m = bottom

    def support_z(self, obj: SceneObject) -> float:
        """Height at which a dropped object comes to rest [m]."""
        z = self.table_z_m
        for other in self.objects:
            if other.kind != "container" or other is obj:
                continue
            r = math.hypot(*(obj.position_m[:2] - other.position_m[:2]))
            if r < other.inner_diameter_m / 2:
                return self.table_z_m  # into the hole, standing on the table
            if r < other.size_m[0] / 2:
                z = max(z, other.position_m[2] + other.size_m[2])  # on the rim
        return z

    def inside(self, obj_name: str, container_name: str) -> bool:
        """Whether an object stands inside a tape roll's hole."""
        obj, roll = self.get(obj_name), self.get(container_name)
        r = math.hypot(*(obj.position_m[:2] - roll.position_m[:2]))
        return r < roll.inner_diameter_m / 2 and obj.position_m[2] < roll.position_m[2] + 0.005


def default_scene() -> Scene:
    """The paper's set-up, scaled to this arm (chosen): the table top lies 8.5 cm below the
    straight arm's tip at full contraction (z = −0.29 m) and the object's top 5.5 cm, so
    picking needs the prismatic joint extended; the vented arm (stage at the bottom of its
    stroke, tip at −0.37 m) hangs 5 mm clear of the table."""
    table_z = -0.375
    return Scene(
        table_z_m=table_z,
        objects=[
            SceneObject(
                "table", "table", np.array([0.0, 0.0, table_z - 0.02]), np.array([0.6, 0.6, 0.02])
            ),
            SceneObject(
                "object",
                "object",
                np.array([0.06, 0.0, table_z]),
                np.array([0.02, 0.02, 0.03]),
                mass_kg=0.015,
            ),
            SceneObject(
                "tape_roll_1",
                "container",
                np.array([-0.06, 0.06, table_z]),
                np.array([0.09, 0.09, 0.025]),
                inner_diameter_m=0.05,
            ),
            SceneObject(
                "tape_roll_2",
                "container",
                np.array([-0.06, -0.06, table_z]),
                np.array([0.09, 0.09, 0.025]),
                inner_diameter_m=0.05,
            ),
        ],
    )
