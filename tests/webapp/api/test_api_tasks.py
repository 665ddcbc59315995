"""Tasks against the live server: the life cycle of a trajectory, cancelling, failures with
their reasons, and every refusal (422 bodies, 404 unknown ids, 409 finished or e-stopped)."""

from __future__ import annotations

import math
import time

import httpx
import pytest
from sopra_api_harness import wait_for

from control.trajectories import PAPER_SHAPES
from webapp.api.schemas import CircleParams, HelixParams, LineParams

SHORT_LINE = {"kind": "trajectory", "shape": "line", "params": {"duration_s": 4.0, "cycles": 1}}
LONG_LINE = {"kind": "trajectory", "shape": "line", "params": {"duration_s": 30.0}}
FINAL = {"succeeded", "failed", "cancelled", "interrupted"}


def statuses_until_final(http: httpx.Client, url: str, timeout: float) -> list[str]:
    """Poll a task until it finishes; the statuses seen, in order, without repeats."""
    seen: list[str] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        status = http.get(url).json()["status"]
        if not seen or seen[-1] != status:
            seen.append(status)
        if status in FINAL:
            return seen
        time.sleep(0.05)
    raise AssertionError(f"task {url} not finished after {timeout} s: {seen}")


def test_trajectory_life_cycle(arm: httpx.Client) -> None:
    """A short line goes queued → running → succeeded and reports its tracking errors."""
    r = arm.post("/api/tasks", json=SHORT_LINE)
    assert r.status_code == 202, r.text
    task = r.json()
    assert task["status"] == "queued"
    assert task["kind"] == "trajectory"
    assert task["spec"] == {"shape": "line", "params": {"duration_s": 4.0, "cycles": 1.0}}
    assert r.headers["location"] == task["url"] == f"/api/tasks/{task['id']}"
    seen = statuses_until_final(arm, task["url"], 30.0)
    assert ["queued", *seen] in (
        ["queued", "queued", "running", "succeeded"],
        ["queued", "running", "succeeded"],
    ), seen
    done = arm.get(task["url"]).json()
    assert done["error"] is None
    assert done["started_ns"] <= done["finished_ns"]
    assert math.isfinite(done["result"]["mean_tip_error_m"])
    assert 0.0 <= done["result"]["mean_tip_error_m"] <= done["result"]["max_tip_error_m"] < 0.05
    listed = arm.get("/api/tasks", params={"status": "succeeded"}).json()["tasks"]
    assert task["id"] in [t["id"] for t in listed]


def test_mode_is_holding_after_a_trajectory_ends(arm: httpx.Client) -> None:
    """Once a trajectory task has succeeded the arm holds its end point: mode `holding`."""
    task = arm.post("/api/tasks", json=SHORT_LINE | {"params": {"duration_s": 1.0}}).json()
    assert statuses_until_final(arm, task["url"], 30.0)[-1] == "succeeded"
    wait_for(lambda: arm.get("/api/state").json()["mode"] == "holding", 1.0, "holding")


def test_cancel_running_task(arm: httpx.Client) -> None:
    """DELETE on a running task answers once it is cancelled; the arm holds, no task runs."""
    task = arm.post("/api/tasks", json=LONG_LINE).json()
    wait_for(lambda: arm.get(task["url"]).json()["status"] == "running", 10.0, "running")
    r = arm.delete(task["url"])
    assert r.status_code == 200
    assert r.json()["status"] == "cancelled"
    assert r.json()["error"] == "cancelled"
    assert arm.get("/api/tasks", params={"status": "running"}).json()["tasks"] == []
    assert arm.get("/api/state").json()["mode"] == "holding"


def test_cancel_queued_task(arm: httpx.Client) -> None:
    """A task waiting behind another is cancelled before it starts."""
    first = arm.post("/api/tasks", json=LONG_LINE).json()
    second = arm.post("/api/tasks", json=SHORT_LINE).json()
    r = arm.delete(second["url"])
    assert r.status_code == 200
    assert r.json()["status"] == "cancelled"
    assert r.json()["error"] == "cancelled before it started"
    assert r.json()["started_ns"] is None
    assert arm.delete(first["url"]).json()["status"] == "cancelled"


def test_cancel_finished_task_is_409(arm: httpx.Client) -> None:
    """A finished task cannot be cancelled; the detail says how it ended."""
    task = arm.post("/api/tasks", json=LONG_LINE).json()
    wait_for(lambda: arm.get(task["url"]).json()["status"] == "running", 10.0, "running")
    assert arm.delete(task["url"]).status_code == 200
    r = arm.delete(task["url"])
    assert r.status_code == 409
    assert r.json() == {
        "detail": f"task {task['id']} already cancelled: there is nothing to cancel"
    }


def test_unknown_task_is_404(http: httpx.Client) -> None:
    """GET and DELETE of an unknown id: 404 naming the id."""
    detail = "no task with id 'nope' (GET /api/tasks lists the known tasks)"
    for method in ("GET", "DELETE"):
        r = http.request(method, "/api/tasks/nope")
        assert r.status_code == 404
        assert r.json() == {"detail": detail}


