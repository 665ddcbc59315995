"""When the viewer works, against a live system (real Runtime, real `sopra bridge sim`) and
fake browsers on viser's websocket protocol: nothing while no browser is connected, the
whole scene for a browser that connects, and few redraws of an arm at rest.

Figures measured here are printed (`pytest -s` shows them).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from viewer_live_system import (
    LiveSystem,
    arm_vertex_updates,
    port,
    wait_at_rest,
    wait_no_browser,
)
from viser_ws_client import BrowserClient

from webapp.viewer.arm_view import RIGID_NAME

pytestmark = pytest.mark.timeout(60)
Stats = dict[str, Any]


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveSystem]:
    system = LiveSystem(Path(tmp_path_factory.mktemp("viewer-redraw")))
    try:
        system.start()
        yield system
    finally:
        system.stop()


def test_no_browser_no_work_and_a_browser_that_connects_is_redrawn_at_once(
    live: LiveSystem,
) -> None:
    """With no browser, a second of live telemetry costs the viewer no redraw, no skipped
    one (the gate is not even asked) and no message to viser; its ticks only count
    themselves. A browser that connects then receives a fresh arm (a vertex update of
    both meshes after viser's replay of the stored scene) within three tick periods (the
    period the idle ticks just took on this machine) plus what that redraw cost here."""
    viewer = live.viewer
    assert viewer is not None and viewer.server is not None
    buffer = viewer.server._websock_server._broadcast_buffer  # viser's stored scene
    wait_no_browser(live)
    time.sleep(2.0 / viewer.rate_hz)  # a tick that began with a browser has ended
    snapshot = live.runtime.snapshot
    assert snapshot is not None
    t_ns0 = snapshot.state.t_ns
    before, messages0, t0 = viewer.stats(), buffer.message_counter, time.monotonic()
    time.sleep(1.0)
    after, messages1, t1 = viewer.stats(), buffer.message_counter, time.monotonic()
    snapshot = live.runtime.snapshot
    assert snapshot is not None
    telemetry_s = (snapshot.state.t_ns - t_ns0) * 1e-9
    idle_ticks = after["idle_ticks"] - before["idle_ticks"]
    period_s = (t1 - t0) / idle_ticks
    print(
        f"\nno browser for {t1 - t0:.2f} s: {idle_ticks} idle ticks ({period_s * 1e3:.1f} ms "
        f"apart, rate {viewer.rate_hz:g} Hz), telemetry advanced {telemetry_s:.2f} s, "
        f"{after['redraws'] - before['redraws']} redraws, {messages1 - messages0} messages"
    )
    assert telemetry_s > 0.5  # telemetry flowed
    assert idle_ticks >= 0.3 * viewer.rate_hz * (t1 - t0)  # the thread kept ticking
    assert after["ticks"] - before["ticks"] == idle_ticks
    assert after["redraws"] == before["redraws"]
    assert after["skipped_invisible"] == before["skipped_invisible"]
    assert messages1 == messages0

    async def scenario() -> tuple[float, float, float]:
        async with BrowserClient(port(live)) as a:
            t_connected = time.monotonic()
            await a.wait_for(lambda m: m["type"] == "ReplayDoneMessage", timeout_s=10.0)
            marker = next(
                i for i, (_, m) in enumerate(a.received) if m["type"] == "ReplayDoneMessage"
            )
            t_replayed = a.received[marker][0]
            # As long as a real browser would wait; the bound is checked below.
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                live_part = a.received[marker + 1 :]
                segments = arm_vertex_updates(live_part, 0.0, float("inf"))
                if segments and arm_vertex_updates(live_part, 0.0, float("inf"), RIGID_NAME):
                    return t_connected, t_replayed, segments[0]
                await asyncio.sleep(0.005)
            raise AssertionError("no arm redraw after the replay in 10 s")

    t_connected, t_replayed, t_fresh = asyncio.run(scenario())
    latency_s = t_fresh - max(t_connected, t_replayed)
    redraw_ms = viewer.stats()["update_ms"]["p99"]  # that redraw's own cost, here
    bound_s = 3 * period_s + redraw_ms * 1e-3
    print(
        f"browser connected: replay {(t_replayed - t_connected) * 1e3:.0f} ms, then a fresh "
        f"arm {latency_s * 1e3:.0f} ms later (bound {bound_s * 1e3:.0f} ms: three periods and "
        f"the redraw's {redraw_ms:.1f} ms)"
    )
    assert latency_s <= bound_s


REST_WINDOWS = 5
"""Windows of 3 s tried for one in which the arm truly rests: no stale-mocap hold moved it and
no telemetry gap restarted the filter (on a loaded machine both happen, and the gate then
rightly redraws real motion); the assertions hold on the first such window."""


@pytest.mark.timeout(180)  # the rest and up to REST_WINDOWS windows on a loaded machine
def test_a_resting_arm_is_redrawn_far_below_the_rate(live: LiveSystem) -> None:
    """At rest, mocap noise changes the estimate on every frame; the browser gets an arm
    redraw on at most a third of the ticks that had new telemetry, the rest are counted as
    `skipped_invisible`."""
    viewer = live.viewer
    assert viewer is not None
    control = live.runtime.control
    assert control is not None
    live.run(live.runtime.set_target(live.home))
    wait_at_rest(live)

    async def scenario() -> list[tuple[int, float, Stats, Stats, int]]:
        windows = []
        async with BrowserClient(port(live)) as a:
            await a.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
            await asyncio.sleep(0.5)  # past the redraw on connecting
            for _ in range(REST_WINDOWS):
                t0, before, holds0 = time.monotonic(), viewer.stats(), control.stats.stale_holds
                await asyncio.sleep(3.0)
                t1, after, holds1 = time.monotonic(), viewer.stats(), control.stats.stale_holds
                received = len(arm_vertex_updates(a.received, t0, t1))
                windows.append((received, t1 - t0, before, after, holds1 - holds0))
                if holds1 == holds0 and after["filter_restarts"] == before["filter_restarts"]:
                    break
        return windows

    windows = asyncio.run(scenario())
    for received, seconds, before, after, holds in windows:
        redraws = after["redraws"] - before["redraws"]
        skipped = after["skipped_invisible"] - before["skipped_invisible"]
        restarts = after["filter_restarts"] - before["filter_restarts"]
        print(
            f"\narm at rest: {received / seconds:.1f} arm-mesh updates/s received, "
            f"{redraws / seconds:.1f} redraws/s, {skipped / seconds:.1f} skipped/s "
            f"(rate {viewer.rate_hz:g} Hz, tip error {live.tip_error_m() * 1e3:.1f} mm); "
            f"{holds} stale holds, {restarts} filter restarts in the window"
        )
    received, seconds, before, after, holds = windows[-1]
    assert holds == 0 and after["filter_restarts"] == before["filter_restarts"], (
        f"the arm never rested for 3 s in {REST_WINDOWS} windows"
    )
    redraws = after["redraws"] - before["redraws"]
    skipped = after["skipped_invisible"] - before["skipped_invisible"]
    fresh = redraws + skipped
    assert fresh >= 0.3 * viewer.rate_hz * seconds  # telemetry was there to draw
    assert redraws <= fresh / 3
    assert received <= redraws + 1
    assert skipped >= 2 * redraws
