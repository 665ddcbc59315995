"""What the viewer's pick-and-place button asks for: pick the object where mocap sees it now
and put it into the nearest tape roll; if it already stands in a roll, put it back on the
table 8 cm to the side. Only places whose waypoints (as `webapp.core.task_runner` builds them:
grasp/release points and the approach points 4 cm above) are reachable are proposed.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from control.model import Robot
from control.reach import solve_reach
from webapp.core.runtime import SceneObjectInfo

Array = NDArray[np.float64]
SIDE_STEP_M = 0.08
APPROACH_M = 0.04
"""As `webapp.core.task_runner.APPROACH_M` (the task checks its own waypoints again)."""
RELEASE_CLEARANCE_M = 0.005


class PickPlan(NamedTuple):
    """A pick-and-place request: bottom centres [m] and a phrase for the operator."""

    pick_m: list[float]
    place_m: list[float]
    what: str


def _inside(obj: SceneObjectInfo, roll: SceneObjectInfo, inner_diameter_m: float) -> bool:
    return math.dist(obj.position_m[:2], roll.position_m[:2]) < inner_diameter_m / 2


def plan_pick_place(
    objects: Sequence[SceneObjectInfo],
    inner_diameters_m: dict[str, float],
    reachable: Callable[[Array], bool],
) -> PickPlan:
    """Choose pick and place; raises ValueError with the reason when nothing fits."""
    pickable = [o for o in objects if o.kind == "object"]
    if not pickable:
        raise ValueError("no object to pick in the scene")
    obj = pickable[0]
    pick = np.asarray(obj.position_m, dtype=float)
    height = float(obj.size_m[2])
    up = np.array([0.0, 0.0, 1.0])
    if not all(reachable(pick + up * h) for h in (height, height + APPROACH_M)):
        raise ValueError(f"the {obj.name} at {np.round(pick, 3).tolist()} m is out of reach")
    rolls = [o for o in objects if o.kind == "container"]
    holder = next((r for r in rolls if _inside(obj, r, inner_diameters_m.get(r.name, 0.0))), None)
    candidates: list[tuple[Array, str]] = []
    if holder is None:
        for roll in sorted(rolls, key=lambda r: math.dist(r.position_m[:2], pick[:2])):
            p = np.array([roll.position_m[0], roll.position_m[1], pick[2]])
            candidates.append((p, f"into {roll.name}"))
    # Beside the pick point, toward the arm's axis first (the best reachable side).
    toward = -pick[:2] / max(1e-9, float(np.hypot(pick[0], pick[1])))
    normal = np.array([-toward[1], toward[0]])
    for d, label in ((toward, "toward the centre"), (normal, "to the side"), (-normal, "aside")):
        p = pick.copy()
        p[:2] += SIDE_STEP_M * d
        candidates.append((p, f"{SIDE_STEP_M * 100:.0f} cm {label} on the table"))
    for place, what in candidates:
        release = place + up * (height + RELEASE_CLEARANCE_M)
        if reachable(release) and reachable(release + up * APPROACH_M):
            return PickPlan(pick.tolist(), place.tolist(), f"the {obj.name} {what}")
    raise ValueError(f"no reachable place for the {obj.name}")


class ReachChecker:
    """Reachability in the current mode with the viewer's own `Robot` (thread-safe)."""

    def __init__(self, robot: Robot) -> None:
        self.robot = robot
        self._lock = threading.Lock()

    def __call__(self, target_m: Array, prismatic_enabled: bool, q_p_lock_m: float | None) -> bool:
        with self._lock:
            return solve_reach(
                self.robot,
                np.asarray(target_m, dtype=float),
                prismatic_enabled=prismatic_enabled,
                q_p_lock_m=q_p_lock_m,
            ).reachable
