"""The viewer's smaller parts: workspace layer (with a stand-in `control.workspace`),
request bookkeeping, traces, status text."""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import io
import threading
import time
import types
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
import viser
from viewer_live_system import free_port

from control.description import load_description
from hw.messages import TelemetryState
from webapp.viewer.commands import Commands
from webapp.viewer.redraw import check_rate_hz
from webapp.viewer.status import status_markdown
from webapp.viewer.traces import TRACE_STEP_M, TraceView, active_trajectory, polyline_segments
from webapp.viewer.viewer import describe_error
from webapp.viewer.viser_race import RACE_ATTEMPTS, is_viser_event_race, through_viser_race
from webapp.viewer.workspace_view import BOTH, HIDDEN, WITH, WITHOUT, WorkspaceView

DESCRIPTION = load_description()


@pytest.fixture
def server() -> Iterator[viser.ViserServer]:
    with contextlib.redirect_stdout(io.StringIO()):
        srv = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    yield srv
    with contextlib.redirect_stdout(io.StringIO()):
        srv.stop()


def fake_workspace(calls: list[tuple[Any, ...]], fail: bool = False) -> types.SimpleNamespace:
    def tip_samples(robot: Any, n: int, prismatic: bool, seed: int) -> np.ndarray:
        calls.append((n, prismatic, seed))
        if fail:
            raise RuntimeError("sampling broke")
        return np.random.default_rng(seed).normal(size=(n, 3)) * 0.05

    def surface_mesh(points: np.ndarray, voxel_m: float) -> trimesh.Trimesh:
        return trimesh.creation.icosphere(subdivisions=1, radius=float(np.ptp(points)) / 4)

    return types.SimpleNamespace(tip_samples=tip_samples, surface_mesh=surface_mesh)


def test_workspace_without_the_module_is_disabled_with_a_note(server: viser.ViserServer) -> None:
    """No `control.workspace`: not available, a note says why, start() does nothing."""
    view = WorkspaceView(server, DESCRIPTION, samples=100, loader=lambda: None)
    view.start()
    assert not view.available
    assert "not importable" in view.note
    assert view.meshes == {}


def test_workspace_surfaces_are_computed_once_and_toggled(server: viser.ViserServer) -> None:
    """Both surfaces are computed in the background; the choice sets their visibility."""
    calls: list[tuple[Any, ...]] = []
    module = fake_workspace(calls)
    view = WorkspaceView(server, DESCRIPTION, samples=321, seed=7, loader=lambda: module)
    view.start()
    assert view.ready.wait(10.0)
    assert sorted(calls) == [(321, False, 7), (321, True, 7)]
    assert set(view.meshes) == {True, False}
    expected = {HIDDEN: (False, False), WITH: (True, False), WITHOUT: (False, True)}
    expected[BOTH] = (True, True)
    for choice, (with_visible, without_visible) in expected.items():
        view.show(choice)
        assert (view.meshes[True].visible, view.meshes[False].visible) == (
            with_visible,
            without_visible,
        )
    view.show("nonsense")
    assert view.choice == BOTH
    assert "cm³" in view.note


def test_a_failing_workspace_module_only_leaves_a_note(server: viser.ViserServer) -> None:
    """An exception while computing the surfaces is reported in the note, nothing drawn."""
    module = fake_workspace([], fail=True)
    view = WorkspaceView(server, DESCRIPTION, samples=10, loader=lambda: module)
    view.start()
    assert view._thread is not None
    view._thread.join(10.0)
    assert "failed" in view.note and "sampling broke" in view.note
    assert view.meshes == {}


