"""Closed-form forward kinematics of the whole arm: prismatic stage, PCC segments, connectors."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from control.description import RobotDescription
from control.pcc import pcc_transform, pcc_transforms


def body_names(description: RobotDescription) -> list[str]:
    """Mocap body names along the arm: stage, seg1 … seg(n−1), tip."""
    n = description.n_segments
    return ["stage", *[f"seg{i}" for i in range(1, n)], "tip"]


def body_transforms(
    description: RobotDescription, q: NDArray[np.float64]
) -> dict[str, NDArray[np.float64]]:
    """World transforms T_world_body (4, 4) of `mount`, `stage`, each `seg<i>` and `tip`.

    `seg<i>` is the end of segment i's connector; `tip` is the end of the last connector.
    """
    T = np.eye(4)
    out = {"mount": T.copy()}
    T[2, 3] = -float(q[0])  # extension moves the whole arm down
    out["stage"] = T.copy()
    connector = np.eye(4)
    for i, seg in enumerate(description.segments):
        T = T @ pcc_transform(float(q[1 + 2 * i]), float(q[2 + 2 * i]), seg.length_m)
        connector[2, 3] = -seg.connector_length_m
        T = T @ connector
        out[f"seg{i + 1}"] = T.copy()
    out["tip"] = T
    return out


def tip_positions(description: RobotDescription, Q: NDArray[np.float64]) -> NDArray[np.float64]:
    """Tip positions (N, 3) in the world for configurations Q of shape (N, nq), vectorized."""
    Q = np.asarray(Q, dtype=float)
    if Q.ndim != 2 or Q.shape[1] != description.nq:
        raise ValueError(f"Q must have shape (N, {description.nq}), got {Q.shape}")
    n = Q.shape[0]
    R = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    p = np.zeros((n, 3))
    p[:, 2] = -Q[:, 0]
    for i, seg in enumerate(description.segments):
        R_seg, p_seg = pcc_transforms(Q[:, 1 + 2 * i], Q[:, 2 + 2 * i], seg.length_m)
        # End of the connector in the segment's base frame: p_seg + R_seg·(0, 0, −l_c).
        local = p_seg - seg.connector_length_m * R_seg[:, :, 2]
        p += np.matmul(R, local[:, :, None])[:, :, 0]
        R = np.matmul(R, R_seg)
    return p
