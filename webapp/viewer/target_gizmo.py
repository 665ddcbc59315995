"""The tip target as a transform gizmo: dragging it moves the target, and it follows the
target when that changes elsewhere (REST, a task, another browser).

Drag phases (viser 1.1 `on_update`, event.phase): "start" marks the client as dragging,
"update" sends the position to the runtime at most every `throttle_s` (one request in
flight at a time), "end" always has the final position answered: by the last "update"
request when that was for the same position (no second, identical reachability check
queued behind the first), else by a new request. A refused final position (not
reachable in the current mode) snaps the gizmo back to the current target and tells the
dragging client why; a refused intermediate one is only reported. While anyone drags, or a
request is on its way, the gizmo is left alone; otherwise it is put at the telemetry target.

Every drag is a command under the control lease (`permit`, see `viewer_access`): a drag
the lease refuses at its start is ignored to its end, snaps back at once, and the dragging
client is told who holds the lease.
"""

from __future__ import annotations

import concurrent.futures
import math
import queue
import threading
import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import viser
from numpy.typing import NDArray

from hw.messages import TelemetryState
from webapp.core.runtime import UnreachableTargetError
from webapp.viewer.commands import Commands, recorded_as
from webapp.viewer.viewer_access import notify

Array = NDArray[np.float64]
GIZMO_NAME = "/target"
FOLLOW_TOL_M = 3e-4
"""The gizmo is moved to the telemetry target when it is further away than this [m]."""


class TargetResult(NamedTuple):
    """What the runtime answered to one target request (queued for the viewer thread)."""

    position_m: Array
    final: bool
    """Sent at the end of a drag (else an intermediate, throttled one)."""
    error: str | None
    client: viser.ClientHandle | None


class _Request:
    """One target request of a drag; `final` may be set while it is on its way."""

    def __init__(self, position_m: Array, final: bool, client: viser.ClientHandle | None) -> None:
        self.position_m = position_m
        self.final = final
        self.client = client
        self.done = False
        self.error: str | None = None


class TargetGizmo:
    """The target gizmo on one server, shared by all clients (server-scoped handle)."""

    def __init__(
        self,
        server: viser.ViserServer,
        commands: Commands,
        throttle_s: float = 0.1,
        permit: Callable[[viser.ClientHandle | None], str | None] | None = None,
    ) -> None:
        self.server = server
        self.commands = commands
        self.throttle_s = throttle_s
        self.permit = permit
        """Whether a client may command now: None, or why not (the control lease)."""
        self.handle = server.scene.add_transform_controls(
            GIZMO_NAME,
            scale=0.07,
            line_width=2.0,
            disable_rotations=True,
            depth_test=False,
            opacity=0.9,
            visible=False,
        )
        server.scene.add_icosphere(
            f"{GIZMO_NAME}/marker", radius=0.005, color=(255, 170, 0), subdivisions=2
        )
        self.handle.on_update(self._on_update)
        self._lock = threading.Lock()
        self._dragging: set[int] = set()
        self._refused: dict[int, str] = {}
        """Clients whose current drag was refused, and why (ignored until its end)."""
        self._last_request: dict[int, _Request] = {}
        """Each dragging client's last intermediate request (its answer may be the final's)."""
        self._last_sent_s = 0.0
        self.results: queue.SimpleQueue[TargetResult] = queue.SimpleQueue()
        self.status = ""
        """One line about the last refused request (empty when none)."""
        self._resync = False

    @property
    def dragging(self) -> bool:
        with self._lock:
            return bool(self._dragging)

    # --- viser's event loop: keep it short, never block -------------------------------------
    async def _on_update(self, event: viser.TransformControlsEvent) -> None:
        client_id = event.client_id
        position = np.array(event.target.position, dtype=float)
        if event.phase == "start":
            refusal = self.permit(event.client) if self.permit is not None else None
            with self._lock:
                self._last_request.pop(client_id, None)
                if refusal is None:
                    self._refused.pop(client_id, None)
                    self._dragging.add(client_id)
                else:
                    self._refused[client_id] = refusal
            if refusal is not None:
                self.results.put(TargetResult(position, True, refusal, event.client))
            return
        with self._lock:
            refused = self._refused.get(client_id)
            if refused is not None and event.phase == "end":
                del self._refused[client_id]
        if refused is not None:
            if event.phase == "end":  # back to the target, without a second notification
                self.results.put(TargetResult(position, True, refused, None))
            return
        if event.phase == "end":
            with self._lock:
                self._dragging.discard(client_id)
                last = self._last_request.pop(client_id, None)
                answered = last is not None and np.array_equal(last.position_m, position)
                if answered and last is not None:
                    last.final, last.client = True, event.client
                    if last.done:  # answered already, as an intermediate: answer it again
                        self.results.put(TargetResult(position, True, last.error, event.client))
            if not answered:
                self._send(position, final=True, client=event.client)
            return
        now = time.monotonic()
        if now - self._last_sent_s >= self.throttle_s and self.commands.in_flight("target") == 0:
            self._last_sent_s = now
            request = self._send(position, final=False, client=event.client)
            with self._lock:
                if request is not None and client_id in self._dragging:
                    self._last_request[client_id] = request

    def _send(
        self, position: Array, final: bool, client: viser.ClientHandle | None
    ) -> _Request | None:
        """Ask the runtime for `position`; the request, or None if it was refused here."""
        if position.shape != (3,) or not np.isfinite(position).all():
            self.results.put(TargetResult(position, final, "not a finite position", client))
            return None
        refusal = self.permit(client) if self.permit is not None else None  # the heartbeat
        if refusal is not None:
            self.results.put(TargetResult(position, final, refusal, client))
            return None
        request = _Request(position, final, client)

        def done(future: concurrent.futures.Future[None]) -> None:
            error = None
            exc = None if future.cancelled() else future.exception()
            if future.cancelled():
                error = "request cancelled"
            elif isinstance(exc, UnreachableTargetError | ValueError):
                error = str(exc)
            elif exc is not None:
                error = f"internal error: {exc!r}"
            with self._lock:  # `final` may have been set by the drag's end meanwhile
                request.done, request.error = True, error
                self.results.put(TargetResult(position, request.final, error, request.client))

        if not self.commands.set_target(position, done, client=recorded_as(client)):
            self.results.put(TargetResult(position, final, "server not running", client))
            return None
        return request

    # --- the viewer's update thread ---------------------------------------------------------
    def resync(self) -> None:
        """Put the gizmo at the target on the next `update` (a browser connected)."""
        self._resync = True

    def update(self, state: TelemetryState) -> None:
        """Handle answers to requests and follow the telemetry target."""
        while True:
            try:
                result = self.results.get_nowait()
            except queue.Empty:
                break
            self._handle(result)
        target = np.asarray(state.target_position_m, dtype=float)
        self.handle.visible = True
        if self.dragging or not self.commands.settled("target", state.t_ns):
            return
        if self._resync or np.linalg.norm(self.handle.position - target) > FOLLOW_TOL_M:
            self._resync = False
            self.handle.position = tuple(float(v) for v in target)

    def _handle(self, result: TargetResult) -> None:
        if result.error is None:
            if result.final:
                self.status = ""
            return
        p_cm = ", ".join(f"{100 * v:.1f}" for v in result.position_m if math.isfinite(v))
        self.status = f"target ({p_cm}) cm refused: {result.error}"
        if result.final:
            self._resync = True  # back to wherever the target is now
            notify(result.client, "Target refused", result.error, "red")
