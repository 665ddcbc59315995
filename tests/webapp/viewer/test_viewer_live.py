"""The viewer against a live system (real Runtime, real `sopra bridge sim` over Zenoh), driven
through viser's real websocket protocol by fake browsers.

Figures measured here are printed (`pytest -s` shows them).
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import viser._messages as vm
from viewer_live_system import (
    LiveSystem,
    arm_vertex_updates,
    circle_target,
    click_reset_until_rearmed,
    client_wait_s,
    port,
    port_is_free,
    target,
)
from viser.infra._async_message_buffer import AsyncMessageBuffer
from viser_ws_client import BrowserClient, Msg, is_gui_value, is_position

from webapp.core.runtime import UnreachableTargetError
from webapp.core.task_runner import FINAL
from webapp.viewer.arm_view import RIGID_NAME
from webapp.viewer.pick_plan import SIDE_STEP_M
from webapp.viewer.stage import LOOK_AT_M
from webapp.viewer.viewer import Viewer

pytestmark = pytest.mark.timeout(60)
Stats = dict[str, Any]


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveSystem]:
    system = LiveSystem(Path(tmp_path_factory.mktemp("viewer")))
    try:
        system.start()
        yield system
    finally:
        system.stop()


def tip(live: LiveSystem) -> np.ndarray:
    snap = live.runtime.snapshot
    assert snap is not None
    return np.array(snap.state.tip_position_m)


def test_drag_moves_target_and_arm_follows_and_other_browser_sees_it(live: LiveSystem) -> None:
    """A drag through the websocket moves the runtime's target; the plant follows within
    5 mm; a second browser receives the gizmo's new position."""

    async def scenario() -> float:
        async with BrowserClient(port(live)) as a, BrowserClient(port(live)) as b:
            name = await a.node_name("TransformControlsMessage")
            start = target(live)
            goal = start + np.array([0.0, -0.02, 0.0])
            path = [tuple(start + (goal - start) * s) for s in np.linspace(0.2, 1.0, 6)]
            t_drag = time.monotonic()
            await a.drag(name, path)  # type: ignore[arg-type]
            await b.wait_for(is_position(name, goal), timeout_s=10.0, after_s=t_drag)
            live.wait(
                lambda: (
                    live.runtime.control is not None
                    and live.runtime.control.target_m is not None
                    and np.allclose(live.runtime.control.target_m, goal, atol=1e-9)
                ),
                "the runtime's target to be the dragged position",
                10.0,
            )
            live.wait(
                lambda: np.linalg.norm(tip(live) - goal) < 0.005,
                "the tip to reach the dragged target",
                10.0,
            )
            return time.monotonic() - t_drag

    seconds = asyncio.run(scenario())
    print(f"\ndrag → tip within 5 mm of the new target after {seconds:.2f} s")


@pytest.mark.timeout(300)  # its waits follow the measured refusal: they fail first
def test_refused_drag_snaps_back_and_tells_the_dragger(live: LiveSystem) -> None:
    """An unreachable drag target leaves the runtime's target alone, the gizmo returns to
    it and the dragging browser gets a notification.

    Refusing a far point takes the runtime a whole reachability search (every IK start
    fails): ~0.2 s here, seconds on a loaded CI machine. The drag is answered by one such
    search (its end has the same position as its one update); the browser waits for it, 3 s
    plus three times what the same refusal took the runtime just before. Those waits, not
    the module's 60 s cap, bound the test: on a slow machine the cap cut it short and its
    alarm, landing in a collector callback, crashed the pytest session."""
    far = np.array([0.3, 0.3, 0.1])
    t0 = time.monotonic()
    with pytest.raises(UnreachableTargetError):
        live.run(live.runtime.set_target(far), timeout_s=60.0)
    refusal_s = time.monotonic() - t0
    timeout_s = client_wait_s(refusal_s)

    async def scenario() -> float:
        async with BrowserClient(port(live)) as a:
            name = await a.node_name("TransformControlsMessage")
            before = target(live)
            t_drag = time.monotonic()
            await a.drag(name, [tuple(far)])  # type: ignore[list-item]
            t_end = time.monotonic()
            note = await a.wait_for(
                lambda m: m["type"] == "NotificationShowMessage",
                timeout_s=timeout_s,
                after_s=t_drag,
            )
            t_note = max(t for t, m in a.received if m is note)
            assert "unreachable" in note["props"]["body"]
            await a.wait_for(is_position(name, before, 2e-3), timeout_s=timeout_s, after_s=t_drag)
            assert np.linalg.norm(target(live) - before) < 2e-3
            return t_note - t_end

    latency_s = asyncio.run(scenario())
    print(
        f"\nfar target refused by the runtime in {refusal_s * 1e3:.0f} ms; "
        f"the dragger told {latency_s * 1e3:.0f} ms after the drag's end"
    )


