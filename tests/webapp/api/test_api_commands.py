"""Commands against the live server: target, prismatic joint, gripper, operator token —
success paths, and every refusal with its status and detail."""

from __future__ import annotations

import dataclasses

import httpx
import numpy as np
import pytest
from sopra_api_harness import LiveServer, near_tip, rearm, tip, wait_for

JSON = {"content-type": "application/json"}
UNREACHABLE = [0.5, 0.0, -0.3]
"""28 cm beside the arm's reach."""


def test_put_target_moves_the_tip(arm: httpx.Client) -> None:
    """An accepted target (1.5 cm up: the arm hangs just above the table) is returned, becomes
    the state's target, and the tip follows."""
    goal = near_tip(arm, 0.015)
    r = arm.put("/api/target", json={"position_m": goal})
    assert r.status_code == 200, r.text
    assert r.json()["position_m"] == pytest.approx(goal)
    assert arm.get("/api/state").json()["target_position_m"] == pytest.approx(goal)
    assert arm.get("/api/target").json()["position_m"] == pytest.approx(goal)
    # As long as a client would wait: ~1 s idle; a starved machine moves the arm slower.
    wait_for(
        lambda: np.linalg.norm(np.subtract(tip(arm), goal)) < 0.006, 30.0, "the tip at the target"
    )


@pytest.mark.parametrize(
    ("body", "field"),
    [
        (b'{"position_m": [NaN, 0.0, -0.3]}', "position_m[0]"),
        (b'{"position_m": [0.0, Infinity, -0.3]}', "position_m[1]"),
        (b'{"position_m": [0.0, 0.0, -Infinity]}', "position_m[2]"),
        (b'{"position_m": [1e400, 0.0, -0.3]}', "position_m[0]"),
    ],
)
def test_target_non_finite_is_422(http: httpx.Client, body: bytes, field: str) -> None:
    """Bare NaN/Infinity tokens (Python's JSON accepts them) and overflows are refused."""
    r = http.put("/api/target", content=body, headers=JSON)
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert detail == (
        f"invalid request: {field}: must be a finite number (NaN and Infinity are not accepted)"
    )
    assert r.json()["errors"] == [
        {"field": field, "msg": detail.split(": ", 2)[2], "type": "finite_number"}
    ]


@pytest.mark.parametrize(
    ("body", "detail"),
    [
        ({"position_m": [0.0, 0.0]}, "position_m: list should have at least 3 items"),
        ({"position_m": [0.0, 0.0, 0.0, 0.0]}, "position_m: list should have at most 3 items"),
        ({"position_m": ["0.1", 0.0, -0.3]}, "position_m[0]: must be a number, got a string"),
        ({"position_m": [0.0, True, -0.3]}, "position_m[1]: must be a number, got a boolean"),
        ({"position_m": [0.0, None, -0.3]}, "position_m[1]: must be a number, got null"),
        ({"position_m": [1e6, 0.0, -0.3]}, "position_m[0]: input should be less than or equal"),
        ({"position_m": [10**400, 0.0, -0.3]}, "position_m[0]: number too large"),
        ({"position_m": "here"}, "position_m: must be a list, got a string"),
        ({}, "position_m: required"),
        ({"position": [0, 0, 0]}, "position_m: required; position: unknown field"),
        ([0.0, 0.0, -0.3], "must be a JSON object, got a list"),
    ],
)
def test_target_malformed_is_422_naming_the_field(
    http: httpx.Client, body: object, detail: str
) -> None:
    """Wrong lengths, types, ranges, missing or unknown fields: 422 naming the field."""
    r = http.put("/api/target", json=body)
    assert r.status_code == 422
    assert r.json()["detail"].startswith(f"invalid request: {detail}"), r.json()


@pytest.mark.parametrize(
    ("content", "headers", "detail"),
    [
        (b'{"position_m": [0, 0, -0.3', JSON, "malformed JSON at character 26"),
        (b"position_m=1", JSON, "malformed JSON at character 0: Expecting value"),
        (b"\xff\xfe\x00", JSON, "malformed JSON"),
        (b"[" * 20000 + b"]" * 20000, JSON, "malformed JSON body (could not be parsed)"),
        (b'{"position_m": [0, 0, -0.3]}', {}, "the body must be JSON sent with Content-Type"),
        (b"", JSON, "a JSON body is required"),
    ],
)
def test_target_unparseable_body_is_422(
    http: httpx.Client, content: bytes, headers: dict[str, str], detail: str
) -> None:
    """A body that is not JSON (or not sent as JSON) gets 422 saying so, never a 500."""
    r = http.put("/api/target", content=content, headers=headers)
    assert r.status_code == 422
    assert r.json()["detail"].startswith(f"invalid request: {detail}"), r.json()


def test_oversized_body_is_json_413(http: httpx.Client) -> None:
    """Bodies over 64 KiB are refused before parsing, with or without Content-Length."""
    big = b'{"position_m": [0, 0, -0.3], "pad": "' + b"x" * 70000 + b'"}'
    r = http.put("/api/target", content=big, headers=JSON)
    assert r.status_code == 413
    assert r.json() == {"detail": "request body too large (the limit is 65536 bytes)"}
    chunked = http.put("/api/target", content=iter([big[:40000], big[40000:]]), headers=JSON)
    assert chunked.status_code == 413
    assert chunked.json()["detail"].startswith("request body too large")


