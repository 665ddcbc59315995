"""The task-space controller on the model alone (control/controller.py): its 3×3 helpers, the
inverse-dynamics and task-space identities of eqs. 5–8, the locked prismatic joint and the
saturations. Closed-loop behaviour against the simulated plant: tests/webapp/test_lockstep.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from control.controller import (
    Controller,
    Gains,
    Reference,
    _integrate,
    inverse3,
    smallest_eigenvalue_sym3,
)
from control.model import Robot

entry = st.floats(-10.0, 10.0)


def _sym(a: list[float]) -> np.ndarray:
    return np.array([[a[0], a[1], a[2]], [a[1], a[3], a[4]], [a[2], a[4], a[5]]])


@settings(max_examples=500, deadline=None)
@given(a=st.lists(entry, min_size=6, max_size=6))
def test_smallest_eigenvalue_matches_numpy(a: list[float]) -> None:
    """The closed form equals numpy's smallest eigenvalue to 1e-7 of the spectral radius
    (the trigonometric method loses half the digits only at repeated eigenvalues).

    Two LAPACK routines serve as oracles, and the closed form must match at least one.
    `eigvalsh` alone is wrong by 1e-6 on entries near 1e-143: a CI run found
    [[ε, 1, 2], [1, ε, 0], [2, 0, 0]], whose smallest eigenvalue is −√5, which the closed form
    and the general `eigvals` give."""
    M = _sym(a)
    got = smallest_eigenvalue_sym3(M)
    symmetric = np.linalg.eigvalsh(M)
    general = float(np.linalg.eigvals(M).real.min())
    tol = 1e-7 * max(1.0, float(np.abs(symmetric).max()))
    assert abs(got - symmetric[0]) <= tol or abs(got - general) <= tol, (got, symmetric, general)


def test_smallest_eigenvalue_where_eigvalsh_is_off() -> None:
    """The CI example: tiny diagonal entries, smallest eigenvalue −√5."""
    e = 1.195604359225624e-143
    M = np.array([[e, 1.0, 2.0], [1.0, e, 0.0], [2.0, 0.0, 0.0]])
    assert smallest_eigenvalue_sym3(M) == pytest.approx(-math.sqrt(5.0), abs=1e-12)


@pytest.mark.parametrize(
    "M",
    [
        np.diag([3.0, -1.0, 2.0]),
        np.eye(3) * 0.25,
        np.eye(3) + 1e-16 * np.ones((3, 3)),
        np.full((3, 3), 1.0),  # eigenvalues 3, 0, 0
        np.diag([1.0, 1.0, 2.0]) + 1e-6 * np.array([[0, 1, 0], [1, 0, 0], [0, 0, 0]]),
        np.zeros((3, 3)),
    ],
    ids=["diagonal", "scalar", "almost_scalar", "rank_one", "nearly_repeated", "zero"],
)
def test_smallest_eigenvalue_special_cases(M: np.ndarray) -> None:
    """Diagonal, scalar, rank-one and nearly repeated matrices give numpy's answer."""
    assert smallest_eigenvalue_sym3(M) == pytest.approx(np.linalg.eigvalsh(M)[0], abs=1e-9)


def test_smallest_eigenvalue_of_tip_jacobian_products(robot: Robot) -> None:
    """On J Jᵀ of the arm (the controller's use) it gives σ_min² to 1e-12 [m²]."""
    rng = np.random.default_rng(7)
    for _ in range(50):
        q = np.concatenate([[rng.uniform(0, 0.08)], rng.uniform(-1.5, 1.5, 4)])
        J = robot.tip_jacobian(q)
        for Jx in (J, J[:, 1:]):
            M = Jx @ Jx.T
            s_min = np.linalg.svd(Jx, compute_uv=False)[-1]
            assert smallest_eigenvalue_sym3(M) == pytest.approx(s_min**2, abs=1e-12)


