"""Rotation helpers: quaternions (wxyz) and the SO(3) exponential and logarithm."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def quat_from_matrix(R: Array) -> Array:
    """Unit quaternion (w, x, y, z), w ≥ 0, of a rotation matrix (Shepperd's method)."""
    m = np.asarray(R, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array(
            [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        )
    else:
        i = int(np.argmax([m[0, 0], m[1, 1], m[2, 2]]))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + m[i, i] - m[j, j] - m[k, k], 1e-300))
        q = np.empty(4)
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quats_from_matrices(R: Array) -> Array:
    """`quat_from_matrix` of each of (n, 3, 3) rotations at once: (n, 4), w ≥ 0.

    Shepperd's four candidates are the rows of one symmetric matrix, K = 4 q qᵀ built from
    sums and differences of R's entries; the row of K's largest diagonal entry, divided by the
    square root of that entry, is q (up to sign), so no branch divides by a small number.
    """
    m = np.asarray(R, dtype=float)
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    a, b, c = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    d, e, f = m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1]
    K = np.empty((m.shape[0], 4, 4))
    K[:, 0] = np.stack([1.0 + m00 + m11 + m22, a, b, c], axis=1)
    K[:, 1] = np.stack([a, 1.0 + m00 - m11 - m22, d, e], axis=1)
    K[:, 2] = np.stack([b, d, 1.0 - m00 + m11 - m22, f], axis=1)
    K[:, 3] = np.stack([c, e, f, 1.0 - m00 - m11 + m22], axis=1)
    rows = np.arange(m.shape[0])
    i = np.argmax(K[:, [0, 1, 2, 3], [0, 1, 2, 3]], axis=1)
    q = K[rows, i]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q * np.where(q[:, :1] < 0.0, -1.0, 1.0)


def quats_from_rotation_vectors(omega: Array) -> Array:
    """Unit quaternions (n, 4) of (n, 3) rotation vectors ω [rad]: (cos θ/2, sin θ/2 · ω/θ)."""
    w = np.asarray(omega, dtype=float)
    theta = np.linalg.norm(w, axis=1)
    half = 0.5 * theta
    # sin(θ/2)/θ → 1/2 as θ → 0 (its series to O(θ²) is exact in doubles below 1e-4).
    k = np.where(
        theta > 1e-4, np.sin(half) / np.where(theta > 1e-4, theta, 1.0), 0.5 - theta**2 / 48.0
    )
    return np.concatenate([np.cos(half)[:, None], k[:, None] * w], axis=1)


def quat_products(a: Array, b: Array) -> Array:
    """Hamilton products a ⊗ b of (n, 4) quaternions (w, x, y, z): the rotation b, then a."""
    w1, x1, y1, z1 = np.asarray(a, dtype=float).T
    w2, x2, y2, z2 = np.asarray(b, dtype=float).T
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=1,
    )


def matrix_from_quat(wxyz: Array) -> Array:
    """Rotation matrix of a quaternion (w, x, y, z); normalizes it first."""
    w, x, y, z = np.asarray(wxyz, dtype=float) / np.linalg.norm(wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def exp_so3(omega: Array) -> Array:
    """exp([ω]×): rotation by the rotation vector ω [rad]."""
    w = np.asarray(omega, dtype=float)
    theta = float(np.linalg.norm(w))
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-8:
        return np.eye(3) + W + 0.5 * W @ W
    return np.eye(3) + math.sin(theta) / theta * W + (1.0 - math.cos(theta)) / theta**2 * (W @ W)


def log_so3(R: Array) -> Array:
    """Rotation vector ω with exp([ω]×) = R, |ω| ≤ π [rad].

    θ = atan2(|v|/2, cos θ) with v the antisymmetric part (2 sin θ · axis) is accurate at
    every angle; θ = acos(cos θ) with sin θ = sin(acos(·)) is not near π, where a rounding
    of cos θ moves π − θ, and so sin θ, by a large relative amount. Beyond π/2 the axis is
    read off the symmetric part, a aᵀ = (S − cos θ I)/(1 − cos θ), which stays well
    conditioned up to π, with its sign taken from v.
    """
    m = np.asarray(R, dtype=float)
    cos_theta = 0.5 * (m[0, 0] + m[1, 1] + m[2, 2] - 1.0)
    v = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    sin_theta = 0.5 * float(np.linalg.norm(v))
    theta = math.atan2(sin_theta, cos_theta)
    if cos_theta >= 0.0:
        if sin_theta < 1e-6:
            return 0.5 * (1.0 + theta * theta / 6.0) * v  # θ/(2 sin θ) to O(θ⁴)
        return theta / (2.0 * sin_theta) * v
    S = 0.5 * (m + m.T)
    B = (S - cos_theta * np.eye(3)) / (1.0 - cos_theta)  # a aᵀ
    i = int(np.argmax(np.diag(B)))
    axis = B[:, i] / math.sqrt(max(B[i, i], 1e-300))
    if axis @ v < 0.0:
        axis = -axis
    return theta * axis / np.linalg.norm(axis)