def test_unreachable_target_is_409_with_the_planners_reason(arm: httpx.Client) -> None:
    """The planner's reason is in the detail, and the target is left unchanged."""
    before = arm.get("/api/state").json()["target_position_m"]
    r = arm.put("/api/target", json={"position_m": UNREACHABLE})
    assert r.status_code == 409
    detail = r.json()["detail"]
    assert detail.startswith("target [0.5, 0.0, -0.3] m unreachable: outside the workspace")
    assert "cm away" in detail
    assert arm.get("/api/state").json()["target_position_m"] == pytest.approx(before, abs=1e-9)


def test_target_while_estopped_is_409(arm: httpx.Client) -> None:
    """No target is taken while the e-stop is latched."""
    assert arm.post("/api/estop").status_code == 200
    r = arm.put("/api/target", json={"position_m": near_tip(arm)})
    assert r.status_code == 409
    assert r.json() == {"detail": "e-stop latched: POST /api/reset to re-arm first"}


def test_commands_while_a_task_runs_are_409(arm: httpx.Client) -> None:
    """A running task owns the arm: target, prismatic and gripper requests name it."""
    task = arm.post(
        "/api/tasks",
        json={"kind": "trajectory", "shape": "line", "params": {"duration_s": 20.0}},
    ).json()
    wait_for(lambda: arm.get(task["url"]).json()["status"] == "running", 10.0, "the task to run")
    expected = (
        f"task {task['id']} (trajectory) is running and owns the arm: "
        f"wait for it or cancel it with DELETE /api/tasks/{task['id']}"
    )
    for path, body in (
        ("/api/target", {"position_m": near_tip(arm)}),
        ("/api/prismatic", {"enabled": False}),
        ("/api/gripper", {"closed": True}),
    ):
        r = arm.put(path, json=body)
        assert r.status_code == 409, path
        assert r.json() == {"detail": expected}


def test_prismatic_toggle(arm: httpx.Client) -> None:
    """Locking reports the extension it is locked at; the state follows; enabling clears it."""
    r = arm.put("/api/prismatic", json={"enabled": False})
    assert r.status_code == 200
    body = r.json()
    assert body["enabled"] is False
    q_p = arm.get("/api/state").json()["q"][0]
    assert body["q_p_lock_m"] == pytest.approx(q_p, abs=0.01)
    assert arm.get("/api/state").json()["prismatic_enabled"] is False
    assert arm.get("/api/prismatic").json() == body
    r = arm.put("/api/prismatic", json={"enabled": True})
    assert r.status_code == 200
    assert r.json() == {"enabled": True, "q_p_lock_m": None}
    assert arm.get("/api/state").json()["prismatic_enabled"] is True


def test_gripper_toggle(arm: httpx.Client) -> None:
    """The gripper command shows in the state."""
    r = arm.put("/api/gripper", json={"closed": True})
    assert r.status_code == 200
    assert r.json() == {"closed": True}
    assert arm.get("/api/state").json()["gripper_closed"] is True
    assert arm.put("/api/gripper", json={"closed": False}).json() == {"closed": False}


@pytest.mark.parametrize(
    ("path", "body", "detail"),
    [
        ("/api/prismatic", {"enabled": "true"}, "enabled: must be true or false, got a string"),
        ("/api/prismatic", {"enabled": 1}, "enabled: must be true or false, got a number"),
        ("/api/prismatic", {}, "enabled: required"),
        ("/api/gripper", {"closed": None}, "closed: must be true or false, got null"),
        ("/api/gripper", {"close": True}, "closed: required; close: unknown field"),
    ],
)
def test_switches_need_json_booleans(
    http: httpx.Client, path: str, body: object, detail: str
) -> None:
    """No truthy strings or numbers: a switch is exactly true or false."""
    r = http.put(path, json=body)
    assert r.status_code == 422
    assert r.json()["detail"].startswith(f"invalid request: {detail}"), r.json()


def test_operator_token(live: LiveServer, arm: httpx.Client) -> None:
    """With a token, mutating requests need it (401 without, 403 wrong); the e-stop never does."""
    runtime = live.runtime
    assert runtime is not None
    original = runtime.settings
    live.call(lambda: setattr(runtime, "settings", dataclasses.replace(original, token="s3cret")))
    try:
        goal = {"position_m": near_tip(arm)}
        r = arm.put("/api/target", json=goal)
        assert r.status_code == 401
        assert r.json()["detail"].startswith("this server needs the operator token")
        assert r.headers["www-authenticate"] == "Bearer"
        r = arm.put("/api/target", json=goal, headers={"Authorization": "Bearer nope"})
        assert r.status_code == 403
        assert r.json() == {"detail": "wrong operator token"}
        ok = {"Authorization": "Bearer s3cret"}
        assert arm.put("/api/target", json=goal, headers=ok).status_code == 200
        assert arm.get("/api/config").json()["token_required"] is True
        assert arm.get("/api/state").status_code == 200
        assert arm.post("/api/estop").status_code == 200
        assert arm.post("/api/reset").status_code == 401
        assert rearm(arm, ok).status_code == 200
    finally:
        live.call(lambda: setattr(runtime, "settings", original))
