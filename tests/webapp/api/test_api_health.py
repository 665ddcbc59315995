"""Read-only endpoints against the live server: health, config, state, scene, events, the
landing page, the OpenAPI document, and JSON errors for unknown routes and methods."""

from __future__ import annotations

import json
import math
from typing import Any

import httpx
from sopra_api_harness import LiveServer

from hw.messages import TelemetryState

STATE_FIELDS = set(TelemetryState.__struct_fields__)


def test_health_reports_live_links(http: httpx.Client) -> None:
    """With the simulated bridge running, both bridges are alive and mocap is fresh."""
    r = http.get("/api/health")
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "ok"
    assert body["valves_alive"] is True
    assert body["mocap_alive"] is True
    assert body["missing_bridges"] == []
    assert not [f for f in body["faults"] if "not connected" in f]
    assert 0.0 <= body["mocap_age_s"] < 0.5
    assert body["mode"] == "holding"
    # A frame late by over 15 ms on a loaded machine shows as a passing "holding pressures"
    # fault; nothing is latched.
    assert not [f for f in body["faults"] if "latched" in f], body["faults"]


def test_config_gives_viewer_port_and_channels(live: LiveServer, http: httpx.Client) -> None:
    """The landing page builds the 3D view's link from `viser_port`."""
    r = http.get("/api/config")
    assert r.status_code == 200
    body = r.json()
    assert body["viser_port"] == live.settings.viser_port
    assert body["robot"] == live.settings.robot
    assert body["channel_names"][-2:] == ["piston", "pam"]
    assert len(body["channel_names"]) == 8
    assert body["token_required"] is False


def test_state_has_every_telemetry_field_and_loop_stats(http: httpx.Client) -> None:
    """GET /api/state is the telemetry/state message plus `loop`."""
    r = http.get("/api/state")
    assert r.status_code == 200
    body = r.json()
    assert set(body) >= STATE_FIELDS
    assert len(body["q"]) == len(body["q_dot"]) == 5
    assert len(body["tip_position_m"]) == len(body["target_position_m"]) == 3
    assert len(body["pressure_pa"]) == 8
    assert len(body["measured_pressure_pa"]) == 8
    assert body["mode"] == "holding"
    assert math.isfinite(body["tip_error_m"]) and body["tip_error_m"] < 0.05
    loop = body["loop"]
    assert loop["steps"] > 0
    assert {"misses", "deadline_miss_fraction", "compute_us", "lateness_us"} <= set(loop)
    # The served loop asked for real-time scheduling; the answer is shown either way.
    for key in ("scheduling", "link_scheduling"):
        assert loop[key].startswith(("SCHED_FIFO ", "SCHED_OTHER (SCHED_FIFO refused")), loop


def test_loop_timing_gives_the_newest_steps_percentiles(http: httpx.Client) -> None:
    """`GET /api/loop/timing?last=N`: compute and lateness over the loop's last N steps run
    (what `sopra bench --only served` reports per phase), clipped to its window; a `last`
    that is not a positive integer is a 422 that says which parameter."""
    r = http.get("/api/loop/timing", params={"last": 50})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["steps_run"] == 50
    for key in ("compute_us", "step_us", "lateness_us"):
        p = body[key]
        assert 0 < p["p50"] <= p["p99"] <= p["max"], body
    whole = http.get("/api/loop/timing", params={"last": 10**30}).json()
    assert 50 < whole["steps_run"] <= 20000
    for bad in ("0", "-3", "ten", "1.5"):
        r = http.get("/api/loop/timing", params={"last": bad})
        assert r.status_code == 422, (bad, r.text)
        assert "last" in r.text


def test_state_is_answered_before_the_app_with_the_routes_document(live: LiveServer) -> None:
    """`GET /api/state` is answered by `AnswerStateFirst` in front of FastAPI, with the
    document the route builds for the same state; any other request goes on to the app."""
    from webapp.api.state import AnswerStateFirst, state_document

    runtime, cache = live.app.state.runtime, live.app.state.loop_summary
    passed_on: list[str] = []

    async def app(scope: dict[str, Any], receive: Any, send: Any) -> None:
        passed_on.append(scope["path"])

    async def ask(path: str) -> tuple[list[dict[str, Any]], tuple[bytes, bytes]]:
        """What the front sends, and the route's document just before and just after (the
        control thread may publish a new state in between)."""
        sent: list[dict[str, Any]] = []

        async def send(message: dict[str, Any]) -> None:
            sent.append(message)

        front = AnswerStateFirst(app, runtime=runtime, loop_summary=cache)
        before = await state_document(runtime, runtime.control, cache)
        await front({"type": "http", "method": "GET", "path": path}, None, send)
        return sent, (before, await state_document(runtime, runtime.control, cache))

    sent, documents = live.run(ask("/api/state"))
    assert passed_on == []
    start, body = sent
    assert body["body"] in documents
    assert start["status"] == 200
    assert dict(start["headers"]) == {
        b"content-type": b"application/json",
        b"content-length": str(len(body["body"])).encode(),
    }
    assert set(json.loads(body["body"])) >= STATE_FIELDS | {"loop"}
    sent, _ = live.run(ask("/api/health"))
    assert sent == [] and passed_on == ["/api/health"]


