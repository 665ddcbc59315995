"""Mocap bodies → q, q̇ (control/estimator.py): exact recovery from frames the model
synthesizes, sign conventions, refusal of bad or stale frames, and the alpha-beta velocity."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control.estimator import (
    AlphaBetaFilter,
    Body,
    Estimator,
    EstimatorError,
    configuration_from_bodies,
)
from control.model import Robot
from control.rotations import exp_so3, quat_from_matrix

Bodies = dict[str, Body]


def bodies_of(robot: Robot, q: np.ndarray) -> Bodies:
    """The frame an ideal mocap would see at q: T_world_body of the model as Body tuples."""
    return {
        name: Body(T[:3, 3].tolist(), quat_from_matrix(T[:3, :3]).tolist(), True)
        for name, T in robot.body_poses(np.asarray(q, dtype=float)).items()
    }


def q_of(theta1: float, phi1: float, theta2: float, phi2: float, q_p: float) -> np.ndarray:
    return np.array(
        [
            q_p,
            theta1 * math.cos(phi1),
            theta1 * math.sin(phi1),
            theta2 * math.cos(phi2),
            theta2 * math.sin(phi2),
        ]
    )


@pytest.mark.parametrize("theta", [0.0, 1e-9, 1e-3])
@pytest.mark.parametrize("phi", [0.0, math.pi / 2, 2.0, -2.7])
def test_small_bends_are_recovered(robot: Robot, theta: float, phi: float) -> None:
    """Near θ = 0 (0, 1e-9, 1e-3) q comes back to 1e-12: the log map is smooth there."""
    q = q_of(theta, phi, theta, phi + 0.7, 0.03)
    q_hat = configuration_from_bodies(robot.description, bodies_of(robot, q))
    np.testing.assert_allclose(q_hat, q, rtol=0, atol=1e-12)


@settings(max_examples=150, deadline=None)
@given(
    q_p=st.floats(0.0, 0.08),
    theta1=st.floats(0.0, 3.0),
    theta2=st.floats(0.0, 3.0),
    phi1=st.floats(-math.pi, math.pi),
    phi2=st.floats(-math.pi, math.pi),
)
def test_random_configurations_are_recovered(
    robot: Robot, q_p: float, theta1: float, theta2: float, phi1: float, phi2: float
) -> None:
    """Any q with bends below π is recovered to 1e-6 from the model's own body poses."""
    q = q_of(theta1, phi1, theta2, phi2, q_p)
    q_hat = configuration_from_bodies(robot.description, bodies_of(robot, q))
    np.testing.assert_allclose(q_hat, q, rtol=0, atol=1e-6)


def _level_frame(R_seg1: np.ndarray, drop_m: float = 0.0) -> Bodies:
    """Hand-made frame (not from the model): stage `drop_m` below the mount, segment 1 ending
    with orientation R_seg1, segment 2 straight after it."""
    ident = [1.0, 0.0, 0.0, 0.0]
    wxyz = quat_from_matrix(R_seg1).tolist()
    return {
        "mount": Body([0.0, 0.0, 0.0], ident, True),
        "stage": Body([0.0, 0.0, -drop_m], ident, True),
        "seg1": Body([0.0, 0.0, -0.2], wxyz, True),
        "tip": Body([0.0, 0.0, -0.35], wxyz, True),
    }


def test_sign_conventions(robot: Robot) -> None:
    """Tilting a segment's end toward +x reads as θx > 0, toward +y as θy > 0; a stage
    below the mount is a positive q_p."""
    a = 0.4
    # R_y(−a) turns the body's −z toward +x; R_x(+a) turns it toward +y.
    toward_x = configuration_from_bodies(
        robot.description, _level_frame(exp_so3(np.array([0.0, -a, 0.0])), 0.05)
    )
    np.testing.assert_allclose(toward_x, [0.05, a, 0.0, 0.0, 0.0], atol=1e-12)
    toward_y = configuration_from_bodies(
        robot.description, _level_frame(exp_so3(np.array([a, 0.0, 0.0])))
    )
    np.testing.assert_allclose(toward_y, [0.0, 0.0, a, 0.0, 0.0], atol=1e-12)
    # The model agrees: a positive θx puts the tip at +x, a positive θy at +y.
    assert robot.tip_pose(np.array([0.0, 0.3, 0.0, 0.0, 0.0]))[0, 3] > 0.01
    assert robot.tip_pose(np.array([0.0, 0.0, 0.3, 0.0, 0.0]))[1, 3] > 0.01


