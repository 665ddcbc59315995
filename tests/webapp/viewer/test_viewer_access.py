"""The 3D view under the access rules, through viser's websocket protocol with fake browsers:
each browser is a lease client; a drag or a button while another client holds the lease is
refused (the gizmo snaps back, the browser is told who holds it); the panel names the
holder; with an operator token a browser commands only after typing it; the e-stop needs
neither; the share URL stays off."""

from __future__ import annotations

import asyncio
import dataclasses
import re
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import viser._messages as vm
from viewer_live_system import LiveSystem, click_reset_until_rearmed, client_wait_s, port, target
from viser_ws_client import BrowserClient, Msg, is_gui_value, is_position

from webapp.core.recording import read_recording, recording_files

pytestmark = pytest.mark.timeout(60)
REPO = Path(__file__).resolve().parents[3]
TOKEN = "viewer-test-token"


@pytest.fixture(scope="module")
def system(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveSystem]:
    live = LiveSystem(Path(tmp_path_factory.mktemp("viewer-access")))
    try:
        live.start()
        yield live
    finally:
        live.stop()


@pytest.fixture(scope="module")
def home(system: LiveSystem) -> np.ndarray:
    """The target the system starts from: 2 cm above the hanging arm."""
    return system.home


@pytest.fixture
def live(system: LiveSystem, home: np.ndarray) -> Iterator[LiveSystem]:
    """The system with the lease free before and after (as if it had lapsed), the target back
    at `home` (each test drags 1 cm from the target: without this the offsets add up and a
    later drag leaves the workspace)."""
    free_lease(system)
    system.run(system.runtime.set_target(home))
    system.wait(lambda: np.allclose(target(system), home, atol=1e-6), "the home target", 10.0)
    yield system
    free_lease(system)


def free_lease(live: LiveSystem) -> None:
    held = live.runtime.lease.holder()
    if held is not None:
        live.runtime.lease.release(held.client)


def markdown(m: Msg) -> str:
    """The markdown text a GUI message carries (creation or update), else ''."""
    props = m.get("props") if isinstance(m.get("props"), dict) else {}
    updates = m.get("updates") if isinstance(m.get("updates"), dict) else {}
    text = props.get("_markdown") or updates.get("_markdown") or ""
    return text if isinstance(text, str) else ""


async def my_client_id(browser: BrowserClient) -> str:
    """The lease id this browser's own panel says it has."""
    msg = await browser.wait_for(lambda m: "You are `viewer-" in markdown(m))
    found = re.search(r"`(viewer-\d+)`", markdown(msg))
    assert found is not None
    return found.group(1)


def notification(title: str):
    def pred(m: Msg) -> bool:
        return m["type"] == "NotificationShowMessage" and m["props"]["title"] == title

    return pred


def gizmo_diagnosis(live: LiveSystem) -> str:
    """What the viewer's gizmo waits on, for a failure message: drags, the target request's
    settling, how old the newest telemetry is, and the update thread's ticks."""
    viewer, snapshot = live.viewer, live.runtime.snapshot
    if viewer is None or snapshot is None:
        return f"viewer {viewer}, snapshot {snapshot}"
    state = snapshot.state
    stats = viewer.stats()
    return (
        f"gizmo dragging {viewer.gizmo.dragging}, target settled "
        f"{viewer.commands.settled('target', state.t_ns)}, telemetry "
        f"{(time.time_ns() - state.t_ns) / 1e6:.0f} ms old, gizmo at "
        f"{viewer.gizmo.handle.position} against target {state.target_position_m}; "
        f"viewer ticks {stats['ticks']} (idle {stats['idle_ticks']}), errors {stats['errors']}"
    )


