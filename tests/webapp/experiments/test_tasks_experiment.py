"""The pick-task experiment (webapp/experiments/tasks.py): real `Runtime` + `TaskRunner`
against the simulated plant as a Zenoh bridge on loopback (multicast scouting off), in real
time. Success is judged from the object's pose in the plant, never from the task status."""

from __future__ import annotations

import asyncio
import re
import threading
from collections.abc import Coroutine, Iterator
from concurrent.futures import Future
from typing import Any, TypeVar

import numpy as np
import pytest

from control.description import load_description
from webapp.cli import main
from webapp.core.task_runner import APPROACH_M, HELD_SAG_M
from webapp.experiments.live_cell import LiveCell
from webapp.experiments.tasks import (
    JITTER_M,
    PLACE_TOLERANCE_M,
    PickTask,
    paper_tasks,
    run_pick_task,
    start_offsets,
)

T = TypeVar("T")


class CellThread:
    """A `LiveCell` entered on an asyncio loop in a background thread."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.cell: LiveCell | None = None
        self._stop = asyncio.Event()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, daemon=True)

    def _main(self) -> None:
        asyncio.set_event_loop(self.loop)
        try:
            self.loop.run_until_complete(self._serve())
        except BaseException as exc:
            self._error = exc
            self._ready.set()

    async def _serve(self) -> None:
        async with LiveCell(load_description(), robot_id=f"taskexp{id(self)}") as cell:
            self.cell = cell
            self._ready.set()
            await self._stop.wait()

    def start(self) -> None:
        self._thread.start()
        assert self._ready.wait(60.0), "live cell not ready in 60 s"
        if self._error is not None:
            raise self._error

    def run(self, coro: Coroutine[Any, Any, T], timeout: float = 120.0) -> T:
        fut: Future[T] = asyncio.run_coroutine_threadsafe(coro, self.loop)
        return fut.result(timeout)

    def stop(self) -> None:
        self.loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(30.0)


def run_clean(live: CellThread, task: PickTask, start: np.ndarray, **kw: Any) -> dict[str, Any]:
    """A run, repeated (at most 3 times) while a latched fault stopped it: a starved machine
    (mocap stale > 0.5 s) is not what these tests are about."""
    assert live.cell is not None
    for _ in range(3):
        r = live.run(run_pick_task(live.cell, task, start, **kw))
        if r["latched_fault"] is None:
            return r
    raise AssertionError(f"three runs stopped by latched faults: {r}")


@pytest.fixture(scope="module")
def live() -> Iterator[CellThread]:
    cell = CellThread()
    cell.start()
    yield cell
    cell.stop()


def test_start_offsets_are_seeded_and_small() -> None:
    """Start offsets repeat for a seed, differ between seeds and stay within the jitter."""
    a, b = start_offsets(10, 3), start_offsets(10, 3)
    assert a.shape == (10, 2)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, start_offsets(10, 4))
    assert np.all(np.linalg.norm(a, axis=1) <= JITTER_M)
    assert np.linalg.norm(a, axis=1).max() > 0.3 * JITTER_M


def test_runs_below_one_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    """`--runs 0` exits 2 with a message naming the flag, before anything starts."""
    assert main(["experiment", "tasks", "--runs", "0"]) == 2
    assert "--runs must be >= 1" in capsys.readouterr().err


@pytest.mark.timeout(150)
def test_pick_in_reach_succeeds_judged_from_the_plant(live: CellThread) -> None:
    """A table pick-and-place in reach moves the plant's object to within 2 cm of the place."""
    assert live.cell is not None
    task = paper_tasks()["pick_place_table"]
    start = np.array(task.start_xy_m) + np.array([0.003, -0.002])
    r = run_clean(live, task, start)
    assert r["success"], r
    assert r["task_status"] == "succeeded"
    final = live.run(live.cell.snapshot()).object_m
    checked = r["task_result"]
    assert checked["object"] == "object"
    # Held under the tip, which carries the object's weight a few mm low at most.
    assert APPROACH_M - HELD_SAG_M < checked["lifted_m"] < APPROACH_M + 0.005
    assert APPROACH_M - HELD_SAG_M < checked["carried_m"] < APPROACH_M + 0.01
    assert abs(checked["released_m"]) < 0.003  # back on the table
    assert checked["place_error_m"] <= PLACE_TOLERANCE_M
    assert np.linalg.norm(final[:2] - np.array(task.place_xy_m)) <= PLACE_TOLERANCE_M
    assert final[2] == pytest.approx(live.cell.scene.table_z_m)
    assert live.cell.scene.held is None