def test_extra_scene_bodies_are_ignored(robot: Robot) -> None:
    """Scene objects in the frame do not change q."""
    q = q_of(0.5, 1.0, 0.8, -2.0, 0.04)
    bodies = bodies_of(robot, q)
    bodies["object"] = Body([0.1, 0.0, -0.36], [1.0, 0.0, 0.0, 0.0], True)
    bodies["tape_roll_1"] = Body([float("nan")] * 3, [0.0] * 4, False)
    np.testing.assert_allclose(configuration_from_bodies(robot.description, bodies), q, atol=1e-9)


def _drop(name: str) -> Callable[[Bodies], None]:
    return lambda b: b.pop(name)


def _set(name: str, **fields: object) -> Callable[[Bodies], None]:
    def corrupt(b: Bodies) -> None:
        b[name] = b[name]._replace(**fields)

    return corrupt


CORRUPTIONS = {
    "missing_seg1": _drop("seg1"),
    "missing_mount": _drop("mount"),
    "tip_not_valid": _set("tip", valid=False),
    "nan_position": _set("stage", position_m=[0.0, float("nan"), -0.03]),
    "inf_quaternion": _set("seg1", wxyz=[float("inf"), 0.0, 0.0, 0.0]),
    "zero_quaternion": _set("seg1", wxyz=[0.0, 0.0, 0.0, 0.0]),
    "quaternion_norm_2": _set("tip", wxyz=[2.0, 0.0, 0.0, 0.0]),
    "short_position": _set("tip", position_m=[0.0, 0.0]),
    "long_quaternion": _set("stage", wxyz=[1.0, 0.0, 0.0, 0.0, 0.0]),
    "text_in_position": _set("seg1", position_m=[0.0, "x", 0.0]),
    "none_quaternion": _set("tip", wxyz=None),
    "overflowing_position": _set("stage", position_m=[1e308, 1e308, 0.0]),
}


@pytest.mark.parametrize("corrupt", list(CORRUPTIONS.values()), ids=list(CORRUPTIONS))
def test_bad_bodies_raise(robot: Robot, corrupt: Callable[[Bodies], None]) -> None:
    """A missing, occluded, non-finite or non-unit body raises EstimatorError."""
    bodies = bodies_of(robot, q_of(0.3, 0.1, 0.2, 0.5, 0.02))
    corrupt(bodies)
    with pytest.raises(EstimatorError):
        configuration_from_bodies(robot.description, bodies)


@pytest.mark.parametrize("corrupt", list(CORRUPTIONS.values()), ids=list(CORRUPTIONS))
def test_bad_frame_is_refused_and_counted(robot: Robot, corrupt: Callable[[Bodies], None]) -> None:
    """A bad frame returns None, counts in `rejected`, sets `last_error` and keeps the
    previous estimate; the next good frame is used normally."""
    est = Estimator(robot.description)
    q1 = q_of(0.3, 0.1, 0.2, 0.5, 0.02)
    first = est.update(1, 1_000_000_000, bodies_of(robot, q1))
    assert first is not None
    bad = bodies_of(robot, q_of(0.9, 2.0, 0.9, 2.0, 0.06))
    corrupt(bad)
    assert est.update(2, 1_005_000_000, bad) is None
    assert est.rejected == 1
    assert est.last_error
    assert est.estimate is first
    q3 = q_of(0.31, 0.1, 0.2, 0.5, 0.02)
    third = est.update(3, 1_010_000_000, bodies_of(robot, q3))
    assert third is not None and third.seq == 3
    np.testing.assert_allclose(third.q, q3, atol=1e-9)
    assert est.rejected == 1 and est.last_error is None


