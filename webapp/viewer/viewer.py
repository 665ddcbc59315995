"""The browser view (viser): the arm and its scene, the target gizmo, the panel; one update
thread that reads `Runtime.snapshot` and redraws.

Threads: viser runs its own thread (websocket server and event loop) plus a callback pool;
this module adds the update thread and, at start-up, the workspace thread. None of them
touches controller state: requests go to the runtime's loop through `Commands`, and what
is drawn comes from the immutable snapshot, `Runtime.scene_objects()` and the task list.
Every handle is server-scoped, so all browsers see the same scene; viser relays a drag to
the other browsers itself. An exception in here is logged and the thread carries on.

Work only for someone: the update thread ticks at `rate_hz` (the most redraws per second),
and while no browser is connected a tick does nothing but count itself. viser keeps the
newest value of every server-scoped property in its broadcast buffer and replays that to
each browser that connects, so what a newcomer first sees is the scene as last drawn; the
first tick with a browser after none therefore redraws everything that may have gone stale
(arm, gizmo, objects, trace, plots, status) before the next tick would have. With browsers,
each part is sent only when it changed visibly: the arm through `redraw.ArmRedrawGate`, the
gizmo, objects and trace through their own dead bands, the panel at 5 Hz.
"""

from __future__ import annotations

import contextlib
import io
import logging
import threading
import time
import traceback
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import viser

from control.model import Robot
from hw.messages import TelemetryState
from webapp.core.runtime import Runtime, Snapshot
from webapp.viewer.arm_view import ArmView
from webapp.viewer.commands import Commands, recorded_as
from webapp.viewer.objects_view import ObjectsView
from webapp.viewer.panels import Panels
from webapp.viewer.pick_plan import ReachChecker, plan_pick_place
from webapp.viewer.redraw import DEFAULT_RATE_HZ, check_rate_hz
from webapp.viewer.stage import set_the_stage
from webapp.viewer.status import status_markdown
from webapp.viewer.target_gizmo import TargetGizmo
from webapp.viewer.traces import TraceView, active_trajectory
from webapp.viewer.viewer_access import ViewerAccess, notify
from webapp.viewer.viser_race import is_viser_event_race
from webapp.viewer.workspace_view import WorkspaceView

log = logging.getLogger(__name__)
PLOT_WINDOW_S = 10.0
PLOT_SAMPLE_S = 0.04
SLOW_PERIOD_S = 0.2
"""Plots, status, objects, trace and checkbox sync are refreshed at 5 Hz."""
STATS_WINDOW_S = 2.0


def describe_error(exc: BaseException) -> str:
    """`Type: message at file:line in function`: where `exc` was raised, and the viewer's
    own frame that led there when that was in a library."""
    frames = traceback.extract_tb(exc.__traceback__)
    if not frames:
        return f"{type(exc).__name__}: {exc}"
    raised = frames[-1]
    viewer_dir = str(Path(__file__).parent)
    ours = next((f for f in reversed(frames) if f.filename.startswith(viewer_dir)), raised)
    where = _place(raised) if ours is raised else f"{_place(raised)} from {_place(ours)}"
    return f"{type(exc).__name__}: {exc} at {where}"


def _place(frame: traceback.FrameSummary) -> str:
    return f"{Path(frame.filename).name}:{frame.lineno} in {frame.name}"