def test_scene_lists_table_object_and_containers(http: httpx.Client) -> None:
    """Every scene object has a known kind and 3-vectors; there is a table and an object."""
    r = http.get("/api/scene")
    assert r.status_code == 200
    objects = r.json()["objects"]
    kinds = {o["kind"] for o in objects}
    assert {"table", "object", "container"} == kinds
    for o in objects:
        assert set(o) == {"name", "kind", "position_m", "size_m"}
        assert len(o["position_m"]) == 3 and len(o["size_m"]) == 3


def test_events_lists_the_bridges_appearing(http: httpx.Client) -> None:
    """The runtime's events are readable, newest last, limited by `limit`."""
    r = http.get("/api/telemetry/events", params={"limit": 200})
    assert r.status_code == 200
    details = [e["detail"] for e in r.json()["events"]]
    assert "server started" in details
    assert any("bridge appeared" in d for d in details)
    assert len(http.get("/api/telemetry/events", params={"limit": 1}).json()["events"]) == 1
    bad = http.get("/api/telemetry/events", params={"limit": 0})
    assert bad.status_code == 422
    assert bad.json()["detail"].startswith("invalid request: query parameter limit:")


def test_landing_page_links_docs_and_viewer(http: httpx.Client) -> None:
    """GET / is HTML with links to /docs and to the 3D view, fed by the SSE stream."""
    r = http.get("/")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/html")
    page = r.text
    assert 'href="/docs"' in page
    assert "viewer-link" in page and "viser_port" in page
    assert "/api/telemetry/stream" in page and "EventSource" in page
    # The robots this server sees, and a token field that never shows the token.
    assert 'fetch("/api/robots")' in page and 'id="robots"' in page
    assert '<input id="token" type="password"' in page and "prompt(" not in page


def test_robots_lists_this_server_with_how_to_reach_it(
    http: httpx.Client, live: LiveServer
) -> None:
    """GET /api/robots: this robot (found by its own liveliness token), its ports and hosts."""
    r = http.get("/api/robots")
    assert r.status_code == 200
    robots = {x["robot"]: x for x in r.json()["robots"]}
    me = robots[live.settings.robot]
    assert me["this"] is True and me["same_machine"] is True and me["token_required"] is False
    assert (
        me["viewer_port"] == live.settings.viser_port and me["api_port"] == live.settings.api_port
    )
    assert me["hosts"] == [live.settings.host]


def test_openapi_lists_every_path(http: httpx.Client) -> None:
    """/openapi.json documents all the routes; /docs serves the Swagger UI."""
    r = http.get("/openapi.json")
    assert r.status_code == 200
    paths = r.json()["paths"]
    expected = {
        "/api/health": {"get"},
        "/api/config": {"get"},
        "/api/state": {"get"},
        "/api/loop/timing": {"get"},
        "/api/scene": {"get"},
        "/api/target": {"get", "put"},
        "/api/prismatic": {"get", "put"},
        "/api/gripper": {"get", "put"},
        "/api/workspace": {"get"},
        "/api/workspace/mesh.glb": {"get"},
        "/api/tasks": {"get", "post"},
        "/api/tasks/{task_id}": {"get", "delete"},
        "/api/estop": {"post"},
        "/api/reset": {"post"},
        "/api/telemetry/stream": {"get"},
        "/api/telemetry/events": {"get"},
        "/api/robots": {"get"},
    }
    for path, methods in expected.items():
        assert path in paths, path
        assert methods <= set(paths[path]), (path, set(paths[path]))
    put_target = paths["/api/target"]["put"]["responses"]
    assert {"200", "409", "422"} <= set(put_target)
    docs = http.get("/docs")
    assert docs.status_code == 200 and "swagger" in docs.text.lower()


def test_unknown_route_is_json_404(http: httpx.Client) -> None:
    """An unknown route answers JSON naming the route and pointing to /docs."""
    r = http.get("/api/nope")
    assert r.status_code == 404
    assert r.headers["content-type"] == "application/json"
    assert r.json() == {"detail": "no such route: GET /api/nope (the API is listed at /docs)"}


def test_wrong_method_is_json_405(http: httpx.Client) -> None:
    """A known route with the wrong method names the allowed ones."""
    r = http.post("/api/health")
    assert r.status_code == 405
    assert r.json() == {"detail": "POST is not allowed on /api/health (allowed: GET)"}


def test_unexpected_error_is_json_500_and_the_server_keeps_running(
    live: LiveServer, http: httpx.Client
) -> None:
    """A bug behind a route answers a JSON 500 naming the error; the next request works."""
    runtime = live.runtime

    def broken() -> None:
        raise RuntimeError("scene catalog corrupted")

    live.call(lambda: setattr(runtime, "scene_objects", broken))
    try:
        r = http.get("/api/scene")
    finally:
        live.call(lambda: delattr(runtime, "scene_objects"))
    assert r.status_code == 500
    assert r.json() == {
        "detail": "internal error (RuntimeError: scene catalog corrupted); the server keeps running"
    }
    assert http.get("/api/scene").status_code == 200
    assert http.get("/api/health").json()["mode"] == "holding"
