"""Access: the operator token (401 without, 403 wrong, reading open, e-stop free), the
host-binding rule, the control lease (one commanding client, heartbeat, expiry, holder
shown) and the CORS allow-list — against a second live server with a token, CORS origins
and short lease times, and against `sopra serve`'s argument handling (nothing bound)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from sopra_api_harness import LiveServer, near_tip, rearm, wait_for

import webapp.serve
from control.description import load_description
from webapp import cli
from webapp.core.access import is_loopback, operator_token
from webapp.core.runtime import ServeSettings
from webapp.core.task_runner import FINAL
from webapp.serve import ServeError, serve

TOKEN = "s3cret-operator-token"
OK = {"Authorization": f"Bearer {TOKEN}"}
WRONG = {"Authorization": "Bearer not-the-token"}
ORIGIN = "https://ops.example:8443"
LEASE_S = 2.0
IMPLICIT_S = 1.0


@pytest.fixture(scope="module")
def guarded(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    """A live server with an operator token, one CORS origin and short leases."""
    tmp = tmp_path_factory.mktemp("access")
    server = LiveServer(
        tmp / "bridge.stderr",
        token=TOKEN,
        cors_origins=(ORIGIN,),
        lease_s=LEASE_S,
        implicit_lease_s=IMPLICIT_S,
        data_dir=tmp / "data",
    )
    try:
        server.start()
        yield server
    finally:
        server.stop()


@pytest.fixture
def g(guarded: LiveServer) -> Iterator[httpx.Client]:
    """A client on the guarded server; afterwards the lease is free and no task runs."""
    with httpx.Client(base_url=guarded.base_url, timeout=10.0) as client:
        yield client
        runner = guarded.runner
        assert runner is not None
        guarded.free_lease()
        for task in guarded.call(runner.list):
            if task.status not in FINAL:
                guarded.call(lambda task=task: runner.cancel(task.id))
        wait_for(lambda: all(t.status in FINAL for t in guarded.call(runner.list)), 5.0, "tasks")
        if client.get("/api/state").json()["mode"] == "estop":
            assert rearm(client, OK).status_code == 200
            guarded.free_lease()


def as_client(name: str) -> dict[str, str]:
    return {**OK, "X-Sopra-Client": name}


# --- the token ------------------------------------------------------------------------------


def mutating(http: httpx.Client) -> list[tuple[str, str, Any]]:
    """(method, path, json body) of every request that needs the token."""
    return [
        ("PUT", "/api/target", {"position_m": near_tip(http)}),
        ("PUT", "/api/prismatic", {"enabled": True}),
        ("PUT", "/api/gripper", {"closed": False}),
        ("POST", "/api/tasks", {"kind": "trajectory", "shape": "circle"}),
        ("DELETE", "/api/tasks/no-such-task", None),
        ("POST", "/api/reset", None),
        ("POST", "/api/lease", {"client": "alice"}),
        ("DELETE", "/api/lease", None),
    ]


def test_commands_need_the_token_401_without_403_wrong(g: httpx.Client) -> None:
    """Every mutating request answers 401 (with WWW-Authenticate) without the token and 403
    with a wrong one, and changes nothing."""
    before = g.get("/api/state").json()
    for method, path, body in mutating(g):
        r = g.request(method, path, json=body)
        assert r.status_code == 401, (method, path, r.text)
        assert r.json()["detail"].startswith("this server needs the operator token")
        assert r.headers["www-authenticate"] == "Bearer"
        r = g.request(method, path, json=body, headers=WRONG)
        assert r.status_code == 403, (method, path, r.text)
        assert r.json() == {"detail": "wrong operator token"}
        r = g.request(method, path, json=body, headers={"Authorization": "Basic abc"})
        assert r.status_code == 401, (method, path, r.text)
    after = g.get("/api/state").json()
    assert after["target_position_m"] == before["target_position_m"]
    assert g.get("/api/tasks").json()["tasks"] == []
    assert g.get("/api/lease").json()["held"] is False


def test_the_right_token_commands(g: httpx.Client) -> None:
    """With the token the same commands go through (the e-stop needs none)."""
    r = g.put("/api/target", json={"position_m": near_tip(g)}, headers=OK)
    assert r.status_code == 200, r.text
    assert g.put("/api/gripper", json={"closed": False}, headers=OK).status_code == 200
    r = g.delete("/api/tasks/no-such-task", headers=OK)
    assert r.status_code == 404


def test_reading_stays_open_to_observers(g: httpx.Client) -> None:
    """State, scene, tasks, target, lease, config, health and the telemetry stream need no
    token."""
    for path in (
        "/api/state",
        "/api/scene",
        "/api/tasks",
        "/api/target",
        "/api/prismatic",
        "/api/gripper",
        "/api/lease",
        "/api/config",
        "/api/health",
        "/api/telemetry/events",
    ):
        r = g.get(path)
        assert r.status_code == 200, (path, r.text)
    assert g.get("/api/config").json()["token_required"] is True
    with g.stream("GET", "/api/telemetry/stream") as r:
        assert r.status_code == 200
        for line in r.iter_lines():
            if line.startswith("data:"):
                break


def test_estop_needs_no_token_and_no_lease(guarded: LiveServer, g: httpx.Client) -> None:
    """Anyone who reaches the server can stop the arm, even while another client holds the
    lease; re-arming needs the token and the lease."""
    assert g.post("/api/lease", json={"client": "alice"}, headers=OK).status_code == 200
    r = g.post("/api/estop")
    assert r.status_code == 200
    wait_for(lambda: g.get("/api/state").json()["mode"] == "estop", 2.0, "the e-stop")
    assert g.post("/api/reset").status_code == 401
    r = g.post("/api/reset", headers=as_client("bob"))
    assert r.status_code == 409
    assert "'alice'" in r.json()["detail"]
    r = rearm(g, as_client("alice"))
    assert r.status_code == 200, r.text


# --- the host-binding rule (nothing is bound) ----------------------------------------------


@pytest.mark.parametrize(
    ("host", "loopback"),
    [
        ("127.0.0.1", True),
        ("127.0.0.2", True),
        ("::1", True),
        ("[::1]", True),
        ("localhost", True),
        ("0.0.0.0", False),
        ("::", False),
        ("192.168.1.20", False),
        ("robot-pc.lab", False),
    ],
)
def test_only_loopback_hosts_go_without_a_token(host: str, loopback: bool) -> None:
    """A token is generated for every non-loopback host; `--token` always wins."""
    assert is_loopback(host) is loopback
    needed = operator_token(host, None)
    assert (needed.token is None) is loopback
    assert needed.generated is not loopback
    assert operator_token(host, "given") == ("given", False)


def test_generated_tokens_are_long_and_differ() -> None:
    """Two generated tokens differ and carry ≥ 32 URL-safe characters."""
    a, b = operator_token("0.0.0.0", None).token, operator_token("0.0.0.0", None).token
    assert a is not None and b is not None and a != b
    assert len(a) >= 32 and a.replace("-", "").replace("_", "").isalnum()


@pytest.fixture
def captured(monkeypatch: pytest.MonkeyPatch) -> list[ServeSettings]:
    """`sopra serve`'s settings, with `serve` replaced so nothing starts or binds."""
    seen: list[ServeSettings] = []

    async def fake_serve(settings: ServeSettings, description: object, say: object) -> None:
        seen.append(settings)

    monkeypatch.setattr(webapp.serve, "serve", fake_serve)
    return seen


