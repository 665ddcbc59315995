"""`sopra replay` (webapp/replay.py): a helix recorded by a real `sopra serve` (its simulated
plant, the trajectory posted over REST) replays; at each time the slider is put to, the
arm's tip in the replayed scene (read off the messages viser sends a browser, as the viewer
tests do) is where the recording had it."""

from __future__ import annotations

import asyncio
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import viser._messages as vm
from sopra_test_support import ServeProcess, free_port, resting_state

from control.description import load_description
from control.model import Robot
from webapp.core.recording import Recorder, recording_files
from webapp.replay import Replay, load_timeline

sys.path.insert(0, str(Path(__file__).parent / "viewer"))
from viser_ws_client import BrowserClient

GRIPPER = "/arm/gripper"


@pytest.fixture(scope="module")
def helix_recording(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """The recordings of a `sopra serve` run that tracked the paper's helix."""
    tmp = tmp_path_factory.mktemp("helix")
    served = ServeProcess(tmp / "data", "replaytest", tmp / "serve.log")
    try:
        served.wait_live()
        client = httpx.Client(base_url=served.api, timeout=10)
        task = client.post("/api/tasks", json={"kind": "trajectory", "shape": "helix"})
        assert task.status_code == 202, task.text
        deadline = time.monotonic() + 300
        while client.get(f"/api/tasks/{task.json()['id']}").json()["status"] in (
            "queued",
            "running",
        ):
            assert time.monotonic() < deadline, "the helix did not finish"
            time.sleep(0.5)
    finally:
        served.stop()
    return recording_files(tmp / "data" / "recordings")


def positions_of(received: list[tuple[float, dict]], name: str) -> list[np.ndarray]:
    """Every position viser sent a browser for scene node `name`, in order."""
    return [
        np.array(m["position"])
        for _t, m in received
        if m["type"] == "SetPositionMessage" and m["name"] == name
    ]


@pytest.mark.system
@pytest.mark.timeout(600)
def test_a_recorded_helix_replays_where_it_was(helix_recording: list[Path]) -> None:
    timeline = load_timeline(helix_recording)
    assert timeline.duration_s > 20.0  # the helix is 20 s, plus the move to its start
    description = load_description()
    robot = Robot(description)
    # How far the drawn tip (the model's forward kinematics of the estimated q) may be from
    # the recorded tip (measured by mocap), as this recording itself shows it while the arm
    # was controlled (before the first estimate, q is all zeros).
    gap = max(
        np.linalg.norm(robot.tip_pose(np.array(s.q))[:3, 3] - np.array(s.tip_position_m))
        for s in timeline.states
        if s.mode in ("holding", "running")
    )
    assert gap < 0.01
    # From the first controlled state on (before it the estimate is q = 0).
    live_s = next(
        float(t)
        for t, s in zip(timeline.t_s, timeline.states, strict=True)
        if s.mode in ("holding", "running")
    )
    replay = Replay(timeline, description, port=free_port())
    replay.start()
    try:

        async def scenario() -> list[tuple[float, np.ndarray, int]]:
            out = []
            async with BrowserClient(replay.port) as browser:
                await browser.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
                slider = await browser.gui_uuid("Time [s]")
                for t_s in np.linspace(live_s + 1.0, timeline.duration_s - 1.0, 8):
                    await browser.send(vm.GuiUpdateMessage(slider, {"value": float(t_s)}))
                    deadline = time.monotonic() + 10
                    while replay.shown_index != timeline.index_at(float(t_s)):
                        assert time.monotonic() < deadline, f"t = {t_s:.2f} s never shown"
                        await asyncio.sleep(0.05)
                    # viser sends a property only when it changed: the newest position sent
                    # (after the send window of the redraw) is what the browser shows.
                    await asyncio.sleep(0.3)
                    drawn = positions_of(browser.received, GRIPPER)[-1]
                    out.append((float(t_s), drawn, replay.shown_index))
            return out

        shown = asyncio.run(scenario())
    finally:
        replay.stop()
    errors = []
    for t_s, drawn, index in shown:
        assert index == timeline.index_at(t_s)
        state = timeline.states[index]
        np.testing.assert_allclose(drawn, robot.tip_pose(np.array(state.q))[:3, 3], atol=1e-6)
        errors.append(float(np.linalg.norm(drawn - np.array(state.tip_position_m))))
    print(
        f"\nreplayed tip vs recorded tip at {len(shown)} times: max {max(errors) * 1e3:.2f} mm "
        f"(the recording's own model-vs-mocap gap {gap * 1e3:.2f} mm)"
    )
    assert max(errors) <= gap + 1e-6
    # The tip moved along the helix: the shown positions are not all one point.
    spread = np.ptp(np.array([d for _, d, _ in shown]), axis=0).max()
    assert spread > 0.02


@pytest.mark.system
@pytest.mark.timeout(600)
def test_play_pause_and_speed(helix_recording: list[Path]) -> None:
    """Play at 2× advances the shown time at twice the wall clock (as measured beside it, on
    whatever machine this runs), 0.25× at a quarter; Play again pauses it where it is."""
    timeline = load_timeline(helix_recording)
    replay = Replay(timeline, load_description(), port=free_port())
    replay.start()
    try:

        async def scenario() -> dict[str, float]:
            rates = {}
            async with BrowserClient(replay.port) as browser:
                await browser.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
                speed = await browser.gui_uuid("Speed")
                for value in ("2", "0.25"):
                    await browser.send(vm.GuiUpdateMessage(speed, {"value": value}))
                    await asyncio.sleep(0.2)
                    t0, w0 = replay.shown_s, time.monotonic()
                    await browser.click("Play / pause")
                    deadline = time.monotonic() + 10
                    while not replay.playing:
                        assert time.monotonic() < deadline, "Play did not start"
                        await asyncio.sleep(0.02)
                    await asyncio.sleep(2.0)
                    await browser.click("Play / pause")
                    while replay.playing:
                        assert time.monotonic() < deadline, "Play / pause did not pause"
                        await asyncio.sleep(0.02)
                    rates[value] = (replay.shown_s - t0) / (time.monotonic() - w0)
                    paused = replay.shown_s
                    await asyncio.sleep(0.5)
                    assert replay.shown_s == paused  # paused: it stays
            return rates

        rates = asyncio.run(scenario())
    finally:
        replay.stop()
    print(f"\nplayback rate at 2×: {rates['2']:.2f}, at 0.25×: {rates['0.25']:.3f}")
    assert 1.5 < rates["2"] < 2.1
    assert 0.15 < rates["0.25"] < 0.26


def test_a_file_deleted_after_it_was_listed_is_skipped_and_named(tmp_path: Path) -> None:
    """A server's retention may delete the oldest recording between `sopra replay DIR`'s
    listing and its read: the timeline comes from the files left, and names the one gone."""
    rec = Recorder()
    rec.start(tmp_path)
    for k in range(3):
        rec.record("telemetry/state", resting_state(k * 10**7))
    rec.close()
    (kept,) = recording_files(tmp_path)
    gone = tmp_path / "sopra-20000101T000000.000Z.mcap"  # listed first, deleted since
    timeline = load_timeline([gone, kept])
    assert timeline.skipped == [str(gone)] and timeline.files == [str(kept)]
    assert [s.t_ns for s in timeline.states] == [0, 10**7, 2 * 10**7]
    with pytest.raises(ValueError, match=r"\(1 deleted before they were read\)"):
        load_timeline([gone])