def test_a_second_browser_is_refused_while_the_first_holds_the_lease(live: LiveSystem) -> None:
    """A's drag takes the lease; B's drag is refused naming A, B's gizmo snaps back, the
    target stays A's; the panel names A; A's leaving frees the lease.

    B waits for the refusal and the snap-back 3 s plus three times what A's drag took to
    become the target (the same viser loop and runtime, measured just before)."""

    async def scenario() -> None:
        async with BrowserClient(port(live)) as a:
            async with BrowserClient(port(live)) as b:
                a_id, b_id = await my_client_id(a), await my_client_id(b)
                assert a_id != b_id
                name = await a.node_name("TransformControlsMessage")
                goal = target(live) + np.array([0.0, 0.01, 0.0])
                t_a = time.monotonic()
                await a.drag(name, [tuple(goal)])  # type: ignore[list-item]
                live.wait(lambda: np.allclose(target(live), goal, atol=1e-6), "A's target", 10.0)
                timeout_s = client_wait_s(time.monotonic() - t_a)
                held = live.runtime.lease.holder()
                assert held is not None and held.client == a_id and not held.implicit
                t_b = time.monotonic()
                await b.drag(name, [tuple(goal + np.array([0.0, -0.02, 0.0]))])  # type: ignore[list-item]
                note = await b.wait_for(notification("Target refused"), timeout_s, after_s=t_b)
                assert f"control lease held by client '{a_id}'" in note["props"]["body"]
                try:
                    back = await b.wait_for(is_position(name, goal, 2e-3), timeout_s, after_s=t_b)
                except AssertionError as exc:
                    raise AssertionError(f"no snap-back: {exc}; {gizmo_diagnosis(live)}") from None
                t_back = next(t for t, m in b.received if m is back)
                print(f"\nB refused and snapped back {(t_back - t_b) * 1e3:.0f} ms after its drag")
                assert np.allclose(target(live), goal, atol=1e-6)
                status = await b.wait_for(lambda m: f"control: client '{a_id}'" in markdown(m))
                assert "lease" in markdown(status)
                assert not [
                    m for t, m in a.received if t >= t_b and notification("Target refused")(m)
                ]
            live.wait(lambda: live.runtime.lease.holder() is not None, "A still holds it", 1.0)
        live.wait(lambda: live.runtime.lease.holder() is None, "A's lease to go with A", 3.0)

    asyncio.run(scenario())


def test_a_rest_holder_blocks_the_buttons_but_not_the_estop(live: LiveSystem) -> None:
    """While a script holds the lease, task buttons, the checkbox and Reset are refused with
    the holder's name (the checkbox goes back); the e-stop still latches at once."""
    runner = live.runner
    control = live.runtime.control
    assert runner is not None and control is not None
    known = {t.id for t in runner.list()}
    live.runtime.lease.acquire("script", "pick script")

    async def scenario() -> None:
        async with BrowserClient(port(live)) as a:
            t0 = time.monotonic()
            await a.click("Helix")
            note = await a.wait_for(notification("Task refused"), 3.0, after_s=t0)
            assert "client 'script' (pick script)" in note["props"]["body"]
            uuid = await a.gui_uuid("Prismatic joint")
            t1 = time.monotonic()
            await a.send(vm.GuiUpdateMessage(uuid, {"value": False}))
            await a.wait_for(notification("Prismatic joint refused"), 3.0, after_s=t1)
            await a.wait_for(is_gui_value(uuid, True), 3.0, after_s=t1)
            assert control.controller.prismatic_enabled
            await a.click("E-STOP")
            live.wait(lambda: control.estop, "the e-stop to latch", 2.0)
            t2 = time.monotonic()
            await a.click("Reset")
            await a.wait_for(notification("Reset refused"), 3.0, after_s=t2)
            assert control.estop
            live.runtime.lease.release("script")
            await click_reset_until_rearmed(a, live)

    asyncio.run(scenario())
    assert not [t for t in runner.list() if t.id not in known]  # no button queued a task


