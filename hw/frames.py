"""Mocap frames as the server uses them: every body expressed in the mount frame, by name.

A real capture system reports poses in its own frame; the server shows and accepts
everything in the mount's frame (docs/architecture.md, "Conventions"), taken from the `mount`
body of each frame. The capture frame's z must be up (gravity stays −z in the mount frame);
the mount may sit anywhere in the capture volume, turned about the vertical.
"""

from __future__ import annotations

import math

import msgspec

from control.estimator import BodyPose
from hw.messages import MocapBody, MocapFrame

MOUNT = "mount"
_IDENTITY = ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])


def frame_bodies(frame: MocapFrame) -> dict[str, BodyPose]:
    """Estimator input from a frame (already in the mount frame: see `in_mount_frame`): its
    bodies by name, as they came."""
    return {b.name: b for b in frame.bodies}


def _conj_mul(a: list[float], b: list[float]) -> list[float]:
    """conj(a) ⊗ b for unit quaternions (wxyz)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return [
        aw * bw + ax * bx + ay * by + az * bz,
        aw * bx - ax * bw - ay * bz + az * by,
        aw * by + ax * bz - ay * bw - az * bx,
        aw * bz - ax * by + ay * bx - az * bw,
    ]


def _rotate_inverse(q: list[float], v: list[float]) -> list[float]:
    """R(q)ᵀ v for a unit quaternion q (wxyz) [same unit as v]."""
    w, x, y, z = q
    # v + 2w(u × v) + 2u × (u × v) with u = −(x, y, z): the inverse rotation.
    ux, uy, uz = -x, -y, -z
    tx = 2.0 * (uy * v[2] - uz * v[1])
    ty = 2.0 * (uz * v[0] - ux * v[2])
    tz = 2.0 * (ux * v[1] - uy * v[0])
    return [
        v[0] + w * tx + (uy * tz - uz * ty),
        v[1] + w * ty + (uz * tx - ux * tz),
        v[2] + w * tz + (ux * ty - uy * tx),
    ]


def in_mount_frame(frame: MocapFrame) -> MocapFrame:
    """The frame with every body's pose relative to the `mount` body (T_mount_body).

    Without a valid mount body nothing can be placed: every body is then marked invalid, so
    the estimator treats the frame as stale. A mount already at the origin with the identity
    rotation (the simulator) returns the frame itself.
    """
    mount = next((b for b in frame.bodies if b.name == MOUNT), None)
    if mount is None or not mount.valid:
        return msgspec.structs.replace(
            frame, bodies=[msgspec.structs.replace(b, valid=False) for b in frame.bodies]
        )
    if (mount.position_m, mount.wxyz) == _IDENTITY:
        return frame
    p0 = mount.position_m
    n = math.sqrt(sum(c * c for c in mount.wxyz))
    q0 = [c / n for c in mount.wxyz]
    bodies = []
    for b in frame.bodies:
        d = [b.position_m[0] - p0[0], b.position_m[1] - p0[1], b.position_m[2] - p0[2]]
        p, q = _rotate_inverse(q0, d), _conj_mul(q0, b.wxyz)
        # Finite poses far apart can overflow here: such a body cannot be placed.
        finite = math.isfinite(p[0] + p[1] + p[2] + q[0] + q[1] + q[2] + q[3])
        if not finite:
            p, q = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]
        bodies.append(MocapBody(name=b.name, position_m=p, wxyz=q, valid=b.valid and finite))
    return msgspec.structs.replace(frame, bodies=bodies)