class LoopRuntime:
    """The part of `Runtime` that `Commands` uses, on a real loop in a thread."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.errors: list[str] = []
        self.targets: list[np.ndarray] = []

    def call(self, fn: Callable[..., Any], *args: Any) -> None:
        def guarded() -> None:
            try:
                fn(*args)
            except Exception as exc:
                self.errors.append(str(exc))

        self.loop.call_soon_threadsafe(guarded)

    async def set_target(self, p: np.ndarray) -> None:
        await asyncio.sleep(0.01)
        if p[0] > 1.0:
            raise ValueError("too far")
        self.targets.append(p)

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(2.0)
        self.loop.close()


def test_commands_run_on_the_loop_and_know_when_they_took_effect() -> None:
    """A call runs on the loop thread; `settled` is False until telemetry newer than its
    application; a failing call still settles; a closed loop refuses requests."""
    runtime = LoopRuntime()
    commands = Commands(runtime)  # type: ignore[arg-type]
    ran_on: list[threading.Thread] = []
    gate = threading.Event()

    def slow() -> None:
        ran_on.append(threading.current_thread())
        gate.wait(2.0)

    try:
        before = time.time_ns()
        assert commands.call("prismatic", slow)
        time.sleep(0.05)
        assert commands.in_flight("prismatic") == 1
        assert not commands.settled("prismatic", time.time_ns())
        gate.set()
        deadline = time.monotonic() + 2.0
        while commands.in_flight("prismatic") and time.monotonic() < deadline:
            time.sleep(0.005)
        assert ran_on == [runtime.thread]
        assert not commands.settled("prismatic", before)  # telemetry from before the call
        assert commands.settled("prismatic", time.time_ns())

        def broken() -> None:
            raise RuntimeError("nope")

        commands.call("estop", broken)
        answers: list[BaseException | None] = []
        commands.set_target(np.array([0.0, 0.0, -0.3]), lambda f: answers.append(f.exception()))
        commands.set_target(np.array([2.0, 0.0, -0.3]), lambda f: answers.append(f.exception()))
        deadline = time.monotonic() + 2.0
        while len(answers) < 2 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert answers[0] is None and isinstance(answers[1], ValueError)
        assert commands.in_flight("target") == 0 and commands.in_flight("estop") == 0
        assert runtime.errors == ["nope"]
    finally:
        runtime.close()
    assert not commands.call("reset", lambda: None)
    assert not commands.set_target(np.zeros(3), lambda f: None)


def test_polylines_and_the_active_trajectory() -> None:
    """Consecutive points become segments; a public trajectory accessor wins over the
    private pair."""
    segments = polyline_segments(np.arange(12.0).reshape(4, 3))
    assert segments.shape == (3, 2, 3)
    np.testing.assert_array_equal(segments[1], [[3, 4, 5], [6, 7, 8]])
    assert polyline_segments(np.zeros((1, 3))).shape == (1, 2, 3)
    traj = object()
    private = types.SimpleNamespace(control=types.SimpleNamespace(_trajectory=(traj, 0)))
    assert active_trajectory(private, object()) is traj
    assert active_trajectory(private, types.SimpleNamespace(trajectory=None)) is None
    idle = types.SimpleNamespace(control=types.SimpleNamespace(_trajectory=None))
    assert active_trajectory(idle, object()) is None


def test_trace_keeps_only_the_last_seconds(server: viser.ViserServer) -> None:
    """Tips older than the trace length are dropped."""
    view = TraceView(server, trace_s=1.0)
    for i in range(30):
        view.add_tip(state(tip=[0.0, 0.0, -0.3 - i * 5e-3]), now_s=i * 0.125)
    view.update(None, now_s=29 * 0.125)
    # Tips at 2.625 … 3.625 s remain (9), joined by 8 segments.
    assert view.trace.visible and len(view.trace.points) == 8
    assert not view.reference.visible


def test_trace_ignores_a_resting_tip_and_is_sent_only_when_it_changed(
    server: viser.ViserServer,
) -> None:
    """A tip within `TRACE_STEP_M` of the last one kept adds nothing (mocap noise at rest);
    the trace's points are set only when a tip was kept or expired; with fewer than two
    tips, or after `reset`, the trace is hidden."""
    view = TraceView(server, trace_s=1.0)
    rng = np.random.default_rng(0)
    for i in range(10):  # 2 cm straight down, 4 mm apart
        view.add_tip(state(tip=[0.0, 0.0, -0.3 - i * 4e-3]), now_s=i * 0.02)
    view.update(None, now_s=0.2)
    drawn = view.trace.points.copy()
    assert len(drawn) == 9
    rest = np.array([0.0, 0.0, -0.3 - 9 * 4e-3])
    for i in range(20):  # resting, with 0.3 mm of noise
        view.add_tip(state(tip=list(rest + rng.normal(0.0, 3e-4, 3))), now_s=0.2 + i * 0.02)
    assert len(view._tips) == 10
    view.trace.points = np.zeros((1, 2, 3), dtype=np.float32)  # as if another writer
    view.update(None, now_s=0.6)
    assert len(view.trace.points) == 1  # unchanged trace: not sent again
    view.update(None, now_s=1.05)  # the first tips expired
    assert 1 < len(view.trace.points) < 9 and view.trace.visible
    view.update(None, now_s=2.0)  # all of them
    assert not view.trace.visible
    view.add_tip(state(tip=[0.0, 0.0, -0.3]), now_s=2.0)
    view.add_tip(state(tip=[0.0, 0.0, -0.31]), now_s=2.01)
    view.update(None, now_s=2.02)
    assert view.trace.visible and TRACE_STEP_M < 0.01
    view.reset()
    view.update(None, now_s=2.03)
    assert not view.trace.visible


def state(**fields: Any) -> TelemetryState:
    defaults: dict[str, Any] = {
        "t_ns": 1,
        "q": [0.03, 0.0, 0.0, 0.0, 0.0],
        "q_dot": [0.0] * 5,
        "tip_position_m": [0.0, 0.0, -0.3],
        "target_position_m": [0.0, 0.0, -0.3],
        "tip_error_m": 0.0123,
        "pressure_pa": [0.0] * 8,
        "mode": "safe",
        "faults": ["mocap stale (700 ms)"],
        "mocap_age_s": 0.7,
    }
    if "tip" in fields:
        fields["tip_position_m"] = fields.pop("tip")
    return TelemetryState(**{**defaults, **fields})


def test_status_names_mode_faults_link_and_task() -> None:
    """The status text shows the mode, each fault, the link and the running task."""
    task = types.SimpleNamespace(
        id="abcdef123456",
        kind="trajectory",
        spec={"shape": "helix"},
        progress="tracking the helix",
        finished_ns=None,
        status="running",
        error=None,
    )
    runtime = types.SimpleNamespace(
        link=types.SimpleNamespace(valves_alive=True, mocap_alive=False),
        tasks=types.SimpleNamespace(_current=(task, None), tasks={task.id: task}),
    )
    text = status_markdown(runtime, state(), "target refused")
    for part in (
        "SAFE",
        "mocap stale (700 ms)",
        "valves up",
        "mocap **down**",
        "700 ms",
        "helix",
        "tracking the helix",
        "1.23 cm",
        "target refused",
    ):
        assert part in text


def test_an_update_error_is_described_by_its_type_message_and_place() -> None:
    """The viewer keeps its newest update error as one line (`Viewer.stats()["last_error"]`):
    type, message and the viewer's file, line and function where it was raised."""
    try:
        check_rate_hz(-1.0)
    except ValueError as exc:
        line = describe_error(exc)
    assert line.startswith("ValueError: viewer rate must be in [")
    assert line.endswith("in check_rate_hz") and " at redraw.py:" in line
    assert describe_error(KeyError("k")) == "KeyError: 'k'"  # never raised: no place


