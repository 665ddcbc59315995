"""What the pick-and-place button asks for: into the nearest tape roll, or back out."""

from __future__ import annotations

import numpy as np
import pytest

from control.description import load_description
from control.model import Robot
from hw.scene import default_scene
from webapp.core.runtime import SceneObjectInfo
from webapp.viewer.pick_plan import SIDE_STEP_M, ReachChecker, plan_pick_place

SCENE = default_scene()
INNER = {o.name: o.inner_diameter_m for o in SCENE.objects}


def objects(**moved: list[float]) -> list[SceneObjectInfo]:
    return [
        SceneObjectInfo(o.name, o.kind, moved.get(o.name, list(o.position_m)), list(o.size_m))
        for o in SCENE.objects
    ]


def always(_: np.ndarray) -> bool:
    return True


def test_object_on_the_table_goes_into_the_nearest_roll() -> None:
    """The object is picked where it is and placed at the nearest roll's centre."""
    scene = objects(object=[-0.03, 0.05, -0.36])
    plan = plan_pick_place(scene, INNER, always)
    assert plan.pick_m == pytest.approx([-0.03, 0.05, -0.36])
    assert plan.place_m == pytest.approx([-0.06, 0.06, -0.36])
    assert "tape_roll_1" in plan.what


def test_object_in_a_roll_goes_back_onto_the_table_beside_it() -> None:
    """From inside a roll the object goes 8 cm toward the arm's axis, on the table."""
    scene = objects(object=[-0.06, -0.06, -0.36])
    plan = plan_pick_place(scene, INNER, always)
    moved = np.subtract(plan.place_m, plan.pick_m)
    assert np.linalg.norm(moved) == pytest.approx(SIDE_STEP_M)
    assert moved[2] == 0.0
    assert np.dot(moved[:2], plan.pick_m[:2]) < 0  # toward the centre
    assert "table" in plan.what


def test_unreachable_places_are_skipped() -> None:
    """When no roll can be reached, a reachable place on the table is proposed."""

    def not_near_rolls(p: np.ndarray) -> bool:
        return bool(np.hypot(p[0], p[1]) < 0.07)

    plan = plan_pick_place(objects(), INNER, not_near_rolls)
    assert "table" in plan.what
    assert np.hypot(*plan.place_m[:2]) < 0.07


def test_nothing_to_do_is_reported() -> None:
    """Out-of-reach objects, no reachable place and no object at all raise ValueError."""
    with pytest.raises(ValueError, match="out of reach"):
        plan_pick_place(objects(), INNER, lambda p: False)
    with pytest.raises(ValueError, match="no reachable place"):
        plan_pick_place(objects(), INNER, lambda p: bool(np.hypot(p[0] - 0.06, p[1]) < 1e-9))
    with pytest.raises(ValueError, match="no object"):
        plan_pick_place([o for o in objects() if o.kind != "object"], INNER, always)


def test_default_scene_plan_is_reachable_for_the_real_arm() -> None:
    """With the real reachability check the default object goes into a tape roll."""
    check = ReachChecker(Robot(load_description()))
    plan = plan_pick_place(objects(), INNER, lambda p: check(p, True, None))
    assert "tape_roll" in plan.what
