"""Fixtures of the API tests: the live server (`sopra_api_harness.LiveServer`), shared by the
session, an httpx client on it, and `arm`, which puts the arm back after a test."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from sopra_api_harness import LiveServer, wait_for

from webapp.core.task_runner import FINAL

API_TESTS = Path(__file__).parent
_running: list[LiveServer] = []


def pytest_runtest_teardown(item: pytest.Item, nextitem: pytest.Item | None) -> None:
    """After the last API test, stop the live server (pytest would keep a session fixture to
    the session's end; a package scope needs an `__init__.py` these directories lack). Left
    running, its loop, link and simulator took 20-40 % of a core in the test process while
    later modules ran, and their in-process servers shared the GIL with it."""
    if nextitem is None or API_TESTS not in nextitem.path.parents:
        while _running:
            _running.pop().stop()


@pytest.fixture(scope="session")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    """The live server, shared by the API tests (started once, ~3 s; stopped after the last
    of them)."""
    server = LiveServer(tmp_path_factory.mktemp("api") / "bridge.stderr")
    _running.append(server)
    try:
        server.start()
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="session")
def http(live: LiveServer) -> Iterator[httpx.Client]:
    """An httpx client on the live server's base URL."""
    with httpx.Client(base_url=live.base_url, timeout=10.0) as client:
        yield client


@pytest.fixture
def arm(live: LiveServer, http: httpx.Client) -> Iterator[httpx.Client]:
    """The client, with the arm put back afterwards: no task running, re-armed, prismatic on,
    gripper open, holding, the control lease free."""
    yield http
    runner, runtime = live.runner, live.runtime
    assert runner is not None and runtime is not None
    live.free_lease()  # a test's client may hold it (the clean-up commands anonymously)
    for task in live.call(runner.list):
        if task.status not in FINAL:
            http.delete(f"/api/tasks/{task.id}")
    wait_for(lambda: all(t.status in FINAL for t in live.call(runner.list)), 5.0, "tasks to stop")
    state = http.get("/api/state").json()
    if state["mode"] in ("estop", "safe"):  # safe: a latched fault (e.g. a mocap stall)
        wait_for(lambda: http.post("/api/reset").status_code == 200, 5.0, "re-arm")
    assert http.put("/api/prismatic", json={"enabled": True}).status_code == 200
    assert http.put("/api/gripper", json={"closed": False}).status_code == 200
    wait_for(lambda: http.get("/api/state").json()["mode"] == "holding", 5.0, "holding")
