"""Quaternions (wxyz) and the SO(3) exponential and logarithm (control/rotations.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control.rotations import (
    exp_so3,
    log_so3,
    matrix_from_quat,
    quat_from_matrix,
    quat_of_rotation_vector,
    quat_product,
    shepperd_wxyz,
)

component = st.floats(-1.0, 1.0)


def _axis(x: float, y: float, z: float) -> np.ndarray | None:
    v = np.array([x, y, z])
    n = np.linalg.norm(v)
    return None if n < 1e-3 else v / n


def _rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix by Rodrigues' formula, written independently of rotations.py."""
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


@settings(max_examples=300, deadline=None)
@given(w=component, x=component, y=component, z=component)
def test_quaternion_round_trip(w: float, x: float, y: float, z: float) -> None:
    """matrix → quaternion → matrix is the identity; the quaternion is unit with w ≥ 0 and
    equals ±(the one it came from)."""
    q = np.array([w, x, y, z])
    n = np.linalg.norm(q)
    if n < 1e-3:
        return
    q /= n
    R = matrix_from_quat(q)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    back = quat_from_matrix(R)
    assert np.linalg.norm(back) == pytest.approx(1.0, abs=1e-12)
    assert back[0] >= 0.0
    assert min(np.abs(back - q).max(), np.abs(back + q).max()) < 1e-9
    np.testing.assert_allclose(matrix_from_quat(back), R, atol=1e-12)


@pytest.mark.parametrize(
    "axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (0.2, -0.9, 0.4)], ids=str
)
@pytest.mark.parametrize("angle", [math.pi, math.pi - 1e-9, 3.0, 2.5])
def test_quaternion_of_large_rotations(axis: tuple[float, ...], angle: float) -> None:
    """Rotations near π (trace ≤ 0, every branch of Shepperd's method) round-trip."""
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    R = _rodrigues(a, angle)
    np.testing.assert_allclose(matrix_from_quat(quat_from_matrix(R)), R, atol=1e-12)


def test_quaternion_convention_is_wxyz() -> None:
    """A rotation by θ about z is (cos θ/2, 0, 0, sin θ/2)."""
    R = _rodrigues(np.array([0.0, 0.0, 1.0]), 0.6)
    np.testing.assert_allclose(quat_from_matrix(R), [math.cos(0.3), 0, 0, math.sin(0.3)])
    np.testing.assert_array_equal(quat_from_matrix(np.eye(3)), [1.0, 0.0, 0.0, 0.0])


@settings(max_examples=300, deadline=None)
@given(x=component, y=component, z=component, angle=st.floats(0.0, math.pi - 1e-6))
def test_exp_matches_rodrigues_and_log_inverts_it(
    x: float, y: float, z: float, angle: float
) -> None:
    """exp_so3(θa) is Rodrigues' rotation and log_so3 gives θa back (|θ| < π)."""
    a = _axis(x, y, z)
    if a is None:
        return
    w = angle * a
    R = exp_so3(w)
    np.testing.assert_allclose(R, _rodrigues(a, angle), atol=1e-12)
    np.testing.assert_allclose(log_so3(R), w, atol=1e-9)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-9, 1e-7, 1e-6, 1e-5, 1e-3])
def test_exp_and_log_are_smooth_at_zero(angle: float) -> None:
    """At and near the identity exp and log are exact to rounding (series branch)."""
    w = angle * np.array([0.6, -0.8, 0.0])
    R = exp_so3(w)
    np.testing.assert_allclose(R, _rodrigues(np.array([0.6, -0.8, 0.0]), angle), atol=1e-15)
    np.testing.assert_allclose(log_so3(R), w, rtol=1e-9, atol=1e-18)


@pytest.mark.parametrize(
    "axis", [(1, 0, 0), (0, -1, 0), (0, 0, 1), (1, -1, 0), (-0.3, 0.5, 0.8)], ids=str
)
@pytest.mark.parametrize("delta", [0.0, 1e-9, 1e-7, 1.1e-6, 1e-5, 1e-4])
def test_log_near_pi_gives_a_valid_rotation_vector(axis: tuple[float, ...], delta: float) -> None:
    """Near θ = π (δ = π − θ down to 0) the logarithm returns a vector of norm θ whose exp is
    R, to 1e-6."""
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    R = _rodrigues(a, math.pi - delta)
    w = log_so3(R)
    assert np.linalg.norm(w) == pytest.approx(math.pi - delta, abs=1e-6)
    np.testing.assert_allclose(exp_so3(w), R, atol=1e-6)


def _same_rotation(a: np.ndarray, b: np.ndarray) -> float:
    """Largest difference between two quaternions up to their sign."""
    return float(min(abs(a - b).max(), abs(a + b).max()))


EDGE_VECTORS = np.array(
    [
        [0.0, 0.0, 0.0],
        [1e-9, 0.0, 0.0],
        [3e-5, -1e-5, 2e-5],  # below the series' switch
        [2e-4, 0.0, 0.0],  # above it
        [math.pi, 0.0, 0.0],  # half-turns: Shepperd's x, y, z branches
        [0.0, math.pi, 0.0],
        [0.0, 0.0, math.pi],
        [2.0, -1.5, 0.7],
    ]
)


def test_float_helpers_match_the_matrix_ones() -> None:
    """Shepperd on plain floats, the rotation vector's quaternion and the Hamilton product
    agree with `quat_from_matrix` and `exp_so3` on random rotations and on the edges (tiny
    angles, half-turns); a matrix that is no rotation gives a norm far from 1."""
    rng = np.random.default_rng(7)
    omega = np.vstack([rng.normal(size=(300, 3)) * 1.5, EDGE_VECTORS])
    turns = rng.permutation(omega)
    for w, t in zip(omega, turns, strict=True):
        R = exp_so3(w)
        q = np.array(shepperd_wxyz(*R.ravel().tolist()))
        assert abs(np.linalg.norm(q) - 1.0) < 1e-14
        assert _same_rotation(q, quat_from_matrix(R)) < 1e-14
        assert _same_rotation(np.array(quat_of_rotation_vector(*w)), q) < 1e-14
        product = np.array(quat_product(quat_of_rotation_vector(*t), tuple(q)))
        assert _same_rotation(product, quat_from_matrix(exp_so3(t) @ R)) < 1e-13
    for not_rotation in (np.zeros((3, 3)), -np.eye(3), 2.0 * np.eye(3)):
        q = shepperd_wxyz(*not_rotation.ravel().tolist())
        assert abs(np.linalg.norm(q) - 1.0) > 0.1, not_rotation