def test_with_a_token_a_browser_commands_only_after_typing_it(live: LiveSystem) -> None:
    """With an operator token, a browser's drag is refused until its token field holds the
    token; a wrong token is reported; the right one lets the drag through."""
    original = live.runtime.settings
    live.on_loop(
        lambda: setattr(live.runtime, "settings", dataclasses.replace(original, token=TOKEN))
    )
    try:

        async def scenario() -> None:
            async with BrowserClient(port(live)) as a:
                name = await a.node_name("TransformControlsMessage")
                field = await a.gui_uuid("Operator token")
                before = target(live)
                goal = before + np.array([0.0, 0.01, 0.0])
                t0 = time.monotonic()
                await a.drag(name, [tuple(goal)])  # type: ignore[list-item]
                note = await a.wait_for(notification("Target refused"), 3.0, after_s=t0)
                assert "operator token" in note["props"]["body"]
                assert np.allclose(target(live), before, atol=1e-6)
                assert live.runtime.lease.holder() is None
                t1 = time.monotonic()
                await a.send(vm.GuiUpdateMessage(field, {"value": "wrong"}))
                note = await a.wait_for(notification("Operator token"), 3.0, after_s=t1)
                assert note["props"]["body"] == "wrong operator token"
                t2 = time.monotonic()
                await a.send(vm.GuiUpdateMessage(field, {"value": TOKEN}))
                note = await a.wait_for(notification("Operator token"), 3.0, after_s=t2)
                assert note["props"]["body"].startswith("accepted")
                await a.drag(name, [tuple(goal)])  # type: ignore[list-item]
                # The drag's reachability check runs on the planner thread, which may still be
                # busy with the start-up workspace on a loaded machine (seen: > 3 s in CI).
                live.wait(lambda: np.allclose(target(live), goal, atol=1e-6), "the target", 10.0)

        asyncio.run(scenario())
    finally:
        live.on_loop(lambda: setattr(live.runtime, "settings", original))


def test_share_url_stays_off(live: LiveSystem) -> None:
    """The share button is hidden, a browser's share request opens no tunnel, and nothing in
    the package asks viser for a share URL."""
    assert live.viewer is not None and live.viewer.server is not None
    server = live.viewer.server

    async def scenario() -> None:
        async with BrowserClient(port(live)) as a:
            theme = await a.wait_for(lambda m: m["type"] == "ThemeConfigurationMessage")
            assert theme["show_share_button"] is False
            t0 = time.monotonic()
            await a.send(vm.ShareUrlRequest())
            await asyncio.sleep(1.0)
            assert not [m for t, m in a.received if t >= t0 and m["type"] == "ShareUrlUpdated"]

    asyncio.run(scenario())
    assert server._share_tunnel is None
    handlers = server._websock_server._incoming_handlers
    assert vm.ShareUrlRequest not in handlers and vm.ShareUrlDisconnect not in handlers
    callers = [
        path
        for path in (REPO / "webapp").rglob("*.py")
        if "request_share_url" in path.read_text() or "get_share_url" in path.read_text()
    ]
    assert callers == []


def test_a_browsers_commands_are_recorded_under_its_own_client(
    live: LiveSystem, tmp_path: Path
) -> None:
    """The recorder attributes a drag, a prismatic toggle, an e-stop and a reset to the
    browser's `viewer-<n>` (the id its panel shows), not to a shared "viewer"."""
    control = live.runtime.control
    assert control is not None
    recorder = live.runtime.recorder
    recorder.start(tmp_path / "rec")
    try:

        async def scenario() -> str:
            async with BrowserClient(port(live)) as a:
                a_id = await my_client_id(a)
                name = await a.node_name("TransformControlsMessage")
                goal = target(live) + np.array([0.0, 0.01, 0.0])
                await a.drag(name, [tuple(goal)])  # type: ignore[list-item]
                # Reachability is checked on the planner thread (busy with the start-up
                # workspace for a few seconds on a loaded machine).
                live.wait(lambda: np.allclose(target(live), goal, atol=1e-6), "the target", 10.0)
                box = await a.gui_uuid("Prismatic joint")
                for enabled in (False, True):  # and back, for the module's other tests
                    await a.send(vm.GuiUpdateMessage(box, {"value": enabled}))
                    live.wait(
                        lambda e=enabled: control.controller.prismatic_enabled is e,
                        f"prismatic {enabled}",
                        3.0,
                    )
                await a.click("E-STOP")
                live.wait(lambda: control.estop, "the e-stop to latch", 3.0)
                await click_reset_until_rearmed(a, live)  # it holds the lease since its drag
                return a_id

        a_id = asyncio.run(scenario())
    finally:
        recorder.close()
    (path,) = recording_files(tmp_path / "rec")
    clients = {
        (m.data["msg"]["command"], m.data["msg"]["client"])
        for m in read_recording(path, {"commands"})
    }
    assert re.fullmatch(r"viewer-\d+", a_id)
    assert ("set_target", a_id) in clients
    assert ("set_prismatic", a_id) in clients
    assert ("estop", a_id) in clients and ("reset", a_id) in clients
    assert all(client != "viewer" for _, client in clients), clients
