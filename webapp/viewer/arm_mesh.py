"""Tube geometry of the arm: each PCC segment as a tapered tube along its arc, the prismatic
shaft and the connectors as short straight tubes.

Topology (faces) is fixed for a description; only vertices change with q, so the viewer
sends a vertex buffer per update and never a new mesh. A sub-arc of a PCC segment is itself
a PCC arc: the frame at fraction t of the length is `pcc_transform(t·θx, t·θy, t·L)`, which
is evaluated for all samples at once with the vectorized `pcc_transforms` (positions scale
linearly with the length, so they are computed for L = 1 and scaled by t·L).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from control.description import RobotDescription
from control.pcc import pcc_transform, pcc_transforms

Array = NDArray[np.float64]

SHAFT_RADIUS_M = 0.006
"""Radius of the drawn prismatic shaft [m] (not in the description: drawing only)."""
CONNECTOR_RADIUS_SCALE = 1.08
"""Connectors are drawn slightly wider than the segment end they continue."""


class ArmGeometry(NamedTuple):
    """Everything the viewer draws of the arm for one configuration."""

    segment_vertices: NDArray[np.float32]
    """Vertices of the soft segments' tubes (V_s, 3) in the world [m]."""
    rigid_vertices: NDArray[np.float32]
    """Vertices of the shaft and connectors (V_r, 3) in the world [m]."""
    T_world_stage: Array
    """Stage pose (4, 4)."""
    T_world_tip: Array
    """Tip pose (4, 4): end of the last connector."""


def tube_faces(n_rings: int, n_around: int, offset: int = 0) -> NDArray[np.uint32]:
    """Triangles (F, 3) of a capped tube of `n_rings` rings of `n_around` vertices each,
    followed by the two cap centres (first ring's, then last ring's); outward winding."""
    k = np.arange(n_rings - 1)[:, None]
    j = np.arange(n_around)[None, :]
    a = k * n_around + j
    b = (k + 1) * n_around + j
    c = k * n_around + (j + 1) % n_around
    d = (k + 1) * n_around + (j + 1) % n_around
    side = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([b, d, c], -1).reshape(-1, 3)]
    )
    ring = np.arange(n_around)
    nxt = (ring + 1) % n_around
    top_centre = n_rings * n_around
    bottom_centre = top_centre + 1
    last = (n_rings - 1) * n_around
    top = np.stack([np.full(n_around, top_centre), ring, nxt], -1)
    bottom = np.stack([np.full(n_around, bottom_centre), last + nxt, last + ring], -1)
    return (np.concatenate([side, top, bottom]) + offset).astype(np.uint32)


def tube_vertices(R: Array, p: Array, radius: Array, cos_a: Array, sin_a: Array) -> Array:
    """Vertices of a capped tube through frames (R (K, 3, 3), p (K, 3)): rings of `radius`
    (K,) in each frame's x-y plane, then the two cap centres; shape (K·n + 2, 3)."""
    x_axis, y_axis = R[:, :, 0], R[:, :, 1]
    rings = p[:, None, :] + radius[:, None, None] * (
        cos_a[None, :, None] * x_axis[:, None, :] + sin_a[None, :, None] * y_axis[:, None, :]
    )
    return np.concatenate([rings.reshape(-1, 3), p[:1], p[-1:]])


class ArmMesh:
    """Fixed-topology tube meshes of one arm, evaluated for a configuration q.

    Args:
        description: The robot (segment lengths, diameters, connector lengths).
        samples_per_segment: Rings along each segment's arc (≥ 2).
        n_around: Vertices per ring (≥ 3).
    """

    def __init__(
        self, description: RobotDescription, samples_per_segment: int = 20, n_around: int = 16
    ) -> None:
        if samples_per_segment < 2 or n_around < 3:
            raise ValueError("need at least 2 samples per segment and 3 vertices per ring")
        self.description = description
        self.n_around = n_around
        self.samples = samples_per_segment
        angles = np.linspace(0.0, 2.0 * np.pi, n_around, endpoint=False)
        self._cos, self._sin = np.cos(angles), np.sin(angles)
        self._t = np.linspace(0.0, 1.0, samples_per_segment)
        self._radii = [
            0.5 * (s.diameter_base_m + (s.diameter_end_m - s.diameter_base_m) * self._t)
            for s in description.segments
        ]
        per_tube = samples_per_segment * n_around + 2
        self.segment_faces = np.concatenate(
            [
                tube_faces(samples_per_segment, n_around, i * per_tube)
                for i in range(description.n_segments)
            ]
        )
        # Rigid tubes: the shaft (mount → stage), then one connector per segment.
        n_rigid = 1 + description.n_segments
        self.rigid_faces = np.concatenate(
            [tube_faces(2, n_around, i * (2 * n_around + 2)) for i in range(n_rigid)]
        )
        self._rigid_radii = [np.full(2, SHAFT_RADIUS_M)] + [
            np.full(2, 0.5 * CONNECTOR_RADIUS_SCALE * s.diameter_end_m)
            for s in description.segments
        ]

    def geometry(self, q: Array) -> ArmGeometry:
        """Vertices of all tubes and the stage and tip poses at configuration q (nq,)."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.description.nq,) or not np.isfinite(q).all():
            raise ValueError(f"q must be {self.description.nq} finite numbers, got {q}")
        T = np.eye(4)
        T[2, 3] = -q[0]  # extension moves the whole arm down
        T_stage = T.copy()
        segment_parts = []
        rigid_parts = [self._straight(np.eye(4), T_stage, self._rigid_radii[0])]
        connector = np.eye(4)
        for i, seg in enumerate(self.description.segments):
            tx, ty = q[1 + 2 * i], q[2 + 2 * i]
            R_local, p_local = pcc_transforms(self._t * tx, self._t * ty, 1.0)
            p_local *= (self._t * seg.length_m)[:, None]
            R_world = T[:3, :3] @ R_local
            p_world = T[:3, 3] + p_local @ T[:3, :3].T
            segment_parts.append(
                tube_vertices(R_world, p_world, self._radii[i], self._cos, self._sin)
            )
            T_end = T @ pcc_transform(tx, ty, seg.length_m)
            connector[2, 3] = -seg.connector_length_m
            T = T_end @ connector
            rigid_parts.append(self._straight(T_end, T, self._rigid_radii[1 + i]))
        return ArmGeometry(
            np.concatenate(segment_parts).astype(np.float32),
            np.concatenate(rigid_parts).astype(np.float32),
            T_stage,
            T,
        )

    def _straight(self, T_top: Array, T_bottom: Array, radius: Array) -> Array:
        R = np.stack([T_top[:3, :3], T_bottom[:3, :3]])
        p = np.stack([T_top[:3, 3], T_bottom[:3, 3]])
        return tube_vertices(R, p, radius, self._cos, self._sin)