def test_gizmo_follows_a_target_set_elsewhere(live: LiveSystem) -> None:
    """A target set on the runtime (as REST does) moves the gizmo in every browser."""

    async def scenario() -> None:
        async with BrowserClient(port(live)) as a:
            name = await a.node_name("TransformControlsMessage")
            goal = target(live) + np.array([0.0, 0.015, 0.0])
            t_set = time.monotonic()
            live.run(live.runtime.set_target(goal))
            await a.wait_for(is_position(name, goal), timeout_s=3.0, after_s=t_set)

    asyncio.run(scenario())


def test_a_moving_arm_is_redrawn_at_the_viewer_rate_and_camera_frames_the_arm(
    live: LiveSystem,
) -> None:
    """While the target circles (a new one every 50 ms, as a drag streams them), a browser
    receives arm-mesh vertex updates at ≥ 0.6× the viewer's rate and never more than one a
    second above it; each redraw is one vertex buffer per mesh (no mesh is sent anew). The
    initial camera looks at the arm from about 0.6 m.

    The lower bound is taken of what this machine let through in the same seconds: the
    bursts of redraws, and the websocket frames the browser received. Viser sends one window
    of messages (1/60 s) per frame and keeps only the newest update of a mesh in it, so
    redraws closer together than a window (a starved update thread catching up) reach the
    browser as one update. Frames carry the gizmo and panel updates too, so not every frame
    holds the arm; beside two CPU hogs once 6.2 frames/s held 2.9 arm updates/s while 8.1
    redraws/s came in bursts (redraw p99 203 ms). On an idle machine both exceed the rate."""
    viewer = live.viewer
    assert viewer is not None
    rate = viewer.rate_hz
    warm_s, window_s = 0.75, 2.0

    async def scenario() -> tuple[
        list[float], list[float], list[Msg], float, float, Stats, Stats, list[float], list[float]
    ]:
        async with BrowserClient(port(live)) as a:
            look = await a.wait_for(lambda m: m["type"] == "SetCameraLookAtMessage")
            position = await a.wait_for(lambda m: m["type"] == "SetCameraPositionMessage")
            assert np.allclose(look["look_at"], LOOK_AT_M)
            assert 0.5 < np.linalg.norm(np.subtract(position["position"], look["look_at"])) < 0.8
            await a.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
            t_live = time.monotonic()
            moving = asyncio.create_task(circle_target(live, warm_s + window_s + 0.25))
            await asyncio.sleep(warm_s)
            t0, before = time.monotonic(), viewer.stats()
            await asyncio.sleep(window_s)
            t1, after = time.monotonic(), viewer.stats()
            await moving
            segments = arm_vertex_updates(a.received, t0, t1)
            rigid = arm_vertex_updates(a.received, t0, t1, RIGID_NAME)
            new_meshes = [
                m
                for t, m in a.received
                if t >= t_live and m["type"] == "MeshMessage" and m["name"].startswith("/arm")
            ]
            frames = [t for t in a.frames if t0 <= t < t1]
            redrawn = [t for t in viewer.redraw_times() if t0 <= t < t1]
            return segments, rigid, new_meshes, t0, t1 - t0, before, after, frames, redrawn

    try:
        segments, rigid, new_meshes, t_window_s, seconds, before, after, frames, redrawn = (
            asyncio.run(scenario())
        )
    finally:
        live.wait(lambda: np.linalg.norm(tip(live) - live.home) < 0.005, "the tip home", 10.0)
    redraws = after["redraws"] - before["redraws"]
    skipped = after["skipped_invisible"] - before["skipped_invisible"]
    fresh_hz = (redraws + skipped) / seconds
    received_hz = len(segments) / seconds
    frames_hz = len(frames) / seconds
    window_s = AsyncMessageBuffer.window_duration_sec
    gaps = np.diff([-math.inf, *redrawn])
    bursts = int(np.count_nonzero(gaps > window_s))
    bursts_hz = bursts / seconds
    # Whole seconds from half a period before the first update: arrival jitter of less than
    # half a period moves no update across a boundary.
    start = segments[0] - 0.5 / rate if segments else t_window_s
    per_second = [sum(1 for t in segments if start + k <= t < start + k + 1) for k in (0, 1)]
    control = live.runtime.control
    assert control is not None
    print(
        f"\nmoving arm: {received_hz:.1f} arm-mesh updates/s received, viewer "
        f"{redraws / seconds:.1f} redraws/s, {skipped / seconds:.1f} skipped/s, "
        f"{fresh_hz:.1f} ticks/s with new telemetry, {bursts_hz:.1f} bursts/s of redraws, "
        f"{frames_hz:.1f} websocket frames/s "
        f"received (rate {rate:g} Hz); per second "
        f"{per_second}; redraw "
        f"{after['update_ms']['p50']:.2f} ms (p99 {after['update_ms']['p99']:.2f}), CPU "
        f"{after['update_cpu_ms']['p50']:.2f} ms (p99 {after['update_cpu_ms']['p99']:.2f}); "
        f"loop mode {control.mode}, {control.stats.stale_holds} stale holds so far; viser's "
        f"own event races so far {after['viser_races']}"
    )
    # The viewer redraws for the browser at each tick with a visible change,
    assert redraws / seconds >= 0.6 * min(rate, fresh_hz), (redraws / seconds, fresh_hz)
    # and the browser receives those redraws, as far as windows and frames let them through.
    assert received_hz >= 0.6 * min(rate, bursts_hz, frames_hz), (received_hz, bursts_hz, frames_hz)
    assert max(per_second) <= rate + 1
    assert received_hz <= rate + 1
    assert abs(len(rigid) - len(segments)) <= 1  # one vertex buffer per mesh and redraw
    assert not new_meshes
    assert after["errors"] == 0, after["last_error"]