@settings(max_examples=500, deadline=None)
@given(a=st.lists(entry, min_size=9, max_size=9))
def test_inverse3_matches_numpy(a: list[float]) -> None:
    """inverse3(M)·M = I to 1e-9·cond(M) for every regular matrix."""
    M = np.array(a).reshape(3, 3)
    cond = np.linalg.cond(M)
    if not np.isfinite(cond) or cond > 1e6:
        return
    inv = inverse3(M)
    np.testing.assert_allclose(inv @ M, np.eye(3), atol=1e-9 * cond)
    np.testing.assert_allclose(inv, np.linalg.inv(M), atol=1e-9 * cond * np.abs(inv).max())


def test_inverse3_of_tiny_and_huge_entries() -> None:
    """A CI example, 1.6e-251 times the identity, and its 1e250 mirror: the determinant
    alone would underflow to 0 or overflow to inf; the scaled inverse is exact."""
    for scale in (1.5909518327989493e-251, 1e250):
        np.testing.assert_allclose(inverse3(np.eye(3) * scale), np.eye(3) / scale)


# --- the controller on the model -------------------------------------------------------------


def accel_of(robot: Robot, q: np.ndarray, q_dot: np.ndarray, pressure: np.ndarray) -> np.ndarray:
    """q̈ of the model under channel pressures: B q̈ = A p − e − K q − D q̇ − c − g (eq. 4)."""
    d = robot.dynamics(q, q_dot)
    return np.linalg.solve(d.B, d.A @ pressure - d.e - d.K @ q - d.D @ q_dot - d.c - d.g)


def task_accel(robot: Robot, q: np.ndarray, q_dot: np.ndarray, q_ddot: np.ndarray) -> np.ndarray:
    up = robot.update(q, q_dot)
    return up.J_tip @ q_ddot + up.Jdot_qdot_tip


def test_at_the_posture_on_target_it_commands_the_holding_pressures(robot: Robot) -> None:
    """At rest at the posture with the target at the tip: q̈_ref = 0, the PAM at the static
    pressure p_s(q_p, 0), piston and chambers vented, and the model does not move."""
    c = Controller(robot)
    q = c.posture.copy()
    out = c.step(q, np.zeros(5), Reference.hold(robot.tip_pose(q)[:3, 3]), 0.005)
    np.testing.assert_allclose(out.q_ddot_ref, 0.0, atol=1e-9)
    assert out.pressure_pa[7] == pytest.approx(robot.pam.static_pressure_pa(q[0], 0.0), rel=1e-9)
    assert out.pressure_pa[6] == 0.0
    np.testing.assert_allclose(out.pressure_pa[:6], 0.0, atol=1e-6)
    np.testing.assert_allclose(accel_of(robot, q, np.zeros(5), out.pressure_pa), 0.0, atol=1e-9)
    assert out.tip_error_m == 0.0 and not out.unreachable


state = st.tuples(
    st.floats(0.01, 0.07),
    st.lists(st.floats(-0.8, 0.8), min_size=4, max_size=4),
    st.lists(st.floats(-0.3, 0.3), min_size=5, max_size=5),
    st.lists(st.floats(-0.01, 0.01), min_size=3, max_size=3),
    st.lists(st.floats(-0.02, 0.02), min_size=3, max_size=3),
)


@settings(max_examples=60, deadline=None)
@given(s=state)
def test_pressures_realize_the_reference_acceleration(robot: Robot, s: tuple) -> None:
    """Unsaturated, the model driven by the commanded pressures accelerates exactly at
    q̈_ref (eq. 8 inverted by the allocation)."""
    q_p, bends, q_dot, offset, v_des = s
    q = np.array([q_p, *bends])
    q_dot = np.array(q_dot) * np.array([0.1, 1, 1, 1, 1])
    x = robot.tip_pose(q)[:3, 3]
    ref = Reference(x + np.array(offset), np.array(v_des), np.zeros(3))
    out = Controller(robot).step(q, q_dot, ref, 0.005)
    assume(not out.allocation.saturated)
    np.testing.assert_allclose(
        accel_of(robot, q, q_dot, out.pressure_pa), out.q_ddot_ref, rtol=1e-7, atol=1e-7
    )


