"""A pick-and-place's checks of its object (webapp/core/task_runner.py), phase by phase: the
runner's moves are scripted (each sets the phase it names), and the mocap shows the object
where the script puts it in that phase. Fast; the real runs against the simulated plant
are in tests/webapp/experiments/test_tasks_experiment.py."""

from __future__ import annotations

import asyncio
import re
import time
from typing import Any

import numpy as np
import pytest

from webapp.core.runtime import SceneObjectInfo
from webapp.core.task_runner import (
    APPROACH_M,
    SEEN_WAIT_S,
    Task,
    TaskFailedError,
    TaskRunner,
)

PICK = np.array([0.06, 0.0, -0.375])
PLACE = PICK + np.array([-0.05, 0.04, 0.0])
HEIGHT_M = 0.03
LIFTED = PICK + np.array([0.0, 0.0, APPROACH_M])
CARRIED = PLACE + np.array([0.0, 0.0, APPROACH_M + 0.005])
ON_RIM = PLACE + np.array([0.0, 0.0, 0.025])  # a tape roll's rim is 2.5 cm high
OFF_BY_3_CM = PLACE + np.array([0.03, 0.0, 0.0])
GOOD = {
    "start": PICK,
    "approaching above the object": PICK,
    "descending to the object": PICK,
    "lifting": LIFTED,
    "carrying": CARRIED,
    "descending to the place point": PLACE + np.array([0.0, 0.0, 0.005]),
    "retreating": PLACE,
}


class ScriptedRuntime:
    """What `_pick_place` asks of the runtime; the object is seen where `seen[phase]` says
    (None: not in view)."""

    def __init__(self, seen: dict[str, Any]) -> None:
        self.seen = seen
        self.phase = "start"
        self.gripper: list[bool] = []

    def scene_objects(self) -> list[SceneObjectInfo]:
        at = self.seen["start"] if self.seen["start"] is not None else PICK
        return [SceneObjectInfo("object", "object", list(at), [HEIGHT_M, HEIGHT_M, HEIGHT_M])]

    def tracked_position_m(self, name: str) -> np.ndarray | None:
        p = self.seen[self.phase]
        return None if p is None else np.array(p, dtype=float)

    def set_gripper(self, closed: bool) -> None:
        self.gripper.append(closed)


class ScriptedRunner(TaskRunner):
    """The real runner, its moves and waits replaced by the script's phases."""

    async def _move(self, task: Task, target: np.ndarray, what: str, settle_s: float = 0.6) -> None:
        self.runtime.phase = what  # type: ignore[attr-defined]

    async def _wait(self, seconds: float) -> None:
        return None

    async def _require_reachable(self, target: np.ndarray, what: str) -> None:
        return None


def pick_place(seen: dict[str, Any]) -> tuple[Task, ScriptedRuntime]:
    runtime = ScriptedRuntime(seen)
    runner = ScriptedRunner(runtime)  # type: ignore[arg-type]
    task = Task(kind="pick_place", spec={"pick_m": PICK.tolist(), "place_m": PLACE.tolist()})
    asyncio.run(runner._pick_place(task))
    return task, runtime


def test_a_pick_and_place_seen_to_go_right_succeeds_with_its_figures() -> None:
    task, runtime = pick_place(GOOD)
    assert runtime.gripper == [False, True, False]
    assert task.result["object"] == "object"
    assert task.result["lifted_m"] == pytest.approx(APPROACH_M)
    assert task.result["carried_m"] == pytest.approx(APPROACH_M + 0.005)
    assert task.result["released_m"] == pytest.approx(0.0)
    assert task.result["place_error_m"] == pytest.approx(0.0)


@pytest.mark.parametrize(
    ("phase", "seen", "error"),
    [
        ("lifting", PICK, "the gripper did not hold the object: it is seen 0.0 cm above where"),
        ("carrying", PLACE, "the object fell while carried: it is seen 0.0 cm above where it"),
        ("carrying", ON_RIM, "the object fell while carried: it is seen 2.5 cm"),
        ("retreating", CARRIED, "the gripper did not release the object: after the retreat"),
        ("retreating", OFF_BY_3_CM, "the object lies 3.0 cm from the place point"),
    ],
)
def test_what_the_mocap_sees_go_wrong_fails_the_task_saying_so(
    phase: str, seen: np.ndarray, error: str
) -> None:
    """Not lifted; dropped on the table or on a tape roll's 2.5 cm rim while carried; still
    in the gripper after the release; placed 3 cm off."""
    with pytest.raises(TaskFailedError, match=f"^{re.escape(error)}"):
        pick_place(GOOD | {phase: seen})


def test_an_object_far_from_the_pick_point_fails_before_the_arm_moves() -> None:
    with pytest.raises(TaskFailedError, match=r"^no object at the pick point: the nearest"):
        pick_place(GOOD | {"start": PICK + np.array([0.05, 0, 0])})


def test_an_object_hidden_at_the_grasp_is_measured_from_where_the_task_found_it() -> None:
    task, _ = pick_place(GOOD | {"descending to the object": None})
    assert task.result["lifted_m"] == pytest.approx(APPROACH_M)


def test_an_untracked_object_is_not_watched_and_waited_for_once() -> None:
    """Never in the mocap: the task runs through, its figures None, one wait of
    `SEEN_WAIT_S` (at the start) and not one per check."""
    t0 = time.monotonic()
    task, runtime = pick_place(dict.fromkeys(GOOD))
    assert time.monotonic() - t0 < 2 * SEEN_WAIT_S
    assert runtime.gripper == [False, True, False]
    assert task.result == {
        "object": "object",
        "lifted_m": None,
        "carried_m": None,
        "place_error_m": None,
        "released_m": None,
    }
