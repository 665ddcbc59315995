"""E-stop and re-arm against the live server."""

from __future__ import annotations

import time

import httpx
from sopra_api_harness import LiveServer, rearm, wait_for

VENTED_PA = 100.0
"""Measured pressure below which a channel counts as vented [Pa]."""


def test_estop_vents_everything_and_reset_rearms(arm: httpx.Client) -> None:
    """E-stop: mode estop, every commanded pressure 0 at once, measured ones follow; reset
    holds the current pose."""
    r = arm.post("/api/estop")
    assert r.status_code == 200
    assert r.json() == {
        "mode": "estop",
        "detail": "e-stop latched: all channels vented; POST /api/reset re-arms",
    }
    state = arm.get("/api/state").json()
    assert state["mode"] == "estop"
    assert state["pressure_pa"] == [0.0] * 8
    wait_for(
        lambda: max(arm.get("/api/state").json()["measured_pressure_pa"]) < VENTED_PA,
        3.0,
        "the measured pressures to vent",
    )
    assert arm.post("/api/estop").status_code == 200  # latching twice is harmless
    r = rearm(arm)
    assert r.status_code == 200
    assert r.json() == {"mode": "holding", "detail": "re-armed: holding the current pose"}
    assert arm.get("/api/state").json()["mode"] == "holding"
    # Re-armed while the vented arm may still be falling to its stop: it holds where it is
    # measured then, so the error settles rather than being small at once.
    wait_for(lambda: arm.get("/api/state").json()["tip_error_m"] < 0.02, 2.0, "the arm to hold")


def test_reset_refused_for_a_passing_reason_is_still_409(
    live: LiveServer, arm: httpx.Client
) -> None:
    """Reset refused, but the blocker gone when the answer is written (frames came back in
    between): still 409, with the first thing to check. (The blockers' own texts are tested
    on the loop in tests/webapp/test_control_loop.py; here the live mocap would make them
    depend on the machine's load.)"""
    runtime = live.runtime
    assert runtime is not None
    live.call(lambda: setattr(runtime, "reset", lambda: False))
    live.call(lambda: setattr(runtime, "rearm_blocker", lambda: None))
    try:
        r = arm.post("/api/reset")
    finally:
        live.call(lambda: delattr(runtime, "reset"))
        live.call(lambda: delattr(runtime, "rearm_blocker"))
    assert r.status_code == 409
    assert r.json() == {
        "detail": "cannot re-arm: no mocap estimate of the arm yet (is the mocap bridge "
        "running? see GET /api/health)"
    }


def test_a_stalled_api_loop_does_not_stall_the_control_loop(live: LiveServer) -> None:
    """The control loop runs on its own thread: while the API's loop is blocked for 300 ms
    (a handler gone wrong), ticks go on and the bridge keeps getting commands."""
    control = live.runtime.control if live.runtime else None
    assert control is not None
    t0_ns, seq = control.clock_ns(), control.seq

    async def blocking_handler() -> None:
        time.sleep(0.3)  # blocks the API's event loop, as a buggy handler would

    live.run(blocking_handler())
    expected = 0.3 * control.rate_hz
    # Steps run (seq counts commands sent), and no single overrun of 10 ticks or more: a
    # loop stalled with the API would skip ~60 at once. Odd misses of a loaded machine pass.
    assert control.seq - seq >= 0.5 * expected, f"{control.seq - seq} commands in 300 ms"
    overruns = [n for t_ns, n in list(control.stats.miss_events) if t_ns >= t0_ns]
    assert max(overruns, default=0) < 10, overruns
    assert control.mode == "holding"
