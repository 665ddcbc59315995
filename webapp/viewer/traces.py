"""Tip trace (the last seconds of tip positions) and the active reference path, as lines.

Both are sent only when they changed: a tip is kept once it is `TRACE_STEP_M` from the last
one kept (so a resting tip's mocap noise neither grows the trace nor resends it), and the
trace is redrawn when a tip was kept or one expired.
"""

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
TRACE_STEP_M = 2e-3
"""A tip closer than this to the last kept one is not added to the trace [m]: the difference
of two noisy mocap positions (0.5 mm per axis) exceeds it in ~5 % of frames; ~3 px at the
default camera."""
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

    def __init__(
        self, server: viser.ViserServer, trace_s: float = TRACE_S, step_m: float = TRACE_STEP_M
    ) -> None:
        self.trace_s = trace_s
        self.step_m = step_m
        self._tips: deque[tuple[float, Array]] = deque()
        self._changed = False
        self.trace = server.scene.add_line_segments(
            "/trace/tip", _PLACEHOLDER, TRACE_RGB, thickness=0.0015, visible=False
        )
        self.reference = server.scene.add_line_segments(
            "/trace/reference", _PLACEHOLDER, REFERENCE_RGB, thickness=0.002, visible=False
        )
        self._trajectory: Any = None

    def reset(self) -> None:
        """Forget the tips (nobody saw them); the next `update` hides the old trace."""
        self._tips.clear()
        self._changed = True

    def resend(self) -> None:
        """Send the trace and the reference again on the next `update`."""
        self._changed = True
        self._trajectory = None

    def add_tip(self, state: TelemetryState, now_s: float | None = None) -> None:
        """Remember the tip of a new telemetry state, if it moved `step_m` since the last."""
        now_s = time.monotonic() if now_s is None else now_s
        tip = np.asarray(state.tip_position_m, dtype=float)
        if not self._tips or np.linalg.norm(tip - self._tips[-1][1]) >= self.step_m:
            self._tips.append((now_s, tip))
            self._changed = True
        self._expire(now_s)

    def _expire(self, now_s: float) -> None:
        while self._tips and now_s - self._tips[0][0] > self.trace_s:
            self._tips.popleft()
            self._changed = True

    def update(self, trajectory: Any, now_s: float | None = None) -> None:
        """Redraw the trace if it changed; draw `trajectory.positions()` while it is active."""
        self._expire(time.monotonic() if now_s is None else now_s)
        if self._changed:
            self._changed = False
            if len(self._tips) >= 2:
                self.trace.points = polyline_segments(np.array([p for _, p in self._tips]))
                self.trace.visible = True
            else:
                self.trace.visible = False
        if trajectory is None or not hasattr(trajectory, "positions"):
            self.reference.visible = False
            self._trajectory = None
            return
        if trajectory is not self._trajectory:
            self._trajectory = trajectory
            self.reference.points = polyline_segments(trajectory.positions(300))
        self.reference.visible = True