@pytest.mark.parametrize(
    ("seq", "t_ns"),
    [(5, 1_010_000_000), (4, 1_010_000_000), (6, 1_000_000_000), (6, 999_000_000)],
    ids=["repeated_seq", "older_seq", "repeated_t", "older_t"],
)
def test_stale_frames_are_refused(robot: Robot, seq: int, t_ns: int) -> None:
    """A frame whose seq or t_ns is not newer than the last one is refused and counted."""
    est = Estimator(robot.description)
    first = est.update(5, 1_000_000_000, bodies_of(robot, q_of(0.2, 0.0, 0.1, 1.0, 0.01)))
    assert first is not None
    assert est.update(seq, t_ns, bodies_of(robot, q_of(0.5, 1.0, 0.5, 1.0, 0.05))) is None
    assert est.rejected == 1
    assert est.estimate is first


def test_measured_tip_is_the_tip_body(robot: Robot) -> None:
    """The estimate's tip position is the `tip` body's position (no lag, no model)."""
    q = q_of(0.7, 0.4, 1.1, -1.0, 0.05)
    bodies = bodies_of(robot, q)
    e = Estimator(robot.description).update(0, 1, bodies)
    assert e is not None
    np.testing.assert_array_equal(e.p_world_tip, bodies["tip"].position_m)


RATE = np.array([0.01, 0.2, -0.1, 0.3, 0.05])
"""True constant rate of the ramp [m/s, rad/s …]."""
Q0 = np.array([0.01, 0.1, 0.2, -0.3, 0.1])


def _ramp(est: Estimator, robot: Robot, t0_s: float, seconds: float, seq0: int, hz: float = 200):
    """Feed frames of q(t) = Q0 + RATE·t at `hz`; returns the last estimate and next seq."""
    out = None
    n = round(seconds * hz)
    for k in range(n):
        t = t0_s + k / hz
        out = est.update(seq0 + k, round(t * 1e9), bodies_of(robot, Q0 + RATE * t))
        assert out is not None
        np.testing.assert_allclose(out.q, Q0 + RATE * t, atol=1e-9)  # positions: no lag
    return out, seq0 + n


def test_velocity_converges_to_a_ramps_rate(robot: Robot) -> None:
    """On a ramp in q the filtered velocity converges to the true rate (within 2 %)."""
    est = Estimator(robot.description, rate_hz=200.0)
    last, _ = _ramp(est, robot, 0.0, 1.0, 0)
    np.testing.assert_allclose(last.q_dot, RATE, rtol=0.02)


def test_short_gap_keeps_and_long_gap_resets_the_velocity(robot: Robot) -> None:
    """A gap under 0.25 s keeps the rate; after one over 0.25 s the velocity restarts at 0
    and converges again."""
    est = Estimator(robot.description, rate_hz=200.0)
    _, seq = _ramp(est, robot, 0.0, 1.0, 0)
    t = 1.0 + 0.2  # 0.205 s since the last frame
    kept = est.update(seq, round(t * 1e9), bodies_of(robot, Q0 + RATE * t))
    assert kept is not None
    np.testing.assert_allclose(kept.q_dot, RATE, rtol=0.02)
    t += 0.3
    reset = est.update(seq + 1, round(t * 1e9), bodies_of(robot, Q0 + RATE * t))
    assert reset is not None
    np.testing.assert_array_equal(reset.q_dot, np.zeros(5))
    np.testing.assert_allclose(reset.q, Q0 + RATE * t, atol=1e-9)
    again, _ = _ramp(est, robot, t + 0.005, 1.0, seq + 2)
    np.testing.assert_allclose(again.q_dot, RATE, rtol=0.02)


def test_alpha_beta_filter_gains_and_steady_state() -> None:
    """Tuned gains lie in (0, 1); a constant input ends at zero velocity, a ramp at its slope."""
    f = AlphaBetaFilter.tuned(8.0, 200.0)
    assert 0.0 < f.beta < f.alpha < 1.0
    for _ in range(400):
        x, v = f.update(np.array([0.3]), 0.005)
    assert abs(v[0]) < 1e-9 and x[0] == pytest.approx(0.3, abs=1e-12)
    g = AlphaBetaFilter.tuned(8.0, 200.0)
    for k in range(400):
        x, v = g.update(np.array([2.0 * k * 0.005]), 0.005)
    assert v[0] == pytest.approx(2.0, rel=1e-6)