class Racing:
    """An asyncio.Event stand-in whose `set` raises `exc`, as viser's does in its race."""

    def __init__(self, exc: Exception) -> None:
        self.exc = exc

    def set(self) -> None:
        raise self.exc


def race() -> RuntimeError:  # a fresh one each time: a raised one keeps its traceback
    return RuntimeError("deque mutated during iteration")


@pytest.fixture
def viser_buffer(tmp_path: Path) -> types.ModuleType:
    """A module named as viser's message buffer, whose `push(event)` sets the event."""
    (tmp_path / "_async_message_buffer.py").write_text("def push(event):\n    event.set()\n")
    spec = importlib.util.spec_from_file_location(
        "vendor_buffer", tmp_path / "_async_message_buffer.py"
    )
    assert spec is not None and spec.loader is not None
    buffer = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(buffer)
    return buffer


def test_only_viser_s_own_event_race_is_told_apart_from_an_error(
    viser_buffer: types.ModuleType,
) -> None:
    """A RuntimeError raised in an Event's `set` called from viser's message buffer is
    viser's race (not counted as a viewer error); the same error from anywhere else, or
    another error there, is an error. The buffer's frame comes from a module of that name."""

    def raised(fn: Callable[[], None]) -> Exception:
        try:
            fn()
        except Exception as exc:
            return exc
        raise AssertionError("nothing raised")

    assert is_viser_event_race(raised(lambda: viser_buffer.push(Racing(race()))))
    assert not is_viser_event_race(raised(lambda: viser_buffer.push(Racing(ValueError("x")))))
    assert not is_viser_event_race(raised(lambda: Racing(race()).set()))


