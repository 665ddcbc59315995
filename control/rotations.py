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


def shepperd_wxyz(
    r00: float,
    r01: float,
    r02: float,
    r10: float,
    r11: float,
    r12: float,
    r20: float,
    r21: float,
    r22: float,
) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation matrix given by its entries (row by row), of either sign.

    For a rotation the result has norm 1 up to rounding; for any other matrix its norm is off
    (a caller taking matrices from outside checks it), and NaN entries give NaN.

    Shepperd's method on plain floats (a body per call at hundreds of frames a second: numpy's
    per-call cost would be most of the work): the square root is taken of the largest of 4w²,
    4x², 4y², 4z² (each a sum of diagonal entries), so it never divides by a small number.
    """
    tr = r00 + r11 + r22
    # Each branch's root is ≥ 1/2 for finite entries: tr ≥ every diagonal entry means tr ≥ 0;
    # otherwise the branch's sum exceeds 1 (its diagonal entry beats the trace).
    if tr >= r00 and tr >= r11 and tr >= r22:
        w = 0.5 * math.sqrt(1.0 + tr)
        f = 0.25 / w
        return w, (r21 - r12) * f, (r02 - r20) * f, (r10 - r01) * f
    if r00 >= r11 and r00 >= r22:
        x = 0.5 * math.sqrt(1.0 + r00 - r11 - r22)
        f = 0.25 / x
        return (r21 - r12) * f, x, (r01 + r10) * f, (r02 + r20) * f
    if r11 >= r22:
        y = 0.5 * math.sqrt(1.0 - r00 + r11 - r22)
        f = 0.25 / y
        return (r02 - r20) * f, (r01 + r10) * f, y, (r12 + r21) * f
    z = 0.5 * math.sqrt(1.0 - r00 - r11 + r22)
    f = 0.25 / z
    return (r10 - r01) * f, (r02 + r20) * f, (r12 + r21) * f, z


def quat_of_rotation_vector(x: float, y: float, z: float) -> tuple[float, float, float, float]:
    """Unit quaternion (cos θ/2, sin θ/2 · ω/θ) of the rotation vector ω = (x, y, z) [rad]."""
    theta = math.sqrt(x * x + y * y + z * z)
    # sin(θ/2)/θ → 1/2 as θ → 0 (its series to O(θ²) is exact in doubles below 1e-4).
    k = math.sin(0.5 * theta) / theta if theta > 1e-4 else 0.5 - theta * theta / 48.0
    return math.cos(0.5 * theta), k * x, k * y, k * z


def quat_product(
    a: tuple[float, float, float, float], b: tuple[float, float, float, float]
) -> tuple[float, float, float, float]:
    """The Hamilton product a ⊗ b of quaternions (w, x, y, z): the rotation b, then a."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return (
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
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