def test_checkbox_toggles_the_prismatic_joint_for_everyone(live: LiveSystem) -> None:
    """The checkbox locks and frees the prismatic joint; other browsers see the box change."""

    async def scenario() -> None:
        async with BrowserClient(port(live)) as a, BrowserClient(port(live)) as b:
            uuid = await a.gui_uuid("Prismatic joint")
            for enabled in (False, True):
                t = time.monotonic()
                await a.send(vm.GuiUpdateMessage(uuid, {"value": enabled}))
                live.wait(
                    lambda enabled=enabled: (
                        live.runtime.control is not None
                        and live.runtime.control.controller.prismatic_enabled is enabled
                    ),
                    f"prismatic_enabled to become {enabled}",
                    3.0,
                )
                await b.wait_for(is_gui_value(uuid, enabled), timeout_s=3.0, after_s=t)
                live.wait(
                    lambda enabled=enabled: (
                        (s := live.runtime.snapshot) is not None
                        and s.state.prismatic_enabled is enabled
                    ),
                    "telemetry to show the mode",
                    3.0,
                )

    asyncio.run(scenario())


def cancel_all(live: LiveSystem) -> None:
    runner = live.runner
    assert runner is not None
    for task in runner.list():
        if task.status not in FINAL:
            live.on_loop(lambda task=task: runner.cancel(task.id))
    live.wait(lambda: all(t.status in FINAL for t in runner.list()), "tasks to stop", 5.0)