@settings(max_examples=60, deadline=None)
@given(s=state)
def test_task_acceleration_follows_eq5(robot: Robot, s: tuple) -> None:
    """With the prismatic joint free (no singularity, no damping) J q̈_ref + J̇q̇ equals
    ẍ_des + k_p e + k_d (ẋ_des − ẋ) whatever the nullspace term does."""
    q_p, bends, q_dot, offset, v_des = s
    q = np.array([q_p, *bends])
    q_dot = np.array(q_dot) * np.array([0.1, 1, 1, 1, 1])
    up = robot.update(q, q_dot)
    # Outside the damped region (eq. 6 holds only approximately there).
    assume(np.linalg.svd(up.J_tip, compute_uv=False)[-1] >= Gains().singular_m)
    x = up.T_world_tip[:3, 3]
    a_des = np.array([0.1, -0.2, 0.05])
    ref = Reference(x + np.array(offset), np.array(v_des), a_des)
    g = Gains()
    expected = a_des + g.kp * np.array(offset) + g.kd * (np.array(v_des) - up.J_tip @ q_dot)
    assume(np.linalg.norm(expected) <= g.max_accel_m_s2)
    for posture in (None, np.array([0.02, 0.3, -0.2, 0.1, 0.4])):
        out = Controller(robot, posture=posture).step(q, q_dot, ref, 0.005)
        np.testing.assert_allclose(task_accel(robot, q, q_dot, out.q_ddot_ref), expected, atol=1e-8)


def test_errors_and_accelerations_are_saturated(robot: Robot) -> None:
    """A target 30 cm away asks for no more than max_accel_m_s2 of task acceleration."""
    c = Controller(robot)
    q = c.posture.copy()
    x = robot.tip_pose(q)[:3, 3]
    out = c.step(q, np.zeros(5), Reference.hold(x + np.array([0.3, 0.0, 0.0])), 0.005)
    assert out.tip_error_m == pytest.approx(0.3)
    a = task_accel(robot, q, np.zeros(5), out.q_ddot_ref)
    assert np.linalg.norm(a) <= Gains().max_accel_m_s2 * (1 + 1e-9)
    assert a[0] > 0  # toward the target


def test_locked_prismatic_joint_is_held_by_its_pd(robot: Robot) -> None:
    """Locked at q_lock: q̈_p,ref = k_p(q_lock − q_p) − k_d q̇_p, whatever the task wants."""
    c = Controller(robot)
    c.set_prismatic(False, 0.03)
    assert not c.prismatic_enabled and c.q_p_lock_m == 0.03
    q = np.array([0.035, 0.2, -0.1, 0.3, 0.0])
    q_dot = np.array([0.01, 0.0, 0.1, 0.0, 0.0])
    x = robot.tip_pose(q)[:3, 3]
    out = c.step(q, q_dot, Reference.hold(x + np.array([0.0, 0.0, -0.05])), 0.005)
    g = Gains()
    assert out.q_ddot_ref[0] == pytest.approx(g.prismatic_kp * -0.005 - g.prismatic_kd * 0.01)


def test_set_prismatic_clamps_the_lock_and_resets(robot: Robot) -> None:
    """The lock extension is clamped into [0, stroke]; toggling clears `unreachable`."""
    c = Controller(robot)
    c.unreachable = True
    c.set_prismatic(False, 0.5)
    assert c.q_p_lock_m == robot.description.prismatic.stroke_m and not c.unreachable
    c.set_prismatic(False, -1.0)
    assert c.q_p_lock_m == 0.0
    c.set_prismatic(True, 0.02)
    assert c.prismatic_enabled


def test_prismatic_end_stop_is_not_pushed_through(robot: Robot) -> None:
    """At the end of the stroke and asked to go further down, the joint is held at the stop
    (q̈_p,ref ≤ 0) and the arm does the task alone."""
    stroke = robot.description.prismatic.stroke_m
    q = np.array([stroke, 0.1, 0.0, 0.1, 0.0])
    x = robot.tip_pose(q)[:3, 3]
    out = Controller(robot).step(q, np.zeros(5), Reference.hold(x - [0.0, 0.0, 0.02]), 0.005)
    assert out.q_ddot_ref[0] <= 1e-12
    assert np.all(np.isfinite(out.pressure_pa))


