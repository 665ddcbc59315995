"""The served system's state and its one entry point: `Runtime`, living on the asyncio loop.

It owns the Zenoh link, the control loop, the task runner and the telemetry fan-out for
streams (SSE). Threads: the control loop and the Zenoh link run on their own thread with
their own asyncio loop (`control`), so no web handler can delay a tick: REST handlers and
the task runner live on the main loop and call this object's methods there, which change the
controller only under `ControlLoop.lock` (held by each step, ~0.3 ms). The viewer's thread
hands requests over with `call` (to the main loop) and reads only `snapshot`, an immutable
view replaced on every telemetry tick. Planning work that may take tens of milliseconds
(reachability, workspace) runs on a separate `Robot` in a worker thread so it never shares
Pinocchio data with the control loop.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from control.controller import Controller
from control.description import RobotDescription
from control.estimator import Estimator
from control.model import Robot, channel_names
from control.reach import Reach, solve_reach
from hw.addresses import machine_id, reachable_hosts
from hw.keys import DEFAULT_ROBOT, Keys, validate_robot_id
from hw.link import Link
from hw.messages import MocapFrame, TelemetryEvent, TelemetryState, ValveState
from hw.scene import default_scene
from hw.session import DEFAULT_ENDPOINT, ZenohSettings
from webapp.core.control_loop import ControlLoop, check_rate_hz
from webapp.core.lease import IMPLICIT_LEASE_S, LEASE_S, ControlLease
from webapp.core.recording import Recorder
from webapp.core.recording_retention import DEFAULT_RECORDINGS_MAX_GB, GB, Deleted
from webapp.core.scheduling import check_isolated_cpu, spawning_at

Array = NDArray[np.float64]
ARM_BODIES = {"mount", "stage", "tip"}
VALVES_LOST = "valve bridge lost: vented, latched until POST /api/reset"


BRIDGE_SETS: tuple[tuple[str, ...], ...] = (
    ("sim",),
    ("emulate",),
    ("festo", "qualisys"),
    ("festo",),
    ("qualisys",),
    (),
)
"""What `sopra serve --bridges` may start: the simulator, the hardware emulator with both real
bridges, the real bridges (both or one), or nothing (bridges started elsewhere)."""


@dataclass(frozen=True)
class ServeSettings:
    """Everything `sopra serve` is configured with."""

    host: str = "127.0.0.1"
    api_port: int = 8000
    viser_port: int = 8080
    zenoh_listen: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    zenoh_connect: tuple[str, ...] = ()
    bridges: tuple[str, ...] = ("sim",)
    """Bridge processes `sopra serve` starts as children (`BRIDGE_SETS`); () for none."""
    plant: str = "pcc"
    """The simulated arm of the sim and emulate bridges (`PlantConfig.arm_model`)."""
    rod_links: int = 10
    rate_hz: float = 200.0
    realtime: bool = True
    """The control thread asks for SCHED_FIFO (see `webapp.core.scheduling`)."""
    isolate_cpu: int | None = None
    """The control thread runs on this CPU alone, everything else of the process and its
    bridges on the others, idle CPUs kept polling (`webapp.core.scheduling.isolated_cpu`);
    the caller keeps the rest off it (`keep_off_cpu`) before any thread starts."""
    robot: str = DEFAULT_ROBOT
    config_path: Path | None = None
    data_dir: Path = Path("sopra-data")
    recordings_max_gb: float | None = DEFAULT_RECORDINGS_MAX_GB
    """The recordings are kept within this many GB, the oldest deleted first; None keeps all."""
    token: str | None = None
    """Operator token of mutating requests (None: none needed; see `webapp.core.access`)."""
    workspace_samples: int = 20000
    viewer_rate_hz: float = 30.0
    """Most redraws per second of the 3D view [Hz], in [1, 240] (`webapp.viewer.redraw`)."""
    cors_origins: tuple[str, ...] = ()
    """Browser origins allowed to call the API cross-origin (none: no CORS headers)."""
    lease_s: float = LEASE_S
    """A control lease lapses this long after its last heartbeat [s]."""
    implicit_lease_s: float = IMPLICIT_LEASE_S
    """A lease taken by a command alone lapses this long after it [s]."""

    def __post_init__(self) -> None:
        if self.bridges not in BRIDGE_SETS:
            sets = ", ".join(",".join(b) or "none" for b in BRIDGE_SETS)
            raise ValueError(f"--bridges must be one of {sets}, got {','.join(self.bridges)}")
        check_rate_hz(self.rate_hz)
        validate_robot_id(self.robot)
        gb = self.recordings_max_gb
        if gb is not None and not (math.isfinite(gb) and gb * GB >= 1):
            raise ValueError(f"--recordings-max-gb must be a positive size in GB, got {gb:g}")
        if self.plant not in ("pcc", "rod") or not 1 <= self.rod_links <= 100:
            raise ValueError(
                f"--plant pcc|rod and --rod-links 1–100, got {self.plant}, {self.rod_links}"
            )
        for name in ("api_port", "viser_port"):
            port = getattr(self, name)
            if not 1 <= port <= 65535:
                raise ValueError(f"--{name.replace('_', '-')} must be a port 1–65535, got {port}")
        if self.api_port == self.viser_port:
            raise ValueError("--api-port and --viser-port must differ")
        if self.isolate_cpu is not None:
            check_isolated_cpu(self.isolate_cpu)


class UnreachableTargetError(Exception):
    """A target the arm cannot reach in the current mode (REST: 409)."""


class SceneObjectInfo(NamedTuple):
    """A scene object as `GET /api/scene` reports it."""

    name: str
    kind: str
    position_m: list[float]
    size_m: list[float]


@dataclass
class Snapshot:
    """What the viewer and streams read: replaced as a whole, never mutated."""

    state: TelemetryState
    frame: MocapFrame | None
    loop_stats: dict[str, Any] = field(default_factory=dict)


class Runtime:
    """One robot's served state; create, `await start()`, use on the loop, `await stop()`."""

    def __init__(self, settings: ServeSettings, description: RobotDescription) -> None:
        self.settings = settings
        self.description = description
        self.robot = Robot(description)
        self.planner = Robot(description)  # the worker thread's own Pinocchio data
        self.keys = Keys(settings.robot)
        self.channel_names = channel_names(description)
        self.loop: asyncio.AbstractEventLoop | None = None
        self.link: Link | None = None
        self.control: ControlLoop | None = None
        self.events: deque[TelemetryEvent] = deque(maxlen=200)
        self._streams: set[asyncio.Queue[TelemetryState]] = set()
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="planner")
        self._main_thread: threading.Thread | None = None
        self._control_thread: threading.Thread | None = None
        self.snapshot: Snapshot | None = None
        self.scene_catalog = {o.name: o for o in default_scene().objects}
        self.started_ns = time.time_ns()
        self.changed_ns = 0
        """Wall time of the last event (every command makes one) [ns]."""
        self.tasks: Any = None
        """The `TaskRunner` (set by the composition root)."""
        self.on_change: list[Callable[[str], None]] = []
        """Called on the loop thread after mode/target/prismatic changes (e.g. the viewer)."""
        self.lease = ControlLease(settings.lease_s, settings.implicit_lease_s)
        """One commanding client at a time (REST and the viewer share it)."""
        gb = settings.recordings_max_gb
        self.recorder = Recorder(max_bytes=None if gb is None else round(gb * GB))
        """Records commands, wire traffic and events (idle until the composition root
        starts it)."""
        self.recorder.on_pruned = self._recordings_pruned
        self._pruned_before = False

    def _recordings_pruned(self, deleted: list[Deleted]) -> None:
        """An event the first time the recordings' cap deletes files (later ones, about one
        a minute, are only logged: they would crowd the event log)."""
        if self._pruned_before:
            return
        self._pruned_before = True
        mb = sum(d.size_bytes for d in deleted) / 1e6
        self.event(
            "recording",
            f"recordings reached {self.settings.recordings_max_gb:g} GB (--recordings-max-gb): "
            f"deleted the {len(deleted)} oldest ({mb:.1f} MB); from now on the oldest go as "
            "new ones open",
        )

    # --- life cycle -----------------------------------------------------------------------
    async def start(self) -> None:
        """Start the control thread (Zenoh link + control loop); raises SessionError."""
        self.loop = asyncio.get_running_loop()
        self._main_thread = threading.current_thread()
        ready: concurrent.futures.Future[None] = concurrent.futures.Future()
        self._control_thread = threading.Thread(
            target=lambda: asyncio.run(self._control_main(ready)), name="control", daemon=True
        )
        self._control_thread.start()
        await asyncio.wrap_future(ready)
        self.event("mode", "server started")

    async def _control_main(self, ready: concurrent.futures.Future[None]) -> None:
        """The control thread: link and loop on this thread's own asyncio loop."""
        try:
            zenoh = ZenohSettings(
                listen=self.settings.zenoh_listen, connect=self.settings.zenoh_connect
            )
            self.link = Link(
                zenoh,
                self.keys,
                self.description.n_channels,
                asyncio.get_running_loop(),
                on_alive=self._on_alive,
                # Recorded at their arrival, not at the tick that took them: the link stamps
                # arrivals on the clock the recorder takes.
                clock_ns=time.monotonic_ns,
                on_mocap=lambda frame, t: self.recorder.record(
                    "mocap/frame", frame, monotonic_ns=t
                ),
                on_valve_state=self._on_valve_state,
                info=self.reach_info(),
            )
            # Zenoh's threads start with the first session: they inherit FIFO below the loop.
            with spawning_at(enabled=self.settings.realtime) as link_scheduling:
                self.link.start()
            controller = Controller(self.robot)
            self.control = ControlLoop(
                controller,
                Estimator(self.description),
                self.link,
                rate_hz=self.settings.rate_hz,
                realtime=self.settings.realtime,
                blocking_wait=True,  # this thread's loop has only the link's callbacks besides
                cpu=self.settings.isolate_cpu,
            )
            self.control.stats.link_scheduling = link_scheduling
            self.control.on_telemetry = self._on_telemetry
            self.control.on_command = lambda cmd: self.recorder.record("valves/cmd", cmd)
            self.control.on_fault = lambda fault, raised: self.event(
                "fault", fault if raised else f"cleared: {fault}"
            )
        except BaseException as exc:
            ready.set_exception(exc)
            return
        ready.set_result(None)
        try:
            await self.control.run()
        finally:
            self.link.close()

    def _on_alive(self, name: str, alive: bool) -> None:
        """On the control thread: a bridge's liveliness changed; losing the valves latches."""
        if name == "valves" and not alive and self.control is not None:
            self.control.latch(VALVES_LOST)
        self.event("link", f"{name} bridge {'appeared' if alive else 'lost'}")

    async def stop(self) -> None:
        if self.control is not None:
            self.control.stop()
        if self._control_thread is not None:
            await asyncio.to_thread(self._control_thread.join, 3.0)
        self._executor.shutdown(wait=False, cancel_futures=True)

    # --- calls from other threads -------------------------------------------------------------
    def call(self, fn: Callable[..., Any], *args: Any) -> None:
        """Run `fn(*args)` on the loop thread (from viser callbacks); errors become events."""
        assert self.loop is not None

        def guarded() -> None:
            try:
                fn(*args)
            except Exception as exc:  # a viewer request must never kill the loop
                self.event("error", f"{getattr(fn, '__name__', 'request')}: {exc}")

        self.loop.call_soon_threadsafe(guarded)

    async def in_planner(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run planning work on the worker thread with the planner's own robot."""
        assert self.loop is not None
        return await self.loop.run_in_executor(self._executor, fn, *args)

    # --- telemetry and events --------------------------------------------------------------
    def _on_telemetry(self, state: TelemetryState) -> None:
        """On the control thread: a new snapshot, and the streams fed on the main loop."""
        frame = self.link.latest_mocap[0] if self.link and self.link.latest_mocap else None
        self.snapshot = Snapshot(state, frame)
        self.recorder.record("telemetry/state", state)
        if self._streams and self.loop is not None:
            with contextlib.suppress(RuntimeError):  # the main loop is closing
                self.loop.call_soon_threadsafe(self._fan_out, state)

    def _fan_out(self, state: TelemetryState) -> None:
        for queue in list(self._streams):
            if queue.full():
                queue.get_nowait()  # slow reader: drop its oldest, never block the loop
            queue.put_nowait(state)

    def subscribe(self) -> asyncio.Queue[TelemetryState]:
        queue: asyncio.Queue[TelemetryState] = asyncio.Queue(maxsize=32)
        self._streams.add(queue)
        return queue

    def unsubscribe(self, queue: asyncio.Queue[TelemetryState]) -> None:
        self._streams.discard(queue)

    def reach_info(self) -> dict[str, Any]:
        """How other machines reach this server's page and API (`sopra/<robot>/info`)."""
        s = self.settings
        return {
            "machine": machine_id(),
            "hosts": reachable_hosts(s.host),
            "viewer_port": s.viser_port,
            "api_port": s.api_port,
            "token_required": s.token is not None,
        }

    def robots(self) -> dict[str, dict[str, Any]]:
        """Every robot whose server is alive on the network, with its `reach_info` ({} until
        it answered); `Link.robots`, which never blocks."""
        link = self.link
        return link.robots() if link is not None and link.is_open else {}

    def _on_valve_state(self, state: ValveState, arrival_ns: int) -> None:
        """Each valve state as the link delivers it (on the loop's thread): recorded at its
        arrival, and shown to the loop (a fault the bridge clears a tick later counts)."""
        self.recorder.record("valves/state", state, monotonic_ns=arrival_ns)
        if self.control is not None:
            self.control.saw_valve_state(state)

    def event(self, kind: str, detail: str, **data: Any) -> None:
        """Record and publish a `telemetry/events` message (on the main loop's thread)."""
        if self.loop is not None and threading.current_thread() is not self._main_thread:
            with contextlib.suppress(RuntimeError):  # the main loop is closing
                self.loop.call_soon_threadsafe(lambda: self.event(kind, detail, **data))
            return
        ev = TelemetryEvent(t_ns=time.time_ns(), kind=kind, detail=detail, data=data)
        self.changed_ns = ev.t_ns
        self.events.append(ev)
        self.recorder.record("telemetry/events", ev)
        if self.link is not None and self.link.is_open:
            with contextlib.suppress(Exception):  # events must not fail their caller
                self.link.publish_event(ev)
        for callback in self.on_change:
            callback(kind)

    def take_lease(self, client: str, label: str = "") -> None:
        """Take or renew the control lease (raises LeaseHeldError); an event when it changes
        hands (REST `POST /api/lease` and the viewer's browsers both come here)."""
        before = self.lease.holder()
        self.lease.acquire(client, label)
        if before is None or before.client != client:
            self.event("lease", f"control lease taken by {client!r}")

    # --- state ---------------------------------------------------------------------------
    def state(self) -> TelemetryState:
        assert self.control is not None
        with self.control.lock:
            return self.control.telemetry(time.monotonic_ns())

    def _tracked_positions(self) -> dict[str, list[float]]:
        """The scene bodies of the newest mocap frame, valid ones only, by name [m]."""
        latest = self.link.latest_mocap if self.link else None
        if latest is None:
            return {}
        return {
            b.name: list(b.position_m)
            for b in latest[0].bodies
            if b.valid and b.name not in ARM_BODIES and not b.name.startswith("seg")
        }

    def scene_objects(self) -> list[SceneObjectInfo]:
        """Scene objects at their newest mocap poses (kinds and sizes from the catalog)."""
        positions = self._tracked_positions()
        out = []
        for name, obj in self.scene_catalog.items():
            pos = positions.get(name, [float(v) for v in obj.position_m])
            out.append(SceneObjectInfo(name, obj.kind, pos, [float(v) for v in obj.size_m]))
        return out

    def tracked_position_m(self, name: str) -> Array | None:
        """`name`'s position in the newest mocap frame [m]; None unless it is there and valid
        (an untracked or occluded object: the catalog's position says nothing of it now)."""
        position = self._tracked_positions().get(name)
        return None if position is None else np.array(position)

    # --- commands (loop thread) ------------------------------------------------------------
    def _require_control(self) -> ControlLoop:
        if self.control is None:
            raise RuntimeError("the server is not started")
        return self.control

    async def check_reach(self, position_m: Array) -> Reach:
        """Reachability of a target in the current mode (prismatic on, or locked)."""
        control = self._require_control()
        ctl = control.controller
        est = control.estimator.estimate
        q_start = est.q if est is not None else None
        return await self.in_planner(
            lambda: solve_reach(
                self.planner,
                position_m,
                q_start,
                prismatic_enabled=ctl.prismatic_enabled,
                q_p_lock_m=ctl.q_p_lock_m,
            )
        )

    async def set_target(self, position_m: Array, check: bool = True) -> None:
        """Hold the tip at a point; raises UnreachableTargetError when it cannot be reached."""
        control = self._require_control()
        p = np.asarray(position_m, dtype=float)
        self.recorder.command("set_target", position_m=p.tolist(), check=check)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise ValueError("position_m must be 3 finite numbers [m]")
        if check:
            reach = await self.check_reach(p)
            if not reach.reachable:
                raise UnreachableTargetError(
                    f"target {np.round(p, 4).tolist()} m unreachable: {reach.reason}"
                )
        control.set_target(p)
        self.event("target", f"target set to {np.round(p, 4).tolist()} m")

    def set_prismatic(self, enabled: bool) -> None:
        self.recorder.command("set_prismatic", enabled=enabled)
        control = self._require_control()
        with control.lock:
            est = control.estimator.estimate
            q_p = float(est.q[0]) if est is not None else 0.0
            if enabled == control.controller.prismatic_enabled:
                return
            control.controller.set_prismatic(enabled, q_p)
            if est is not None and control.target_m is not None and not enabled:
                control.set_target(est.p_world_tip)  # don't chase a target the lock forbids
        self.event(
            "mode",
            "prismatic joint enabled"
            if enabled
            else f"prismatic joint locked at {q_p * 100:.1f} cm",
        )

    def set_gripper(self, closed: bool) -> None:
        self.recorder.command("set_gripper", closed=closed)
        control = self._require_control()
        with control.lock:
            changed, control.gripper_closed = control.gripper_closed != closed, closed
        if changed:
            self.event("gripper", "gripper closed" if closed else "gripper opened")

    def estop(self) -> None:
        """Latch the safe state at once (all channels vented until `reset`)."""
        self.recorder.command("estop")
        control = self._require_control()
        with control.lock:
            latched, control.estop = not control.estop, True
            if latched:
                control.publish_now()
        if latched:
            self.event("fault", "e-stop latched: all channels vented")

    def rearm_blocker(self) -> str | None:
        """Why `reset` would refuse now (no fresh mocap, no valve bridge or a silent one), None
        if it can."""
        control = self._require_control()
        with control.lock:
            est = control.estimator.estimate
            age = control.frame_age_s(control.clock_ns())
            if est is None or age is None:
                return (
                    "cannot re-arm: no mocap estimate of the arm yet (is the mocap bridge "
                    "running? see GET /api/health)"
                )
            # + one period: a frame that arrived since the last tick is not taken yet (never
            # past the safe-state latch's age, which slow loop rates would reach).
            fresh_s = min(control.hold_after_s() + control.period_ns * 1e-9, control.stale_safe_s)
            if age > fresh_s:
                return (
                    f"cannot re-arm: mocap is stale (newest fresh frame {age * 1e3:.0f} ms "
                    "ago); re-arming needs live frames (see GET /api/health)"
                )
            silent_s = control.valve_bridge_silent_s(control.clock_ns())
        if self.link is not None and not self.link.valves_alive:
            return "cannot re-arm: the valve bridge is not connected (see GET /api/health)"
        if silent_s is not None:
            return (
                f"cannot re-arm: the valve bridge sends no valve state (newest "
                f"{silent_s * 1e3:.0f} ms ago); re-arming needs a bridge that answers"
            )
        return None

    def reset(self) -> bool:
        """Re-arm from the measured state: hold the current tip (no jump to an old target),
        clear the e-stop and latched faults. False (nothing changed) while `rearm_blocker`."""
        self.recorder.command("reset")
        control = self._require_control()
        with control.lock:
            if self.rearm_blocker() is not None:
                return False
            est = control.estimator.estimate
            assert est is not None
            control.set_target(est.p_world_tip)
            control.estop = False
            cleared = control.clear_latched()
        detail = "re-armed: holding the current pose"
        self.event("mode", detail + (f" (cleared: {'; '.join(cleared)})" if cleared else ""))
        return True