def test_serve_on_a_public_host_prints_a_generated_token_once(
    captured: list[ServeSettings], capsys: pytest.CaptureFixture[str]
) -> None:
    """`sopra serve --host 0.0.0.0` without --token generates one, prints it once, and the
    server requires it."""
    assert cli.main(["serve", "--host", "0.0.0.0"]) == 0
    out = capsys.readouterr().out
    (settings,) = captured
    assert settings.host == "0.0.0.0"
    assert settings.token is not None and len(settings.token) >= 32
    assert out.count(settings.token) == 1
    assert "Authorization: Bearer" in out


def test_serve_on_loopback_needs_no_token_and_given_tokens_are_not_printed(
    captured: list[ServeSettings], capsys: pytest.CaptureFixture[str]
) -> None:
    """Loopback without --token: no token; with --token: that one, never echoed."""
    assert cli.main(["serve"]) == 0
    assert cli.main(["serve", "--host", "0.0.0.0", "--token", "mine-123"]) == 0
    out = capsys.readouterr().out
    assert [s.token for s in captured] == [None, "mine-123"]
    assert "mine-123" not in out


def test_serve_takes_cors_origins_and_refuses_malformed_ones(
    captured: list[ServeSettings], capsys: pytest.CaptureFixture[str]
) -> None:
    """`--cors-origin` repeats; none by default; a path or missing scheme is exit 2."""
    assert cli.main(["serve"]) == 0
    argv = ["serve", "--cors-origin", "https://a.example", "--cors-origin", "http://b:8080"]
    assert cli.main(argv) == 0
    assert [s.cors_origins for s in captured] == [(), ("https://a.example", "http://b:8080")]
    for bad in ("a.example", "https://a.example/", "ftp://a", ""):
        assert cli.main(["serve", "--cors-origin", bad]) == 2
        assert "--cors-origin" in capsys.readouterr().err
    assert cli.main(["serve", "--token", " "]) == 2
    assert "--token" in capsys.readouterr().err