class Viewer:
    """The 3D view of one runtime; `start()`, read `port`, `stop()`.

    Args:
        runtime: The started `Runtime` (its loop must be running).
        host: Interface viser binds to.
        port: Port asked for; viser takes the next free one when it is busy (see `port`).
        rate_hz: Update-thread rate [Hz], in [1, 240]: the most redraws per second (the arm
            is redrawn at most once per new snapshot, and only when it moved visibly).
    """

    def __init__(
        self,
        runtime: Runtime,
        host: str = "127.0.0.1",
        port: int = 8080,
        rate_hz: float = DEFAULT_RATE_HZ,
    ) -> None:
        check_rate_hz(rate_hz)
        self.runtime = runtime
        self.host = host
        self.requested_port = port
        self.rate_hz = rate_hz
        self.commands = Commands(runtime)
        self.server: viser.ViserServer | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_t_ns = 0
        self._next_slow_s = 0.0
        self._plot: deque[tuple[float, float, np.ndarray]] = deque()
        self._reach = ReachChecker(Robot(runtime.description))
        self._update_s: deque[float] = deque(maxlen=5000)
        self._update_cpu_s: deque[float] = deque(maxlen=5000)
        self._redraws: deque[float] = deque(maxlen=5000)
        self._stale = True
        """No browser saw the scene since the last tick: redraw all of it for the next one."""
        self.ticks = 0
        self.idle_ticks = 0
        """Ticks with no browser connected (nothing done)."""
        self.thread_cpu_s = 0.0
        """CPU time of the update thread's ticks so far [s]."""
        self.errors = 0
        self.viser_races = 0
        """Ticks cut short by viser's own thread race (`is_viser_event_race`), not counted
        as errors: their messages were sent, and the next tick sends the rest again."""
        self.last_error: str | None = None
        """The newest update error: its type and message, and where it was raised."""
        self._last_error_log_s = -1e9

    # --- life cycle -------------------------------------------------------------------------
    def start(self) -> None:
        """Start viser, build the scene and the panel, start the update thread."""
        if self.server is not None:
            raise RuntimeError("viewer already started")
        # viser prints a banner even with verbose=False; `sopra serve` prints the URL itself.
        with contextlib.redirect_stdout(io.StringIO()):
            server = viser.ViserServer(host=self.host, port=self.requested_port, verbose=False)
        self.server = server
        try:
            self._build(server)
        except Exception:
            server.stop()
            self.server = None
            raise
        self._thread = threading.Thread(target=self._run, name="viewer-update", daemon=True)
        self._thread.start()
        self.workspace.start()

    def _build(self, server: viser.ViserServer) -> None:
        set_the_stage(server, f"SoPrA · {self.runtime.settings.robot}")
        self.access = ViewerAccess(server, self.runtime)
        description = self.runtime.description
        self.arm = ArmView(server, description)
        self.objects = ObjectsView(server, self.runtime.scene_catalog)
        self.traces = TraceView(server)
        self.gizmo = TargetGizmo(server, self.commands, permit=self.access.permit)
        self.workspace = WorkspaceView(
            server, description, samples=self.runtime.settings.workspace_samples
        )
        self.panels = Panels(
            server, self.runtime.channel_names, self, workspace_available=self.workspace.available
        )
        self.panels.show_workspace_note(self.workspace.note)

    @property
    def port(self) -> int:
        """The port viser listens on (may differ from the one asked for)."""
        if self.server is None:
            raise RuntimeError("viewer not started")
        return self.server.get_port()

    def stop(self) -> None:
        """Stop the update thread and viser; the port is free afterwards. Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self.server is not None:
            if hasattr(self, "workspace"):
                self.workspace.stop()
            with contextlib.redirect_stdout(io.StringIO()):
                self.server.stop()
            self.server = None

    def stats(self) -> dict[str, Any]:
        """Redraw counts and rate [Hz] over the last 2 s, per-redraw wall and CPU time [ms],
        redraws avoided because the arm did not move visibly (`skipped_invisible`), restarts
        of the redraw filter after telemetry gaps (`filter_restarts`), ticks with no browser
        (`idle_ticks`) and the update thread's CPU time so far [s]."""
        now = time.monotonic()
        recent = [t for t in list(self._redraws) if now - t <= STATS_WINDOW_S]

        def pct(values: deque[float]) -> dict[str, float | None]:
            arr = np.array(list(values)) * 1e3
            if arr.size == 0:
                return {"p50": None, "p99": None}
            return {"p50": float(np.percentile(arr, 50)), "p99": float(np.percentile(arr, 99))}

        arm = getattr(self, "arm", None)
        return {
            "rate_hz": self.rate_hz,
            "redraws": arm.updates if arm is not None else 0,
            "redraw_rate_hz": len(recent) / STATS_WINDOW_S,
            "skipped_invisible": arm.skipped if arm is not None else 0,
            "filter_restarts": arm.gate.restarts if arm is not None else 0,
            "ticks": self.ticks,
            "idle_ticks": self.idle_ticks,
            "update_ms": pct(self._update_s),
            "update_cpu_ms": pct(self._update_cpu_s),
            "thread_cpu_s": self.thread_cpu_s,
            "errors": self.errors,
            "last_error": self.last_error,
            "viser_races": self.viser_races,
        }

    def redraw_times(self) -> list[float]:
        """When the arm was redrawn (time.monotonic, the newest 5 000) [s]."""
        return list(self._redraws)

    # --- update thread ----------------------------------------------------------------------
    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_s = time.monotonic()
        while not self._stop.wait(max(0.0, next_s - time.monotonic())):
            next_s += period
            now = time.monotonic()
            next_s = max(next_s, now - period)  # after a stall: go on, don't burst
            c0 = time.thread_time()
            try:
                self._tick(now)
            except Exception as exc:
                if is_viser_event_race(exc):
                    self.viser_races += 1
                    self._resend_next()
                else:
                    self.errors += 1
                    self.last_error = describe_error(exc)
                    if now - self._last_error_log_s > 5.0:
                        self._last_error_log_s = now
                        log.exception("viewer update failed (%d so far)", self.errors)
            self.thread_cpu_s += time.thread_time() - c0

    def _tick(self, now: float) -> None:
        server = self.server
        if server is None:
            return
        self.ticks += 1
        if not server.get_clients():
            self.idle_ticks += 1
            self._stale = True
            return
        snapshot = self.runtime.snapshot
        if snapshot is None:
            self.panels.show_status("waiting for telemetry…")
            return
        if self._stale:
            self._stale = False
            self._redraw_all_next()
        state = snapshot.state
        if state.t_ns != self._last_t_ns:
            self._last_t_ns = state.t_ns
            t0, c0 = time.perf_counter(), time.thread_time()
            with server.atomic():
                redrawn = self.arm.update(state)
                self.gizmo.update(state)
            if redrawn:
                self._update_s.append(time.perf_counter() - t0)
                self._update_cpu_s.append(time.thread_time() - c0)
                self._redraws.append(now)
            self.traces.add_tip(state, now)
            self._sample_plots(state, now)
        else:
            self.gizmo.update(state)
        if now >= self._next_slow_s:
            self._next_slow_s = now + SLOW_PERIOD_S
            self._slow(snapshot, now)

    def _resend_next(self) -> None:
        """A tick was cut short: send the arm, the gizmo, the traces and the slow parts again
        on the next one (what was already drawn stays)."""
        self.arm.redraw_next()
        self.gizmo.resync()
        self.traces.resend()
        self._next_slow_s = 0.0

    def _redraw_all_next(self) -> None:
        """After a time with no browser: what was drawn then may be stale, and the tips and
        plot samples of that time were never taken. Draw everything on this tick."""
        self._resend_next()
        self._last_t_ns = 0
        self.traces.reset()
        self._plot.clear()

    def _sample_plots(self, state: TelemetryState, now: float) -> None:
        if self._plot and now - self._plot[-1][0] < PLOT_SAMPLE_S:
            return
        n = len(self.runtime.channel_names)
        pressure = state.measured_pressure_pa
        if len(pressure) != n:
            pressure = state.pressure_pa
        if len(pressure) != n:
            pressure = [0.0] * n
        self._plot.append((now, 100.0 * state.tip_error_m, np.asarray(pressure) * 1e-5))
        while now - self._plot[0][0] > PLOT_WINDOW_S:
            self._plot.popleft()

    def _slow(self, snapshot: Snapshot, now: float) -> None:
        state = snapshot.state
        self.traces.update(active_trajectory(self.runtime, snapshot), now)
        self.objects.update(self.runtime.scene_objects())
        if self.server is not None:
            with contextlib.suppress(RuntimeError):  # the server is stopping
                self.server.get_event_loop().call_soon_threadsafe(self._sync_prismatic, state)
        if self._plot:
            samples = list(self._plot)
            if len(samples) == 1:  # just connected: a flat line at the current values
                samples.insert(0, (samples[0][0] - PLOT_SAMPLE_S, *samples[0][1:]))
            t = np.array([p[0] for p in samples]) - now
            error = np.array([p[1] for p in samples])
            pressure = np.stack([p[2] for p in samples])
            self.panels.show_plots(t, error, pressure)
        self.panels.show_status(
            status_markdown(self.runtime, state, self.gizmo.status)
            + "  \n"
            + self.access.status_line()
        )
        self.panels.show_workspace_note(self.workspace.note)

    def _sync_prismatic(self, state: TelemetryState) -> None:
        """On viser's loop, where a browser's click sets the box and, in the same step, marks
        its request in flight: the box shows telemetry's mode only once no request is on its
        way (from the update thread, a sync could land between the two and turn the click
        into a request of the old mode)."""
        if self.commands.settled("prismatic", state.t_ns):
            self.panels.sync_prismatic(state.prismatic_enabled)

    # --- PanelActions (viser's threads) -----------------------------------------------------
    def on_estop(self, client: viser.ClientHandle | None) -> None:
        # Never refused (no lease, no token), but recorded as the browser that pressed it.
        self.commands.call("estop", self.runtime.estop, client=recorded_as(client))

    def on_reset(self, client: viser.ClientHandle | None) -> None:
        if self._permitted(client, "Reset"):
            self.commands.call("reset", self.runtime.reset, client=recorded_as(client))

    def on_prismatic(self, enabled: bool, client: viser.ClientHandle | None) -> None:
        if self._permitted(client, "Prismatic joint"):
            self.commands.call(
                "prismatic", self.runtime.set_prismatic, enabled, client=recorded_as(client)
            )
            return
        snapshot = self.runtime.snapshot
        if snapshot is not None:  # the box back to what the arm does
            self.panels.sync_prismatic(snapshot.state.prismatic_enabled)

    def _permitted(self, client: viser.ClientHandle | None, what: str) -> bool:
        """Whether `client` may command now (the control lease); tells it why not."""
        refusal = self.access.permit(client)
        if refusal is not None:
            notify(client, f"{what} refused", refusal, "red")
        return refusal is None

    def on_workspace(self, choice: str) -> None:
        self.workspace.show(choice)

    def on_trajectory(self, shape: str, client: viser.ClientHandle | None) -> None:
        if not self._permitted(client, "Task"):
            return
        self._submit("trajectory", {"shape": shape}, f"{shape} queued", client)

    def on_pick_place(self, client: viser.ClientHandle | None) -> None:
        if not self._permitted(client, "Pick and place"):
            return
        snapshot = self.runtime.snapshot
        prismatic = snapshot.state.prismatic_enabled if snapshot else True
        q_p = float(snapshot.state.q[0]) if snapshot and snapshot.state.q else None
        inner = {
            name: float(getattr(obj, "inner_diameter_m", 0.0))
            for name, obj in self.runtime.scene_catalog.items()
        }
        try:
            plan = plan_pick_place(
                self.runtime.scene_objects(),
                inner,
                lambda p: self._reach(p, prismatic, None if prismatic else q_p),
            )
        except ValueError as exc:
            _notify(client, "Pick and place", str(exc), "red")
            return
        spec = {"pick_m": plan.pick_m, "place_m": plan.place_m}
        self._submit("pick_place", spec, f"placing {plan.what}", client)

    def _submit(
        self, kind: str, spec: dict[str, Any], what: str, client: viser.ClientHandle | None
    ) -> None:
        runner = self.runtime.tasks
        if runner is None:
            _notify(client, "Tasks", "no task runner on this server", "red")
            return
        if self.commands.call("task", runner.submit, kind, spec, client=recorded_as(client)):
            _notify(client, "Task", what, "blue")


def _notify(client: viser.ClientHandle | None, title: str, body: str, colour: str) -> None:
    """A notification for the client that asked (ephemeral; shared state lives in the panel)."""
    if client is None:
        return
    with contextlib.suppress(Exception):  # the client may have gone
        client.add_notification(title, body, color=colour, auto_close_seconds=4.0)