def test_a_write_cut_short_by_viser_s_race_is_written_again(
    viser_buffer: types.ModuleType,
) -> None:
    """`through_viser_race` writes again after viser's race and returns the write's result;
    any other error is raised at once, and a race that keeps coming after the last attempt."""
    calls: list[int] = []

    def write(races: int, error: Exception | None = None) -> str:
        calls.append(1)
        if error is not None:
            raise error
        if len(calls) <= races:
            viser_buffer.push(Racing(race()))
        return "handle"

    assert through_viser_race(lambda: write(races=1)) == "handle" and len(calls) == 2
    calls.clear()
    with pytest.raises(RuntimeError, match="mutated"):
        through_viser_race(lambda: write(races=99))
    assert len(calls) == RACE_ATTEMPTS
    calls.clear()
    with pytest.raises(RuntimeError, match="not a race"):
        through_viser_race(lambda: write(races=0, error=RuntimeError("not a race")))
    assert len(calls) == 1


def test_workspace_surfaces_are_added_through_viser_s_race(
    server: viser.ViserServer, viser_buffer: types.ModuleType, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The workspace thread writes to viser off its loop; when viser's race cuts the first
    add of each surface short (after the mesh was sent), the thread writes it again and
    finishes: both meshes, ready, the volumes in the note (it used to stop at "computing…")."""
    add = server.scene.add_mesh_simple
    raced: list[str] = []

    def add_racing_once(name: str, *args: Any, **kwargs: Any) -> viser.MeshHandle:
        handle = add(name, *args, **kwargs)
        if name not in raced:
            raced.append(name)
            viser_buffer.push(Racing(race()))
        return handle

    monkeypatch.setattr(server.scene, "add_mesh_simple", add_racing_once)
    view = WorkspaceView(server, DESCRIPTION, samples=50, loader=lambda: fake_workspace([]))
    view.start()
    assert view.ready.wait(10.0), view.note
    assert len(raced) == 2 and set(view.meshes) == {True, False}
    assert "cm³" in view.note

    # A toggle (from the panel's callback thread) whose first visibility write races.
    visible = viser.SceneNodeHandle.visible
    assert visible.fset is not None
    writes: list[bool] = []

    def set_racing_once(handle: viser.SceneNodeHandle, value: bool) -> None:
        visible.fset(handle, value)
        writes.append(value)
        if len(writes) == 1:
            viser_buffer.push(Racing(race()))

    monkeypatch.setattr(viser.SceneNodeHandle, "visible", property(visible.fget, set_racing_once))
    view.show(BOTH)
    assert writes == [True, True, True]  # the raced one again, then the other surface
    assert view.meshes[True].visible and view.meshes[False].visible


def test_a_surface_viser_refuses_leaves_a_note(
    server: viser.ViserServer, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Any other error while drawing the surfaces is said in the note, not "computing…"."""

    def refuse(*args: Any, **kwargs: Any) -> None:
        raise ValueError("bad vertices")

    monkeypatch.setattr(server.scene, "add_mesh_simple", refuse)
    view = WorkspaceView(server, DESCRIPTION, samples=50, loader=lambda: fake_workspace([]))
    view.start()
    assert view._thread is not None
    view._thread.join(10.0)
    assert view.note == "workspace surfaces could not be drawn: bad vertices"
    assert not view.ready.is_set()