def test_serve_refuses_a_public_host_without_a_token(tmp_path: Path) -> None:
    """Settings built without the CLI cannot bind a public interface without a token."""
    settings = ServeSettings(host="0.0.0.0", token=None, data_dir=tmp_path)
    with pytest.raises(ServeError, match="operator token is required"):
        asyncio.run(serve(settings, load_description(), say=lambda _: None))


# --- the control lease ---------------------------------------------------------------------


def test_lease_gives_one_client_control_and_names_the_holder(g: httpx.Client) -> None:
    """While alice holds the lease, bob's and anonymous commands are 409 naming alice; GET
    shows who holds it, since when and for how long more; releasing frees it for bob."""
    t0_ns = time.time_ns()
    r = g.post("/api/lease", json={"client": "alice", "label": "alice's script"}, headers=OK)
    assert r.status_code == 200, r.text
    lease = r.json()
    assert lease["held"] and lease["client"] == "alice" and lease["implicit"] is False
    shown = g.get("/api/lease").json()
    assert shown["client"] == "alice" and shown["label"] == "alice's script"
    assert shown["lease_id"] == lease["lease_id"]
    assert t0_ns <= shown["since_ns"] <= time.time_ns()
    assert 0.0 < shown["expires_in_s"] <= LEASE_S
    for headers in (as_client("bob"), OK):
        r = g.put("/api/gripper", json={"closed": False}, headers=headers)
        assert r.status_code == 409
        detail = r.json()["detail"]
        assert "control lease held by client 'alice' (alice's script)" in detail
        assert "DELETE /api/lease" in detail
    r = g.post("/api/lease", json={"client": "bob"}, headers=OK)
    assert r.status_code == 409 and "'alice'" in r.json()["detail"]
    r = g.delete("/api/lease", headers=as_client("bob"))
    assert r.status_code == 409 and "only its holder" in r.json()["detail"]
    assert g.put("/api/gripper", json={"closed": False}, headers=as_client("alice")).is_success
    r = g.delete("/api/lease", headers=as_client("alice"))
    assert r.status_code == 200 and r.json()["held"] is False
    assert g.delete("/api/lease", headers=as_client("alice")).json()["held"] is False
    assert g.post("/api/lease", json={"client": "bob"}, headers=OK).json()["client"] == "bob"


def test_every_guarded_command_respects_the_lease(g: httpx.Client) -> None:
    """Target, prismatic, gripper, task create and cancel and reset are all 409 for a client
    without the lease."""
    assert g.post("/api/lease", json={"client": "alice"}, headers=OK).status_code == 200
    bob = as_client("bob")
    requests: list[tuple[str, str, Any]] = [
        ("PUT", "/api/target", {"position_m": near_tip(g)}),
        ("PUT", "/api/prismatic", {"enabled": True}),
        ("PUT", "/api/gripper", {"closed": True}),
        ("POST", "/api/tasks", {"kind": "trajectory", "shape": "circle"}),
        ("DELETE", "/api/tasks/no-such-task", None),
        ("POST", "/api/reset", None),
    ]
    for method, path, body in requests:
        r = g.request(method, path, json=body, headers=bob)
        assert r.status_code == 409, (method, path, r.text)
        assert "'alice'" in r.json()["detail"]
    assert g.get("/api/gripper").json()["closed"] is False
    assert g.get("/api/tasks").json()["tasks"] == []


