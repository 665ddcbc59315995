"""Vectorized forward kinematics and whole-arm frame conventions (control/kinematics.py)."""

from __future__ import annotations

import numpy as np
import pytest
from sopra_control_helpers import random_q, small_bend_qs

from control.model import Robot
from control.pcc import pcc_transform


def test_tip_positions_equal_tip_pose_rows(arm: Robot, rng: np.random.Generator) -> None:
    """tip_positions(Q) equals tip_pose(q)[:3, 3] row by row (200 random q, and near straight)."""
    Q = np.vstack([random_q(arm, rng, 200), *small_bend_qs(arm)])
    P = arm.tip_positions(Q)
    assert P.shape == (Q.shape[0], 3)
    expected = np.array([arm.tip_pose(q)[:3, 3] for q in Q])
    np.testing.assert_allclose(P, expected, rtol=0, atol=1e-14)


def test_tip_positions_accepts_lists_and_empty_batches(arm: Robot) -> None:
    """A nested list works like an array, and an empty (0, nq) batch gives (0, 3)."""
    q = np.zeros(arm.nq)
    q[1] = 0.3
    np.testing.assert_allclose(arm.tip_positions([q.tolist()]), arm.tip_positions(q[None]))
    assert arm.tip_positions(np.zeros((0, arm.nq))).shape == (0, 3)


def test_tip_positions_rejects_wrong_shapes(arm: Robot) -> None:
    """tip_positions raises ValueError for a 1-D q, a wrong column count or a 3-D batch."""
    nq = arm.nq
    for bad in (np.zeros(nq), np.zeros((4, nq + 1)), np.zeros((4, nq - 1)), np.zeros((2, 3, nq))):
        with pytest.raises(ValueError, match=str(nq)):
            arm.tip_positions(bad)


def test_straight_tip_hangs_below_stage(arm: Robot) -> None:
    """Straight arm: tip at depth q_p + Σ(segment + connector lengths), orientation identity."""
    q = np.zeros(arm.nq)
    q[0] = 0.05
    total = sum(s.length_m + s.connector_length_m for s in arm.description.segments)
    T = arm.tip_pose(q)
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, -0.05 - total], atol=1e-15)
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-15)


def test_extension_translates_every_body_down(arm: Robot, rng: np.random.Generator) -> None:
    """Extending q_p by a moves every body by a along world −z and leaves orientations alone."""
    for q in random_q(arm, rng, 5):
        q[0] = 0.01
        moved = q.copy()
        moved[0] += 0.03
        before, after = arm.body_poses(q), arm.body_poses(moved)
        assert set(before) == {"mount", "stage", "tip"} | {
            f"seg{i}" for i in range(1, arm.description.n_segments + 1)
        }
        np.testing.assert_array_equal(after["mount"], np.eye(4))
        for name in before:
            if name == "mount":
                continue
            np.testing.assert_allclose(after[name][:3, :3], before[name][:3, :3], atol=1e-15)
            np.testing.assert_allclose(
                after[name][:3, 3] - before[name][:3, 3], [0.0, 0.0, -0.03], atol=1e-15
            )


def test_first_segment_bends_toward_positive_axes(arm: Robot) -> None:
    """With the arm straight, +θx of segment 1 moves the tip toward +x, +θy toward +y."""
    for col, axis in ((1, 0), (2, 1)):
        q = np.zeros(arm.nq)
        q[col] = 0.2
        tip = arm.tip_pose(q)[:3, 3]
        assert tip[axis] > 0.01
        assert abs(tip[1 - axis]) < 1e-15


def test_later_segment_bends_in_its_own_body_frame(arm: Robot) -> None:
    """A segment's bending vector is expressed in its base frame (the previous connector's end)."""
    n = arm.description.n_segments
    if n < 2:
        pytest.skip("needs two segments")
    q = np.zeros(arm.nq)
    q[1], q[3] = 0.5, 0.3  # bend 1 about body y, then bend 2 in its own body x
    poses = arm.body_poses(q)
    T_base = poses["seg1"]
    T_end = poses["seg2"]
    local = np.linalg.inv(T_base) @ T_end
    seg = arm.description.segments[1]
    connector = np.eye(4)
    connector[2, 3] = -seg.connector_length_m
    np.testing.assert_allclose(
        local, pcc_transform(q[3], q[4], seg.length_m) @ connector, atol=1e-14
    )
    assert local[0, 3] > 0.0 and abs(local[1, 3]) < 1e-15
