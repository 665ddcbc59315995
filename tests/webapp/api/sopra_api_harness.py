"""The API tests' live server: a real `Runtime`, `TaskRunner` and uvicorn on a free port, all
on one asyncio loop in a background thread, with a `sopra bridge sim` child so the arm is
live. Tests talk to it over HTTP from the test thread (httpx, sync). Defined in
tests/sopra_test_support.py, shared with other tests."""

from __future__ import annotations

import time

import httpx
from sopra_test_support import LiveServer, free_port, wait_for

__all__ = ["LiveServer", "free_port", "near_tip", "rearm", "tip", "wait_for"]


def tip(http: httpx.Client) -> list[float]:
    """The measured tip position (m) from `GET /api/state`."""
    return http.get("/api/state").json()["tip_position_m"]


def near_tip(http: httpx.Client, dz_m: float = 0.005) -> list[float]:
    """A target `dz_m` straight above the tip. Up, because the idle arm hangs at the bottom
    of its workspace: a sideways step from there can leave the sampled set (a CI flake)."""
    p = tip(http)
    return [p[0], p[1], p[2] + dz_m]


def rearm(http: httpx.Client, headers: dict[str, str] | None = None) -> httpx.Response:
    """`POST /api/reset`, retried for up to 3 s while it is refused for stale mocap: on a
    loaded machine frames can be late for a moment, and then refusing is right."""
    deadline = time.monotonic() + 3.0
    while True:
        r = http.post("/api/reset", headers=headers)
        if r.status_code != 409 or not r.json()["detail"].startswith("cannot re-arm"):
            return r
        if time.monotonic() > deadline:
            return r
        time.sleep(0.05)