def test_lease_expires_without_heartbeat_and_lives_with_it(g: httpx.Client) -> None:
    """Heartbeats (repeated POSTs) keep the lease past its lifetime; without them it lapses
    after `lease_s` and anyone may command."""
    assert g.post("/api/lease", json={"client": "alice"}, headers=OK).status_code == 200
    t_end = time.monotonic() + 1.6 * LEASE_S
    while time.monotonic() < t_end:
        assert g.post("/api/lease", json={"client": "alice"}, headers=OK).status_code == 200
        t_last = time.monotonic()
        r = g.put("/api/gripper", json={"closed": False}, headers=as_client("bob"))
        assert r.status_code == 409
        time.sleep(LEASE_S / 4)
    wait_for(lambda: g.get("/api/lease").json()["held"] is False, 3 * LEASE_S, "the lapse")
    assert time.monotonic() - t_last >= 0.8 * LEASE_S
    r = g.put("/api/gripper", json={"closed": False}, headers=as_client("bob"))
    assert r.status_code == 200


def test_a_command_on_a_free_lease_takes_a_short_implicit_one(g: httpx.Client) -> None:
    """A command without a lease (anonymous here) takes an implicit lease for a moment; other
    clients are refused during it and may command after it."""
    assert g.put("/api/gripper", json={"closed": False}, headers=OK).status_code == 200
    lease = g.get("/api/lease").json()
    assert lease["held"] and lease["implicit"] is True
    assert lease["client"] == "anonymous@127.0.0.1"
    assert lease["expires_in_s"] <= IMPLICIT_S
    r = g.put("/api/gripper", json={"closed": False}, headers=as_client("bob"))
    assert r.status_code == 409 and "'anonymous@127.0.0.1'" in r.json()["detail"]
    wait_for(lambda: g.get("/api/lease").json()["held"] is False, 3 * IMPLICIT_S, "lapse")
    assert g.put("/api/gripper", json={"closed": False}, headers=as_client("bob")).is_success


def test_malformed_client_ids_are_422(g: httpx.Client) -> None:
    """Client ids are 1–64 characters of letters, digits and `._:@/+-`."""
    for bad in ("", "a b", "x" * 65, "é"):
        r = g.post("/api/lease", json={"client": bad}, headers=OK)
        assert r.status_code == 422, (bad, r.text)
        assert "client" in r.json()["detail"]
    r = g.put("/api/gripper", json={"closed": False}, headers={**OK, "X-Sopra-Client": "a b"})
    assert r.status_code == 422
    assert "X-Sopra-Client" in r.json()["detail"]


# --- CORS ------------------------------------------------------------------------------------


def test_cors_allows_the_listed_origin_only(g: httpx.Client) -> None:
    """The listed origin gets the CORS headers (simple and preflight, with the token and
    client headers allowed); another origin gets none."""
    r = g.get("/api/state", headers={"Origin": ORIGIN})
    assert r.headers["access-control-allow-origin"] == ORIGIN
    preflight = {
        "Origin": ORIGIN,
        "Access-Control-Request-Method": "PUT",
        "Access-Control-Request-Headers": "authorization, content-type, x-sopra-client",
    }
    r = g.options("/api/target", headers=preflight)
    assert r.status_code == 200
    assert r.headers["access-control-allow-origin"] == ORIGIN
    assert "PUT" in r.headers["access-control-allow-methods"]
    allowed = r.headers["access-control-allow-headers"].lower()
    assert {"authorization", "x-sopra-client"} <= {h.strip() for h in allowed.split(",")}
    r = g.put("/api/target", json={"position_m": [0, 0, 0]}, headers={"Origin": ORIGIN})
    assert r.status_code == 401 and r.headers["access-control-allow-origin"] == ORIGIN
    evil = "https://evil.example"
    r = g.get("/api/state", headers={"Origin": evil})
    assert "access-control-allow-origin" not in r.headers
    r = g.options("/api/target", headers={**preflight, "Origin": evil})
    assert "access-control-allow-origin" not in r.headers


def test_no_cors_headers_by_default(http: httpx.Client) -> None:
    """Without --cors-origin (the default server) no response carries CORS headers."""
    r = http.get("/api/state", headers={"Origin": ORIGIN})
    assert r.status_code == 200
    assert not [h for h in r.headers if h.startswith("access-control-")]
    r = http.options(
        "/api/target", headers={"Origin": ORIGIN, "Access-Control-Request-Method": "PUT"}
    )
    assert "access-control-allow-origin" not in r.headers
