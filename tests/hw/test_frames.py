"""Frames in the mount frame: a mount anywhere in the capture volume, turned about the vertical,
gives the same poses (and so the same q) as a mount at the origin."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control.description import load_description
from control.estimator import configuration_from_bodies
from control.model import load_robot
from control.rotations import matrix_from_quat, quat_from_matrix
from hw.frames import frame_bodies, in_mount_frame
from hw.messages import MocapBody, MocapFrame

ROBOT = load_robot()
DESCRIPTION = load_description()


def _frame(T_capture_mount: np.ndarray, q: np.ndarray) -> MocapFrame:
    """The arm's bodies at q as a capture system with the mount at T_capture_mount sees them."""
    bodies = []
    for name, T_mount_body in ROBOT.body_poses(q).items():
        T = T_capture_mount @ T_mount_body
        bodies.append(
            MocapBody(
                name=name,
                position_m=T[:3, 3].tolist(),
                wxyz=quat_from_matrix(T[:3, :3]).tolist(),
                valid=True,
            )
        )
    return MocapFrame(seq=1, t_ns=1, bodies=bodies)


def _yaw(yaw_rad: float, p_m: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = p_m
    return T


Q = np.array([0.03, 0.2, -0.1, -0.15, 0.25])


@settings(max_examples=50, deadline=None)
@given(
    yaw=st.floats(-math.pi, math.pi),
    p=st.tuples(*[st.floats(-3.0, 3.0)] * 3),
)
def test_poses_relative_to_the_mount_do_not_depend_on_where_it_stands(
    yaw: float, p: tuple[float, float, float]
) -> None:
    """Each body's pose in the mount frame is the one at the origin, within 1e-9 m / 1e-9."""
    moved = in_mount_frame(_frame(_yaw(yaw, p), Q))
    for got, want in zip(moved.bodies, _frame(np.eye(4), Q).bodies, strict=True):
        assert got.name == want.name and got.valid
        np.testing.assert_allclose(got.position_m, want.position_m, atol=1e-9)
        np.testing.assert_allclose(
            matrix_from_quat(np.array(got.wxyz)), matrix_from_quat(np.array(want.wxyz)), atol=1e-9
        )


def test_the_estimator_recovers_q_from_a_turned_and_shifted_mount() -> None:
    """q from a mount at (1.2, −0.4, 1.5) m turned by 37° equals the true q within 1e-9."""
    frame = in_mount_frame(_frame(_yaw(math.radians(37.0), (1.2, -0.4, 1.5)), Q))
    q = configuration_from_bodies(DESCRIPTION, frame_bodies(frame))
    np.testing.assert_allclose(q, Q, atol=1e-9)


def test_a_mount_at_the_origin_is_passed_through() -> None:
    """The simulator's frames (mount at the origin, unturned) are returned as they are."""
    frame = _frame(np.eye(4), Q)
    assert in_mount_frame(frame) is frame


@pytest.mark.parametrize("how", ["missing", "invalid"])
def test_without_a_mount_no_body_is_valid(how: str) -> None:
    """A frame whose mount is lost cannot be placed: every body comes out invalid."""
    frame = _frame(_yaw(0.5, (1.0, 0.0, 0.0)), Q)
    bodies = [
        MocapBody(name=b.name, position_m=b.position_m, wxyz=b.wxyz, valid=b.name != "mount")
        for b in frame.bodies
        if how == "invalid" or b.name != "mount"
    ]
    out = in_mount_frame(MocapFrame(seq=2, t_ns=2, bodies=bodies))
    assert [b.name for b in out.bodies] == [b.name for b in bodies]
    assert not any(b.valid for b in out.bodies)


@settings(max_examples=50, deadline=None)
@given(
    wxyz=st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda v: sum(c * c for c in v) > 0.01),
    p=st.tuples(*[st.floats(-3.0, 3.0)] * 3),
)
def test_any_mount_rotation_is_undone(
    wxyz: tuple[float, float, float, float], p: tuple[float, float, float]
) -> None:
    """Not only turns about the vertical: a mount at any pose gives the origin's poses back."""
    T = np.eye(4)
    T[:3, :3] = matrix_from_quat(np.array(wxyz) / np.linalg.norm(wxyz))
    T[:3, 3] = p
    moved = in_mount_frame(_frame(T, Q))
    for got, want in zip(moved.bodies, _frame(np.eye(4), Q).bodies, strict=True):
        np.testing.assert_allclose(got.position_m, want.position_m, atol=1e-9)
        np.testing.assert_allclose(
            matrix_from_quat(np.array(got.wxyz)), matrix_from_quat(np.array(want.wxyz)), atol=1e-9
        )


def test_poses_that_overflow_relative_to_the_mount_are_invalid() -> None:
    """Finite poses 2e308 m apart have no finite pose relative to each other: invalid, finite."""
    mount = MocapBody(
        name="mount", position_m=[-1e308, 0.0, 0.0], wxyz=[0.0, 1.0, 0.0, 0.0], valid=True
    )
    tip = MocapBody(name="tip", position_m=[1e308, 0.0, 0.0], wxyz=[1.0, 0.0, 0.0, 0.0], valid=True)
    out = in_mount_frame(MocapFrame(seq=1, t_ns=1, bodies=[mount, tip]))
    assert not out.bodies[1].valid
    assert all(math.isfinite(v) for v in out.bodies[1].position_m + out.bodies[1].wxyz)