def test_trajectory_button_runs_the_shape_and_draws_its_reference(live: LiveSystem) -> None:
    """The helix button submits a helix task; while it runs, the browser is shown the
    reference path, and it goes when the task ends. (The viewer draws only for a browser
    connected, so the browser stays until the end.)"""
    runner = live.runner
    assert runner is not None and live.viewer is not None
    viewer = live.viewer
    known = {t.id for t in runner.list()}

    def reference_shown(visible: bool) -> Callable[[Msg], bool]:
        return lambda m: (
            m["type"] == "SetSceneNodeVisibilityMessage"
            and m["name"] == "/trace/reference"
            and m["visible"] is visible
        )

    async def scenario() -> None:
        async with BrowserClient(port(live)) as a:
            await a.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
            t_click = time.monotonic()
            await a.click("Helix")
            try:
                live.wait(lambda: any(t.id not in known for t in runner.list()), "a new task", 3.0)
                task = next(t for t in runner.list() if t.id not in known)
                assert task.kind == "trajectory" and task.spec == {"shape": "helix"}
                await a.wait_for(reference_shown(True), timeout_s=5.0, after_s=t_click)
                assert viewer.traces.reference.visible
                assert len(viewer.traces.reference.points) > 10
            finally:
                cancel_all(live)
            t_cancel = time.monotonic()
            await a.wait_for(reference_shown(False), timeout_s=3.0, after_s=t_cancel)
            assert not viewer.traces.reference.visible

    asyncio.run(scenario())


def test_pick_place_button_picks_the_object_where_mocap_sees_it(live: LiveSystem) -> None:
    """Pick-and-place picks the object at its mocap position and places it as
    `webapp.viewer.pick_plan` says: into a tape roll, or 8 cm aside on the table when no roll
    can take it (the object already stands in one, or no roll's waypoints are reachable:
    seen once in CI, after earlier tests of this module had moved things)."""
    runner = live.runner
    assert runner is not None
    known = {t.id for t in runner.list()}
    objects = {o.name: o for o in live.runtime.scene_objects()}

    async def scenario() -> None:
        async with BrowserClient(port(live)) as a:
            await a.click("Pick and place")
            live.wait(lambda: any(t.id not in known for t in runner.list()), "a new task", 5.0)

    try:
        asyncio.run(scenario())
        task = next(t for t in runner.list() if t.id not in known)
        assert task.kind == "pick_place"
        assert np.linalg.norm(np.subtract(task.spec["pick_m"], objects["object"].position_m)) < 3e-3
        rolls = [o for o in objects.values() if o.kind == "container"]
        place, pick = np.array(task.spec["place_m"]), np.array(task.spec["pick_m"])
        in_roll = [
            r.name for r in rolls if np.linalg.norm(place[:2] - np.array(r.position_m[:2])) < 3e-3
        ]
        aside_m = float(np.linalg.norm(place[:2] - pick[:2]))
        print(f"\nplace {np.round(place, 3).tolist()}: in {in_roll or 'no roll'}, {aside_m:.3f} m")
        assert in_roll or abs(aside_m - SIDE_STEP_M) < 1e-6, (place, pick, objects)
    finally:
        cancel_all(live)


def test_estop_button_latches_and_reset_rearms(live: LiveSystem) -> None:
    """E-STOP latches the safe state at once; Reset re-arms holding the current pose."""
    control = live.runtime.control
    assert control is not None

    async def scenario() -> float:
        async with BrowserClient(port(live)) as a:
            uuid = await a.gui_uuid("E-STOP")
            t0 = time.monotonic()
            await a.send(vm.GuiUpdateMessage(uuid, {"value": True}))
            live.wait(lambda: control.estop, "the e-stop to latch", 2.0)
            latency = time.monotonic() - t0
            live.wait(lambda: live.mode() == "estop", "telemetry mode estop", 2.0)
            await click_reset_until_rearmed(a, live)
            live.wait(lambda: live.mode() == "holding", "holding again", 2.0)
            return latency

    latency = asyncio.run(scenario())
    print(f"\ne-stop click → latched in {latency * 1e3:.1f} ms")


def test_port_is_free_after_stop_and_busy_port_moves_on(live: LiveSystem) -> None:
    """A viewer asked for a busy port takes another (reported by `port`); after `stop()`
    its port is free again."""
    busy = port(live)
    second = Viewer(live.runtime, host="127.0.0.1", port=busy)
    second.start()
    try:
        taken = second.port
        assert taken != busy
        assert not port_is_free(taken)
    finally:
        second.stop()
    assert port_is_free(taken)
    second.stop()  # idempotent
