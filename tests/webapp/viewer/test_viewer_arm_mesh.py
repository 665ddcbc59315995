"""Tube geometry of the arm: closed outward surfaces along the PCC arcs, fixed topology."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from control.description import load_description
from control.kinematics import body_transforms
from control.pcc import pcc_transform
from webapp.viewer.arm_mesh import ArmMesh

DESCRIPTION = load_description()
MESH = ArmMesh(DESCRIPTION, samples_per_segment=12, n_around=10)
CONFIGS = [
    np.zeros(5),
    np.array([0.0, 1e-9, 0.0, 0.0, -1e-9]),
    np.array([0.01, 1e-3, -1e-3, 1e-3, 0.0]),
    np.array([0.05, 0.4, -0.2, -0.7, 0.5]),
    np.array([0.08, -1.5, 0.3, 1.5, 1.0]),
]


def ring_centres(vertices: np.ndarray, segment: int) -> np.ndarray:
    """Centres (K, 3) of the rings of one segment's tube."""
    n, k = MESH.n_around, MESH.samples
    start = segment * (k * n + 2)
    rings = vertices[start : start + k * n].astype(float).reshape(k, n, 3)
    return rings.mean(axis=1)


@pytest.mark.parametrize("q", CONFIGS)
def test_tubes_are_closed_with_outward_normals(q: np.ndarray) -> None:
    """Every tube mesh is watertight, consistently wound and encloses a positive volume."""
    g = MESH.geometry(q)
    for vertices, faces in (
        (g.segment_vertices, MESH.segment_faces),
        (g.rigid_vertices, MESH.rigid_faces),
    ):
        assert np.isfinite(vertices).all()
        mesh = trimesh.Trimesh(vertices.astype(float), faces, process=False)
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert mesh.volume > 0


def test_topology_is_fixed_across_configurations() -> None:
    """Vertex counts do not depend on q, so updates only replace vertex buffers."""
    shapes = {
        (MESH.geometry(q).segment_vertices.shape, MESH.geometry(q).rigid_vertices.shape)
        for q in CONFIGS
    }
    assert len(shapes) == 1
    ((seg_shape, rigid_shape),) = shapes
    assert MESH.segment_faces.max() == seg_shape[0] - 1
    assert MESH.rigid_faces.max() == rigid_shape[0] - 1


@pytest.mark.parametrize("q", CONFIGS)
def test_rings_follow_the_pcc_arc_and_the_tip_matches_kinematics(q: np.ndarray) -> None:
    """Ring centres lie on each segment's arc (scalar pcc_transform at fractions of the
    length); stage and tip poses equal `body_transforms`."""
    g = MESH.geometry(q)
    bodies = body_transforms(DESCRIPTION, q)
    np.testing.assert_allclose(g.T_world_tip, bodies["tip"], atol=1e-12)
    np.testing.assert_allclose(g.T_world_stage, bodies["stage"], atol=1e-12)
    T_base = bodies["stage"]
    for i, seg in enumerate(DESCRIPTION.segments):
        tx, ty = q[1 + 2 * i], q[2 + 2 * i]
        centres = ring_centres(g.segment_vertices, i)
        for t, centre in zip(np.linspace(0, 1, MESH.samples), centres, strict=True):
            expected = (T_base @ pcc_transform(t * tx, t * ty, t * seg.length_m))[:3, 3]
            np.testing.assert_allclose(centre, expected, atol=2e-6)  # float32 vertices
        connector = np.eye(4)
        connector[2, 3] = -seg.connector_length_m
        T_base = T_base @ pcc_transform(tx, ty, seg.length_m) @ connector


def test_rings_are_perpendicular_to_the_arc_with_the_tapered_radius() -> None:
    """Each ring is a circle of the segment's interpolated radius normal to the arc."""
    q = CONFIGS[3]
    g = MESH.geometry(q)
    n, k = MESH.n_around, MESH.samples
    for i, seg in enumerate(DESCRIPTION.segments):
        start = i * (k * n + 2)
        rings = g.segment_vertices[start : start + k * n].astype(float).reshape(k, n, 3)
        centres = rings.mean(axis=1)
        tangent = np.gradient(centres, axis=0)
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        t = np.linspace(0, 1, k)
        radius = 0.5 * (seg.diameter_base_m + (seg.diameter_end_m - seg.diameter_base_m) * t)
        spokes = rings - centres[:, None, :]
        np.testing.assert_allclose(
            np.linalg.norm(spokes, axis=2), radius[:, None] * (np.ones((1, n))), atol=1e-6
        )
        # Central differences along a circular arc are tangent to it exactly at inner rings.
        dots = np.einsum("kni,ki->kn", spokes[1:-1], tangent[1:-1])
        assert np.abs(dots).max() < 1e-6


def test_straight_arm_volume_is_the_frustums() -> None:
    """Straight, the segment tubes enclose the polygonal frustums' volume."""
    g = MESH.geometry(np.zeros(5))
    volume = trimesh.Trimesh(g.segment_vertices.astype(float), MESH.segment_faces).volume
    n = MESH.n_around
    polygon = n * math.sin(2 * math.pi / n) / (2 * math.pi)
    expected = sum(
        math.pi
        * s.length_m
        / 3
        * ((r0 := s.diameter_base_m / 2) ** 2 + r0 * (r1 := s.diameter_end_m / 2) + r1**2)
        for s in DESCRIPTION.segments
    )
    assert volume == pytest.approx(polygon * expected, rel=1e-5)


def test_bad_configuration_is_refused() -> None:
    """A q of the wrong size or with NaN raises ValueError instead of drawing garbage."""
    with pytest.raises(ValueError, match="finite"):
        MESH.geometry(np.zeros(4))
    with pytest.raises(ValueError, match="finite"):
        MESH.geometry(np.array([0.0, np.nan, 0.0, 0.0, 0.0]))
