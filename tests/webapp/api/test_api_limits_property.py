"""Pressure limits hold on the wire, whatever clients do: random sequences of API calls
(targets near and far, mode switches, e-stops, tasks started and cancelled) against the
live server, while a separate Zenoh session records every `valves/cmd` the server sends.
No command may leave [0, limit] on any channel, and `seq` is in order with no repeats (at
most 1 % lost on the wire)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sopra_api_harness import LiveServer

from hw.keys import Keys
from hw.messages import MessageError, decode_valve_command
from hw.session import ZenohSettings, open_session


class WireRecorder:
    """Every valves/cmd seen on the wire: (seq, pressures), and any that failed to decode."""

    def __init__(self, live: LiveServer) -> None:
        assert live.runtime is not None
        self.limits = live.runtime.robot.pressure_limits_pa
        self.n = len(self.limits)
        self.lock = threading.Lock()
        self.commands: list[tuple[int, np.ndarray]] = []
        self.malformed: list[str] = []
        self.session = open_session(ZenohSettings(connect=(live.zenoh_endpoint,)))
        self.sub = self.session.declare_subscriber(
            Keys(live.settings.robot).valves_cmd, self._on_sample
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            cmd = decode_valve_command(sample.payload.to_bytes(), self.n)
        except MessageError as exc:
            with self.lock:
                self.malformed.append(str(exc))
            return
        with self.lock:
            self.commands.append((cmd.seq, np.array(cmd.pressure_pa)))

    def take(self) -> tuple[list[tuple[int, np.ndarray]], list[str]]:
        with self.lock:
            out = (self.commands, self.malformed)
            self.commands, self.malformed = [], []
        return out

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def wire(live: LiveServer) -> Iterator[WireRecorder]:
    recorder = WireRecorder(live)
    deadline = time.monotonic() + 5.0
    while not recorder.commands and time.monotonic() < deadline:
        time.sleep(0.05)
    try:
        yield recorder
    finally:
        recorder.close()


coordinate = st.one_of(st.floats(-0.15, 0.15), st.sampled_from([-9.0, 9.0, 0.0]))
height = st.one_of(st.floats(-0.45, -0.2), st.sampled_from([-9.0, 9.0]))
point = st.tuples(coordinate, coordinate, height).map(list)
calls = st.one_of(
    st.tuples(st.just("target"), point),
    st.tuples(st.just("prismatic"), st.booleans()),
    st.tuples(st.just("gripper"), st.booleans()),
    st.tuples(st.just("estop"), st.none()),
    st.tuples(st.just("reset"), st.none()),
    st.tuples(st.just("line"), st.floats(1.0, 2.0)),
    st.tuples(st.just("pick"), st.tuples(point, point)),
    st.tuples(st.just("cancel"), st.none()),
    st.tuples(st.just("wait"), st.floats(0.02, 0.3)),
)


def perform(http: httpx.Client, call: tuple[str, Any]) -> int:
    kind, arg = call
    if kind == "target":
        return http.put("/api/target", json={"position_m": arg}).status_code
    if kind in ("prismatic", "gripper"):
        body = {"enabled": arg} if kind == "prismatic" else {"closed": arg}
        return http.put(f"/api/{kind}", json=body).status_code
    if kind in ("estop", "reset"):
        return http.post(f"/api/{kind}").status_code
    if kind == "line":
        body = {"kind": "trajectory", "shape": "line", "params": {"duration_s": arg}}
        return http.post("/api/tasks", json=body).status_code
    if kind == "pick":
        body = {"kind": "pick_place", "pick_m": arg[0], "place_m": arg[1]}
        return http.post("/api/tasks", json=body).status_code
    if kind == "cancel":
        tasks = http.get("/api/tasks").json()["tasks"]
        open_ = [t for t in tasks if t["status"] in ("queued", "running")]
        return http.delete(open_[-1]["url"]).status_code if open_ else 200
    time.sleep(arg)
    return 200


@settings(
    max_examples=20,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(sequence=st.lists(calls, min_size=1, max_size=8))
def test_no_command_on_the_wire_leaves_the_limits(
    arm: httpx.Client, wire: WireRecorder, sequence: list[tuple[str, Any]]
) -> None:
    wire.take()
    for call in sequence:
        status = perform(arm, call)
        assert status < 500, f"{call} → {status}"
    time.sleep(0.1)  # the last commands reach the recorder
    commands, malformed = wire.take()
    assert not malformed, malformed
    assert len(commands) > 0
    seqs = np.array([seq for seq, _ in commands])
    pressures = np.stack([p for _, p in commands])
    assert np.all(pressures >= 0.0), f"negative pressure {pressures.min()} Pa"
    over = pressures - wire.limits
    assert np.all(over <= 0.0), f"over the limit by {over.max()} Pa"
    # In order, none repeated; a rare loss is the wire's (the command publisher drops rather
    # than blocks the loop when Zenoh's queue is full), never the server skipping a seq.
    steps = np.diff(seqs)
    assert np.all(steps >= 1), f"seq out of order or repeated: {seqs[:-1][steps < 1][:5]}"
    lost = int((steps - 1).sum())
    assert lost <= max(2, 0.01 * len(seqs)), f"{lost} commands lost on the wire"
