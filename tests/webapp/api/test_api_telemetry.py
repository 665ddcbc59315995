"""The telemetry stream (server-sent events) against the live server."""

from __future__ import annotations

import json
import time

import httpx
from sopra_api_harness import LiveServer, wait_for

from hw.messages import TelemetryState
from webapp.api import telemetry

STATE_FIELDS = set(TelemetryState.__struct_fields__)


def read_stream(http: httpx.Client, seconds: float) -> tuple[list[dict], list[str], float]:
    """States and comment lines of the stream for `seconds`, and the time to the first state."""
    states: list[dict] = []
    comments: list[str] = []
    first = float("nan")
    t0 = time.monotonic()
    with http.stream("GET", "/api/telemetry/stream") as r:
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("text/event-stream")
        assert r.headers["cache-control"] == "no-cache"
        for line in r.iter_lines():
            if line.startswith("data: "):
                states.append(json.loads(line[6:]))
                if len(states) == 1:
                    first = time.monotonic() - t0
            elif line.startswith(":"):
                comments.append(line)
            if time.monotonic() - t0 > seconds:
                break
    return states, comments, first


def test_stream_yields_states(live: LiveServer, http: httpx.Client) -> None:
    """At least 5 states a second, each with every telemetry field, the first at once; the
    subscription ends with the connection."""
    runtime = live.runtime
    assert runtime is not None
    baseline = live.call(lambda: len(runtime._streams))
    states, _, first = read_stream(http, 1.0)
    assert len(states) >= 5
    assert first < 0.5
    for s in states:
        assert set(s) >= STATE_FIELDS
        assert len(s["tip_position_m"]) == 3
    assert [s["t_ns"] for s in states] == sorted(s["t_ns"] for s in states)
    wait_for(lambda: live.call(lambda: len(runtime._streams)) == baseline, 3.0, "the unsubscribe")


def test_states_queued_before_the_first_are_not_sent_after_it(
    live: LiveServer, http: httpx.Client
) -> None:
    """A state fanned into the stream's queue before its fresh first state was taken (the
    control thread publishes every 20 ms) is older than that one: it is dropped, so the
    stream never goes back in time."""
    runtime = live.runtime
    assert runtime is not None
    old = live.call(runtime.state)
    subscribe = runtime.subscribe

    def subscribe_with_an_old_state_queued() -> object:
        queue = subscribe()
        queue.put_nowait(old)
        return queue

    live.call(lambda: setattr(runtime, "subscribe", subscribe_with_an_old_state_queued))
    try:
        states, _, _ = read_stream(http, 0.5)
    finally:
        live.call(lambda: delattr(runtime, "subscribe"))
    assert len(states) >= 3
    assert old.t_ns not in [s["t_ns"] for s in states]
    assert [s["t_ns"] for s in states] == sorted(s["t_ns"] for s in states)


def test_quiet_stream_sends_heartbeats(live: LiveServer, http: httpx.Client) -> None:
    """With no telemetry coming, the stream sends comment lines instead of going silent."""
    control = live.runtime.control if live.runtime else None
    assert control is not None
    hook, heartbeat = control.on_telemetry, telemetry.HEARTBEAT_S
    telemetry.HEARTBEAT_S = 0.2
    live.call(lambda: setattr(control, "on_telemetry", None))
    try:
        states, comments, _ = read_stream(http, 1.0)
    finally:
        live.call(lambda: setattr(control, "on_telemetry", hook))
        telemetry.HEARTBEAT_S = heartbeat
    assert len(states) == 1  # the current state, sent on connecting
    assert comments.count(": heartbeat") >= 3


def test_several_streams_at_once(live: LiveServer, http: httpx.Client) -> None:
    """Two clients each get the states; neither starves the other or the API."""
    with (
        httpx.Client(base_url=live.base_url, timeout=10.0) as other,
        other.stream("GET", "/api/telemetry/stream") as r,
    ):
        lines = r.iter_lines()
        states, _, _ = read_stream(http, 0.6)
        first_lines = [line for _, line in zip(range(20), lines, strict=False)]
        assert http.get("/api/health").status_code == 200
    assert len(states) >= 3
    assert sum(1 for line in first_lines if line.startswith("data:")) >= 5