@pytest.mark.timeout(150)
def test_pick_from_container_into_the_other_roll(live: CellThread) -> None:
    """The object starting inside tape_roll_1 ends inside tape_roll_2 (plant's Scene.inside)."""
    assert live.cell is not None
    task = paper_tasks()["pick_from_container"]
    start = np.array(task.start_xy_m) + np.array([-0.002, 0.003])
    assert task.target_container == "tape_roll_2"
    r = run_clean(live, task, start)
    assert r["success"], r
    assert r["task_status"] == "succeeded", r  # the task's own checks agree with the plant
    assert live.cell.scene.inside("object", "tape_roll_2")


@pytest.mark.timeout(60)
def test_pick_out_of_reach_fails_honestly(live: CellThread) -> None:
    """An object moved out of reach: the task fails as unreachable and the object stays put."""
    assert live.cell is not None
    task = paper_tasks()["pick_place_table"]
    far = np.array([0.25, 0.0])
    r = run_clean(live, task, far, pick_xy_m=far)
    assert not r["success"]
    assert r["task_status"] == "failed"
    assert "unreachable: outside the workspace" in r["reason"]
    np.testing.assert_allclose(live.run(live.cell.snapshot()).object_m[:2], far)


@pytest.mark.timeout(60)
def test_no_object_at_the_pick_point_fails_before_the_arm_moves(live: CellThread) -> None:
    """Object 5 cm off the hardcoded pick point: the task fails at once, saying where the
    mocap sees the object, and the object stays where it is."""
    assert live.cell is not None
    task = paper_tasks()["pick_place_table"]
    off = np.array(task.start_xy_m) + np.array([0.0, 0.05])
    r = run_clean(live, task, off)
    assert r["task_status"] == "failed", r
    assert not r["success"]
    said = re.fullmatch(
        r"no object at the pick point: the nearest, 'object', is seen ([0-9.]+) cm from it, "
        r"at \[.*\] m",
        r["task_error"],
    )
    assert said is not None, r
    assert float(said[1]) == pytest.approx(5.0, abs=0.2)  # 0.5 mm of mocap noise
    np.testing.assert_allclose(live.run(live.cell.snapshot()).object_m[:2], off)


@pytest.mark.timeout(150)
def test_a_grasp_that_misses_fails_the_task(live: CellThread) -> None:
    """Object 2.2 cm off the pick point (near enough to be the one meant, too far for the
    gripper's 1.5 cm): the object does not rise with the lift, and the task fails saying so
    instead of carrying nothing to the place point."""
    assert live.cell is not None
    task = paper_tasks()["pick_place_table"]
    off = np.array(task.start_xy_m) + np.array([0.022, 0.0])
    r = run_clean(live, task, off)
    assert r["task_status"] == "failed", r
    assert not r["success"]
    assert r["task_error"].startswith("the gripper did not hold the object: it is seen "), r
    np.testing.assert_allclose(live.run(live.cell.snapshot()).object_m[:2], off)


@pytest.mark.timeout(60)
def test_locked_prismatic_runs_fail_as_unreachable(live: CellThread) -> None:
    """Locked contracted (q_p ≈ 0), both tasks fail with the unreachable reason; nothing moves."""
    assert live.cell is not None
    cell = live.cell
    q_p = live.run(cell.lock_prismatic_contracted(settle_s=1.5))
    assert q_p < 0.002
    try:
        for task in paper_tasks().values():
            start = np.array(task.start_xy_m)
            r = run_clean(live, task, start)
            assert not r["success"]
            assert r["task_status"] == "failed"
            assert "unreachable" in r["reason"]
            assert "prismatic joint locked at 0.0 cm" in r["reason"]
            np.testing.assert_allclose(live.run(cell.snapshot()).object_m[:2], start)
    finally:
        live.loop.call_soon_threadsafe(cell.unlock_prismatic)
