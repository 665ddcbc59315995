"""Tip trace (the last seconds of tip positions) and the active reference path, as lines."""

from __future__ import annotations

import time
from collections import deque
from typing import Any

import numpy as np
import viser
from numpy.typing import NDArray

from hw.messages import TelemetryState

Array = NDArray[np.float64]
TRACE_S = 4.0
TRACE_RGB = (250, 200, 40)
REFERENCE_RGB = (200, 60, 200)
_PLACEHOLDER = np.zeros((1, 2, 3), dtype=np.float32)


def polyline_segments(points: Array) -> NDArray[np.float32]:
    """Line segments (N − 1, 2, 3) joining consecutive points (N, 3); one degenerate
    segment when there are fewer than two points."""
    points = np.asarray(points, dtype=np.float32)
    if len(points) < 2:
        return _PLACEHOLDER.copy()
    return np.stack([points[:-1], points[1:]], axis=1)


def active_trajectory(runtime: Any, snapshot: Any) -> Any:
    """The trajectory the control loop follows now, or None.

    Prefers a public `snapshot.trajectory` or `control.trajectory`; falls back to the
    loop's private `_trajectory` (a (trajectory, t0_ns) pair) while neither exists.
    """
    if hasattr(snapshot, "trajectory"):
        return snapshot.trajectory
    control = getattr(runtime, "control", None)
    if control is None:
        return None
    if hasattr(type(control), "trajectory"):
        return control.trajectory
    pair = getattr(control, "_trajectory", None)
    return pair[0] if pair is not None else None


class TraceView:
    """The tip trace and the reference path on one server."""

    def __init__(self, server: viser.ViserServer, trace_s: float = TRACE_S) -> None:
        self.trace_s = trace_s
        self._tips: deque[tuple[float, Array]] = deque()
        self.trace = server.scene.add_line_segments(
            "/trace/tip", _PLACEHOLDER, TRACE_RGB, thickness=0.0015, visible=False
        )
        self.reference = server.scene.add_line_segments(
            "/trace/reference", _PLACEHOLDER, REFERENCE_RGB, thickness=0.002, visible=False
        )
        self._trajectory: Any = None

    def add_tip(self, state: TelemetryState, now_s: float | None = None) -> None:
        """Remember the tip of a new telemetry state."""
        now_s = time.monotonic() if now_s is None else now_s
        self._tips.append((now_s, np.asarray(state.tip_position_m, dtype=float)))
        while self._tips and now_s - self._tips[0][0] > self.trace_s:
            self._tips.popleft()

    def update(self, trajectory: Any) -> None:
        """Redraw the trace; draw `trajectory.positions()` while it is active."""
        tips = np.array([p for _, p in self._tips]) if self._tips else np.zeros((0, 3))
        if len(tips) >= 2:
            self.trace.points = polyline_segments(tips)
            self.trace.visible = True
        if trajectory is None or not hasattr(trajectory, "positions"):
            self.reference.visible = False
            self._trajectory = None
            return
        if trajectory is not self._trajectory:
            self._trajectory = trajectory
            self.reference.points = polyline_segments(trajectory.positions(300))
        self.reference.visible = True