def test_reference_hold_copies_and_rests() -> None:
    """Reference.hold is a copy of the point with zero velocity and acceleration."""
    p = np.array([0.01, 0.02, -0.3])
    r = Reference.hold(p)
    p[0] = 1.0
    assert r.position_m[0] == 0.01
    assert not r.velocity_m_s.any() and not r.acceleration_m_s2.any()
    assert math.isclose(float(np.linalg.norm(r.position_m)), math.sqrt(0.01**2 + 0.02**2 + 0.09))


@pytest.mark.parametrize(("below_m", "flagged"), [(0.2, True), (0.005, False)], ids=["far", "near"])
def test_stall_at_the_end_stop_flags_unreachable(
    robot: Robot, below_m: float, flagged: bool
) -> None:
    """The straight arm at full extension asked for a point below it: the joint is held at the
    stop (allocation unsaturated) and the tip cannot get closer. Far below, `unreachable` is
    set after `stall_s`; within `stop_stall_m` it is not (the arm may still get there)."""
    stroke = robot.description.prismatic.stroke_m
    q = np.array([stroke, 0.0, 0.0, 0.0, 0.0])
    x = robot.tip_pose(q)[:3, 3]
    c = Controller(robot)
    ref = Reference.hold(x + np.array([0.0, 0.0, -below_m]))
    dt = 0.005
    for _ in range(round(1.2 * c.gains.stall_s / dt)):
        out = c.step(q, np.zeros(5), ref, dt)
        assert not out.allocation.saturated
    assert c.unreachable is flagged


def test_pam_feedforward_follows_the_stage_without_the_velocity_lag(robot: Robot) -> None:
    """The PAM's p₀ uses the actuation mode tracked from the commanded motion: a stage that
    moves as commanded (here: up at constant acceleration from rest) has its mode follow the
    true velocity, not a lagging estimate (here: q̇ reported as 0 throughout)."""
    c = Controller(robot, gains=Gains(pam_mode_time_s=0.0))
    pam = robot.pam
    dt = 0.005
    q_p, v = 0.04, 0.0
    q = np.array([q_p, 0.0, 0.0, 0.0, 0.0])
    out = c.step(q, np.zeros(5), Reference.hold(robot.tip_pose(q)[:3, 3]), dt)
    assert out.pressure_pa[7] == pytest.approx(pam.static_pressure_pa(q_p, 0.0), rel=1e-9)
    target = robot.tip_pose(q)[:3, 3] + np.array([0.0, 0.0, 0.02])  # 2 cm up
    for _ in range(6):
        v_now = v  # the stage's velocity at this step
        out = c.step(np.array([q_p, 0.0, 0.0, 0.0, 0.0]), np.zeros(5), Reference.hold(target), dt)
        a = float(out.q_ddot_ref[0])
        q_p, v = q_p + v * dt + 0.5 * a * dt * dt, v + a * dt
    assert v_now < -0.01  # the stage now rises faster than the contraction threshold
    assert c._pam_v == pytest.approx(v_now, rel=1e-6)
    assert c._pam_w == 1.0  # contraction curve, though the reported velocity is 0


def test_step_takes_lists_and_integer_arrays(robot: Robot) -> None:
    """The compiled terms take float arrays; `step` converts what callers hand it (lists,
    integer posture, a Reference of lists) and computes the same pressures."""
    q = np.array([0.02, 0.1, -0.05, 0.2, 0.0])
    target = [0.01, 0.0, -0.3]
    as_arrays = Controller(robot, posture=np.zeros(5)).step(
        q, np.zeros(5), Reference.hold(np.array(target)), 0.005
    )
    as_lists = Controller(robot, posture=np.zeros(5, dtype=int)).step(
        q.tolist(), [0, 0, 0, 0, 0], Reference(target, [0, 0, 0], [0, 0, 0]), 0.005
    )
    np.testing.assert_array_equal(as_lists.pressure_pa, as_arrays.pressure_pa)


def test_compiled_integral_clamp_equals_numpy() -> None:
    """∫e += e·dt in place, clamped to ±limit per entry, as np.minimum(np.maximum(…)) does."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        integral, err = rng.normal(0, 0.05, 3), rng.normal(0, 20.0, 3)
        want = np.minimum(np.maximum(integral + err * 0.005, -0.05), 0.05)
        _integrate(integral, err, 0.005, 0.05)
        np.testing.assert_array_equal(integral, want)
