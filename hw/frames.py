"""Mocap frames as the estimator takes them: the wire's bodies by name."""

from __future__ import annotations

from control.estimator import Body
from hw.messages import MocapFrame


def frame_bodies(frame: MocapFrame) -> dict[str, Body]:
    """Estimator input from a wire frame."""
    return {b.name: Body(b.position_m, b.wxyz, b.valid) for b in frame.bodies}