def test_unreachable_place_fails_the_task_with_the_reason(arm: httpx.Client) -> None:
    """A pick-and-place whose place point is out of reach fails before the arm moves."""
    r = arm.post(
        "/api/tasks",
        json={"kind": "pick_place", "pick_m": [0.06, 0.0, -0.36], "place_m": [0.5, 0.0, -0.36]},
    )
    assert r.status_code == 202
    task = r.json()
    assert task["spec"] == {"pick_m": [0.06, 0.0, -0.36], "place_m": [0.5, 0.0, -0.36]}
    assert statuses_until_final(arm, task["url"], 20.0)[-1] == "failed"
    error = arm.get(task["url"]).json()["error"]
    assert error.startswith("place point [0.5, 0.0, -0.")
    assert "unreachable: outside the workspace" in error


def test_estop_fails_the_running_task(arm: httpx.Client) -> None:
    """An e-stop during a task fails it with that reason."""
    task = arm.post("/api/tasks", json=LONG_LINE).json()
    wait_for(lambda: arm.get(task["url"]).json()["status"] == "running", 10.0, "running")
    assert arm.post("/api/estop").status_code == 200
    assert statuses_until_final(arm, task["url"], 5.0)[-1] == "failed"
    assert arm.get(task["url"]).json()["error"] == "e-stop latched"


def test_submit_while_estopped_is_409(arm: httpx.Client) -> None:
    """No task is queued while the e-stop is latched."""
    assert arm.post("/api/estop").status_code == 200
    r = arm.post("/api/tasks", json=SHORT_LINE)
    assert r.status_code == 409
    assert r.json() == {"detail": "e-stop latched: POST /api/reset to re-arm first"}


@pytest.mark.parametrize(
    ("body", "detail"),
    [
        ({"shape": "line"}, "field 'kind' is required: one of 'trajectory' or 'pick_place'"),
        ({"kind": "dance"}, "kind 'dance' is unknown: one of 'trajectory' or 'pick_place'"),
        (
            {"kind": "trajectory"},
            "trajectory: field 'shape' is required: one of 'helix', 'circle' or 'line'",
        ),
        (
            {"kind": "trajectory", "shape": "square"},
            "trajectory: shape 'square' is unknown: one of 'helix', 'circle' or 'line'",
        ),
        (
            {"kind": "trajectory", "shape": "line", "params": {"duration_s": 0.1}},
            "params.duration_s: input should be greater than or equal to 1",
        ),
        (
            {"kind": "trajectory", "shape": "helix", "params": {"radius": 0.1}},
            "params.radius: unknown field",
        ),
        (
            {"kind": "trajectory", "shape": "circle", "params": {"center_m": [0, 0]}},
            "params.center_m: list should have at least 3 items",
        ),
        (
            {"kind": "trajectory", "shape": "line", "params": {"duration_s": "4"}},
            "params.duration_s: must be a number, got a string",
        ),
        ({"kind": "pick_place", "pick_m": [0, 0, -0.36]}, "place_m: required"),
        (
            {"kind": "pick_place", "pick_m": [0, 0], "place_m": [0, 0, -0.36]},
            "pick_m: list should have at least 3 items",
        ),
    ],
)
def test_malformed_task_is_422_naming_the_field(
    http: httpx.Client, body: object, detail: str
) -> None:
    """Unknown kinds and shapes, bad parameters and points: 422 naming the field."""
    r = http.post("/api/tasks", json=body)
    assert r.status_code == 422
    assert r.json()["detail"].startswith(f"invalid request: {detail}"), r.json()


@pytest.mark.parametrize(
    ("body", "field"),
    [
        (
            b'{"kind": "pick_place", "pick_m": [0, NaN, -0.36], "place_m": [0, 0, -0.36]}',
            "pick_m[1]",
        ),
        (
            b'{"kind": "trajectory", "shape": "line", "params": {"xy_m": [Infinity, 0]}}',
            "params.xy_m[0]",
        ),
        (b'{"kind": "trajectory", "shape": "helix", "params": {"turns": NaN}}', "params.turns"),
    ],
)
def test_non_finite_task_is_422(http: httpx.Client, body: bytes, field: str) -> None:
    """Bare NaN / Infinity anywhere in a task is refused with the field named."""
    r = http.post("/api/tasks", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert r.json()["detail"] == (
        f"invalid request: {field}: must be a finite number (NaN and Infinity are not accepted)"
    )


def test_params_models_match_the_trajectories() -> None:
    """Every trajectory parameter (but its name) can be set, and nothing else."""
    for model, shape in ((HelixParams, "helix"), (CircleParams, "circle"), (LineParams, "line")):
        fields = set(PAPER_SHAPES[shape].__dataclass_fields__) - {"name"}
        assert set(model.model_fields) == fields, shape
