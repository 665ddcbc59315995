"""The q-space dynamic model A p = B q̈ + K q + D q̇ + c + g + e (control/model.py, pam.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sopra_control_helpers import make_robot, random_q, small_bend_qs

from control.model import Robot

CHAMBER_PRESSURE_PA = 20000.0


def _fd_tip_jacobian(robot: Robot, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    cols = []
    for j in range(robot.nq):
        dq = np.zeros(robot.nq)
        dq[j] = h
        cols.append((robot.tip_pose(q + dq)[:3, 3] - robot.tip_pose(q - dq)[:3, 3]) / (2 * h))
    return np.stack(cols, axis=1)


def _fd_gradient(fun, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    out = np.empty(q.shape[0])
    for j in range(q.shape[0]):
        dq = np.zeros(q.shape[0])
        dq[j] = h
        out[j] = (fun(q + dq) - fun(q - dq)) / (2 * h)
    return out


def _test_qs(robot: Robot, rng: np.random.Generator, n: int) -> list[np.ndarray]:
    return [*random_q(robot, rng, n), *small_bend_qs(robot)[::2]]


# --- kinematics through the model --------------------------------------------------------


def test_tip_jacobian_and_jdot_qdot_match_finite_differences(
    arm: Robot, rng: np.random.Generator
) -> None:
    """J_tip = ∂p_tip/∂q and J̇q̇ = d(J_tip)/dt·q̇ (central differences of the closed-form FK)."""
    for q in _test_qs(arm, rng, 6):
        q_dot = rng.normal(0.0, 1.0, arm.nq)
        update = arm.update(q, q_dot)
        np.testing.assert_allclose(update.T_world_tip, arm.tip_pose(q), rtol=0, atol=1e-12)
        np.testing.assert_allclose(update.J_tip, _fd_tip_jacobian(arm, q), rtol=0, atol=1e-8)
        np.testing.assert_allclose(arm.tip_jacobian(q), update.J_tip, rtol=0, atol=1e-15)
        # J̇q̇ = d(J_tip q̇)/dt at q̈ = 0: difference the model's J_tip (checked above) along q̇.
        h = 1e-6
        J_hi = arm.tip_jacobian(q + h * q_dot)
        J_lo = arm.tip_jacobian(q - h * q_dot)
        np.testing.assert_allclose(
            update.Jdot_qdot_tip, (J_hi - J_lo) @ q_dot / (2 * h), rtol=0, atol=1e-7
        )
        # Independently: J̇q̇ = q̇ᵀ(∂²p/∂q²)q̇, the second difference of the closed-form FK.
        h = 1e-4
        p = [arm.tip_pose(q + t * q_dot)[:3, 3] for t in (-h, 0.0, h)]
        np.testing.assert_allclose(
            update.Jdot_qdot_tip, (p[0] - 2 * p[1] + p[2]) / h**2, rtol=0, atol=1e-6
        )


def test_shapes(arm: Robot) -> None:
    """Every model term has the documented shape."""
    nq, nc = arm.nq, arm.n_channels
    assert nq == 1 + 2 * arm.description.n_segments
    assert nc == 3 * arm.description.n_segments + 2
    update = arm.update(np.zeros(nq), np.zeros(nq))
    d = update.dynamics
    assert d.B.shape == d.K.shape == d.D.shape == (nq, nq)
    assert d.c.shape == d.g.shape == d.e.shape == (nq,)
    assert d.A.shape == (nq, nc)
    assert update.T_world_tip.shape == (4, 4)
    assert update.J_tip.shape == (3, nq)
    assert update.Jdot_qdot_tip.shape == (3,)


# --- inertia, Coriolis, gravity ----------------------------------------------------------


def test_inertia_symmetric_positive_definite(arm: Robot, rng: np.random.Generator) -> None:
    """B(q) is symmetric positive definite for random q (and near straight)."""
    for q in _test_qs(arm, rng, 20):
        B = arm.dynamics(q, np.zeros(arm.nq)).B
        np.testing.assert_allclose(B, B.T, rtol=0, atol=1e-15 * np.abs(B).max())
        assert np.linalg.eigvalsh(B).min() > 0.0
        np.linalg.cholesky(B)


def test_prismatic_inertia_is_moving_mass(arm: Robot, rng: np.random.Generator) -> None:
    """B[0, 0] is the whole moving mass: stage, segments, connectors."""
    for q in random_q(arm, rng, 5):
        B = arm.dynamics(q, np.zeros(arm.nq)).B
        assert B[0, 0] == pytest.approx(arm.description.moving_mass_kg, rel=1e-12)


def test_gravity_is_gradient_of_potential(arm: Robot, rng: np.random.Generator) -> None:
    """g(q) = ∂V/∂q (central differences of potential_energy)."""
    for q in _test_qs(arm, rng, 8):
        g = arm.dynamics(q, np.zeros(arm.nq)).g
        np.testing.assert_allclose(g, _fd_gradient(arm.potential_energy, q), rtol=1e-7, atol=1e-8)


def test_potential_energy_closed_form_straight(arm: Robot) -> None:
    """Straight arm at extension q_p: V = −g Σ m·(depth of each mass)."""
    desc = arm.description
    q_p = 0.03
    depth = q_p
    expected = desc.prismatic.stage_mass_kg * depth
    for seg in desc.segments:
        expected += seg.mass_kg * (depth + seg.length_m / 2)
        depth += seg.length_m
        expected += seg.connector_mass_kg * (depth + seg.connector_length_m / 2)
        depth += seg.connector_length_m
    q = np.zeros(arm.nq)
    q[0] = q_p
    assert arm.potential_energy(q) == pytest.approx(-desc.gravity_m_s2 * expected, rel=1e-12)


def test_straight_hanging_arm_is_equilibrium(arm: Robot) -> None:
    """At q = 0, q̇ = 0 the arm rows of g vanish and c = 0."""
    for q_p in (0.0, 0.04):
        q = np.zeros(arm.nq)
        q[0] = q_p
        d = arm.dynamics(q, np.zeros(arm.nq))
        np.testing.assert_allclose(d.g[1:], 0.0, atol=1e-15)
        np.testing.assert_allclose(d.c, 0.0, atol=1e-15)


def test_prismatic_gravity_is_constant_weight(arm: Robot, rng: np.random.Generator) -> None:
    """g[0] = −m_moving·g for every q: the stage carries the whole arm's weight."""
    weight = arm.description.moving_mass_kg * arm.description.gravity_m_s2
    for q in _test_qs(arm, rng, 10):
        g0 = arm.dynamics(q, rng.normal(0.0, 1.0, arm.nq)).g[0]
        assert g0 == pytest.approx(-weight, rel=1e-12)


def test_coriolis_matches_lagrange_equations(arm: Robot, rng: np.random.Generator) -> None:
    """c = Ḃq̇ − ½∂(q̇ᵀBq̇)/∂q, so q̇ᵀc = ½q̇ᵀḂq̇ (passivity), with Ḃ by differences."""
    h = 1e-6
    zero = np.zeros(arm.nq)

    def inertia(x: np.ndarray) -> np.ndarray:
        return arm.dynamics(x, zero).B

    for q in _test_qs(arm, rng, 6):
        q_dot = rng.normal(0.0, 1.0, arm.nq)
        d = arm.dynamics(q, q_dot)
        B_dot = (inertia(q + h * q_dot) - inertia(q - h * q_dot)) / (2 * h)
        grad_T = _fd_gradient(lambda x, v=q_dot: v @ inertia(x) @ v, q, h)
        expected = B_dot @ q_dot - 0.5 * grad_T
        np.testing.assert_allclose(d.c, expected, rtol=1e-6, atol=1e-8)
        assert q_dot @ d.c == pytest.approx(0.5 * q_dot @ B_dot @ q_dot, rel=1e-6, abs=1e-9)
        # Quadratic in q̇.
        np.testing.assert_allclose(arm.dynamics(q, 2 * q_dot).c, 4 * d.c, rtol=1e-12, atol=1e-14)


def _rk4_energy_drift(robot: Robot, q: np.ndarray, q_dot: np.ndarray, t_end: float, dt: float):
    """Integrate B q̈ = −c − g with RK4; return (max |E − E0| / |E0|, final q)."""

    def accel(x: np.ndarray, v: np.ndarray) -> np.ndarray:
        d = robot.dynamics(x, v)
        return np.linalg.solve(d.B, -d.c - d.g)

    def energy(x: np.ndarray, v: np.ndarray) -> float:
        B = robot.dynamics(x, np.zeros(robot.nq)).B
        return 0.5 * v @ B @ v + robot.potential_energy(x)

    E0 = energy(q, q_dot)
    drift = 0.0
    n_steps = round(t_end / dt)
    for step in range(n_steps):
        k1q, k1v = q_dot, accel(q, q_dot)
        k2q, k2v = q_dot + 0.5 * dt * k1v, accel(q + 0.5 * dt * k1q, q_dot + 0.5 * dt * k1v)
        k3q, k3v = q_dot + 0.5 * dt * k2v, accel(q + 0.5 * dt * k2q, q_dot + 0.5 * dt * k2v)
        k4q, k4v = q_dot + dt * k3v, accel(q + dt * k3q, q_dot + dt * k3v)
        q = q + dt / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
        q_dot = q_dot + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        if step % 50 == 49 or step == n_steps - 1:
            drift = max(drift, abs(energy(q, q_dot) - E0) / abs(E0))
    return drift, q


def _initial_state(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    n = robot.description.n_segments
    q = np.zeros(robot.nq)
    q_dot = np.zeros(robot.nq)
    q[0], q_dot[0] = 0.02, -0.1
    for i in range(n):
        q[1 + 2 * i], q[2 + 2 * i] = 0.4 * math.cos(1.0 + i), 0.4 * math.sin(1.0 + i)
        q_dot[1 + 2 * i], q_dot[2 + 2 * i] = 0.5 * math.cos(2.5 * i), -0.5 * math.sin(2.5 * i)
    return q, q_dot


def test_energy_conserved_unactuated_default_arm(robot: Robot) -> None:
    """Unactuated plant with K = D = 0: ½q̇ᵀBq̇ + V drifts < 1e-6 (relative) over 1 s of RK4."""
    q0, q_dot0 = _initial_state(robot)
    drift, q_end = _rk4_energy_drift(robot, q0, q_dot0, t_end=1.0, dt=2e-4)
    assert np.all(np.isfinite(q_end))
    assert np.max(np.abs(q_end[1:] - q0[1:])) > 0.1  # the arm really moved
    assert drift < 1e-6


def test_energy_conserved_unactuated_every_arm(arm: Robot) -> None:
    """Every arm conserves ½q̇ᵀBq̇ + V (relative drift < 1e-6) over 0.2 s of RK4, K = D = 0."""
    q0, q_dot0 = _initial_state(arm)
    drift, q_end = _rk4_energy_drift(arm, q0, q_dot0, t_end=0.2, dt=2e-4)
    assert np.all(np.isfinite(q_end))
    assert drift < 1e-6


# --- actuation ---------------------------------------------------------------------------


def test_actuation_matrix_structure(arm: Robot) -> None:
    """A: chamber columns −a(cos β_k, sin β_k) on their own segment; piston +, PAM − on q_p."""
    desc = arm.description
    A = arm.dynamics(np.zeros(arm.nq), np.zeros(arm.nq)).A
    expected = np.zeros((arm.nq, arm.n_channels))
    for i, seg in enumerate(desc.segments):
        a = seg.chamber_area_m2 * seg.chamber_centroid_m
        assert seg.chamber_moment_m3 == pytest.approx(a, rel=1e-15)
        for k in range(3):
            beta = math.radians(120.0 * k)
            expected[1 + 2 * i, 3 * i + k] = -a * math.cos(beta)
            expected[2 + 2 * i, 3 * i + k] = -a * math.sin(beta)
    p = desc.prismatic
    expected[0, -2] = p.piston_area_m2
    expected[0, -1] = -p.pam_count * p.lever_force_ratio * p.pam_area_m2 / p.lever_arm_count
    np.testing.assert_allclose(A, expected, rtol=1e-14, atol=0)
    assert A[0, -2] > 0  # piston pushes down (+q_p)
    assert A[0, -1] < 0  # PAMs pull up
    # The three chambers of a segment balance: equal pressure gives no bending moment.
    for i in range(desc.n_segments):
        np.testing.assert_allclose(A[:, 3 * i : 3 * i + 3].sum(axis=1), 0.0, atol=1e-20)
    # A is constant: the same at another (q, q̇).
    np.testing.assert_array_equal(
        arm.dynamics(random_q(arm, np.random.default_rng(1), 1)[0], np.ones(arm.nq)).A, A
    )


def test_pam_force_is_zero_off_the_prismatic_row(arm: Robot, rng: np.random.Generator) -> None:
    """e is zero except on the prismatic row."""
    for q in random_q(arm, rng, 5):
        e = arm.dynamics(q, rng.normal(0.0, 0.1, arm.nq)).e
        np.testing.assert_array_equal(e[1:], 0.0)
        assert e[0] != 0.0


@pytest.mark.parametrize("segment", [0, -1])
@pytest.mark.parametrize("chamber", [0, 1, 2])
def test_chamber_generalized_force_bends_away(arm: Robot, segment: int, chamber: int) -> None:
    """Pressurizing chamber k gives a bending force along −(cos 120°k, sin 120°k)."""
    i = segment % arm.description.n_segments
    beta = math.radians(120.0 * chamber)
    p = np.zeros(arm.n_channels)
    p[3 * i + chamber] = CHAMBER_PRESSURE_PA
    tau = arm.dynamics(np.zeros(arm.nq), np.zeros(arm.nq)).A @ p
    bend = tau[1 + 2 * i : 3 + 2 * i]
    direction = np.array([math.cos(beta), math.sin(beta)])
    assert bend @ direction < 0
    assert abs(bend[0] * direction[1] - bend[1] * direction[0]) < 1e-12 * np.linalg.norm(bend)
    others = np.delete(tau, [1 + 2 * i, 2 + 2 * i])
    np.testing.assert_array_equal(others, 0.0)
    if chamber == 0:
        assert bend[0] < 0  # chamber 1 sits at body +x: the segment bends toward −x


def _static_equilibrium(robot: Robot, p: np.ndarray, q_p: float = 0.0) -> np.ndarray:
    """Solve K q + g(q) = A p on the arm coordinates with q_p fixed (Newton, FD Jacobian)."""
    q = np.zeros(robot.nq)
    q[0] = q_p
    zero = np.zeros(robot.nq)

    def residual(x: np.ndarray) -> np.ndarray:
        d = robot.dynamics(x, zero)
        return (d.K @ x + d.g - d.A @ p)[1:]

    for _ in range(50):
        r = residual(q)
        if np.max(np.abs(r)) < 1e-13:
            break
        h = 1e-7
        J = np.empty((robot.nq - 1, robot.nq - 1))
        for j in range(1, robot.nq):
            dq = np.zeros(robot.nq)
            dq[j] = h
            J[:, j - 1] = (residual(q + dq) - residual(q - dq)) / (2 * h)
        step = np.linalg.solve(J, -r)
        # Damped step: the bends stay well inside the chain's Euler-angle range.
        scale = min(1.0, 0.3 / max(np.max(np.abs(step)), 1e-300))
        q[1:] += scale * step
    assert np.max(np.abs(residual(q))) < 1e-11
    return q


@pytest.mark.parametrize("chamber", [0, 1, 2])
def test_static_bend_moves_tip_away_from_chamber(arm: Robot, chamber: int) -> None:
    """At equilibrium under one segment-1 chamber's pressure the tip lies opposite that chamber."""
    beta = math.radians(120.0 * chamber)
    direction = np.array([math.cos(beta), math.sin(beta)])
    p = np.zeros(arm.n_channels)
    p[chamber] = CHAMBER_PRESSURE_PA
    q = _static_equilibrium(arm, p)
    tip_xy = arm.tip_pose(q)[:2, 3]
    assert tip_xy @ direction < -5e-3  # moved millimetres, away from the chamber
    # Gravity and the bend share the vertical plane through the chamber: tip stays in it.
    assert abs(tip_xy[0] * direction[1] - tip_xy[1] * direction[0]) < 1e-9
    bend1 = q[1:3]
    assert bend1 @ direction < 0


def _planar_potential(robot: Robot, theta: complex) -> complex:
    """V(θ) of a 1-segment arm bent by θ about body y, written out independently.

    Section masses sit at their chord midpoints, the connector mass at its middle.
    """
    seg = robot.description.segments[0]
    n = seg.sections
    phi = theta / n  # bend of one section
    chord = (seg.length_m / n) * np.sin(phi / 2) / (phi / 2)
    z = 0.0  # start of the current section, stage at height 0
    V = 0.0
    for j in range(n):
        mid_angle = j * phi + phi / 2  # chord direction, measured from −z toward +x
        V = V + (seg.mass_kg / n) * (z - 0.5 * chord * np.cos(mid_angle))
        z = z - chord * np.cos(mid_angle)
    V = V + seg.connector_mass_kg * (z - 0.5 * seg.connector_length_m * np.cos(theta))
    return robot.description.gravity_m_s2 * V


@pytest.mark.parametrize("sections", [1, 2, 3])
@pytest.mark.parametrize("pressure_pa", [5000.0, 20000.0, 60000.0])
def test_static_bend_matches_planar_closed_form(sections: int, pressure_pa: float) -> None:
    """1-segment arm, chamber 1 only: equilibrium θx solves kθ + V'(θ) = −a·p (1e-6)."""
    robot = make_robot(1, sections)
    seg = robot.description.segments[0]
    k, a = seg.stiffness_nm_per_rad, seg.chamber_moment_m3

    def dV(theta: float) -> float:  # complex-step derivative of the closed-form V
        return float(np.imag(_planar_potential(robot, complex(theta, 1e-30))) / 1e-30)

    def F(theta: float) -> float:
        return k * theta + dV(theta) + a * pressure_pa

    lo, hi = -3.0, -1e-9
    assert F(lo) < 0 < F(hi)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if F(mid) < 0:
            lo = mid
        else:
            hi = mid
    theta_planar = 0.5 * (lo + hi)
    p = np.zeros(robot.n_channels)
    p[0] = pressure_pa
    q = _static_equilibrium(robot, p, q_p=0.03)
    assert abs(q[2]) < 1e-12
    assert q[1] == pytest.approx(theta_planar, abs=1e-6)
    # The independent potential agrees with the model's own V along the planar bend (q_p = 0,
    # so the stage mass sits at height 0 and adds nothing).
    V_model = robot.potential_energy(np.array([0.0, theta_planar, 0.0]))
    V_planar = float(np.real(_planar_potential(robot, theta_planar)))
    assert V_model == pytest.approx(V_planar, rel=1e-12)


# --- PAM static pressure (paper eq. 2) ----------------------------------------------------

stroke = st.floats(0.0, 0.08)
velocity = st.floats(-0.05, 0.05)


@settings(max_examples=200, deadline=None)
@given(stroke, velocity)
def test_pam_static_pressure_between_curves(robot: Robot, q_p: float, v: float) -> None:
    """p_s(q_p, q̇_p) lies between the relaxation and the contraction curve."""
    pam = robot.pam
    lo, hi = pam.relaxation_pa(q_p), pam.contraction_pa(q_p)
    assert lo <= hi
    assert lo - 1e-9 <= pam.static_pressure_pa(q_p, v) <= hi + 1e-9


def test_pam_static_pressure_fast_motion_picks_one_curve(robot: Robot) -> None:
    """Fast upward motion (q̇_p below the contraction threshold) gives the contraction curve,
    fast downward motion (above the relaxation threshold) the relaxation curve."""
    pam = robot.pam
    prism = robot.description.prismatic
    up, down = prism.pam_contraction_threshold_m_s, prism.pam_relaxation_threshold_m_s
    for q_p in np.linspace(0.0, prism.stroke_m, 17):
        for v in (up, 1.5 * up, 10 * up):
            assert pam.static_pressure_pa(q_p, v) == pytest.approx(pam.contraction_pa(q_p))
        for v in (down, 1.5 * down, 10 * down):
            assert pam.static_pressure_pa(q_p, v) == pytest.approx(pam.relaxation_pa(q_p))
        assert pam.relaxation_pa(q_p) < pam.static_pressure_pa(q_p, 0.0) < pam.contraction_pa(q_p)


def test_pam_curves_interpolate_the_description(robot: Robot) -> None:
    """The curves pass through the described points and are held outside the stroke."""
    pam = robot.pam
    prism = robot.description.prismatic
    for x, c, r in zip(
        prism.pam_curve_position_m, prism.pam_contraction_pa, prism.pam_relaxation_pa, strict=True
    ):
        assert pam.contraction_pa(x) == pytest.approx(c)
        assert pam.relaxation_pa(x) == pytest.approx(r)
    assert pam.contraction_pa(-0.01) == prism.pam_contraction_pa[0]
    assert pam.relaxation_pa(1.0) == prism.pam_relaxation_pa[-1]


@settings(max_examples=200, deadline=None)
@given(stroke, velocity, st.floats(-1e-3, 1e-3))
def test_pam_static_pressure_continuous_in_velocity(
    robot: Robot, q_p: float, v: float, dv: float
) -> None:
    """p_s is Lipschitz in q̇_p with constant (p_c − p_r)/(threshold span): no jumps."""
    pam = robot.pam
    prism = robot.description.prismatic
    span = prism.pam_relaxation_threshold_m_s - prism.pam_contraction_threshold_m_s
    lipschitz = (pam.contraction_pa(q_p) - pam.relaxation_pa(q_p)) / span
    jump = abs(pam.static_pressure_pa(q_p, v + dv) - pam.static_pressure_pa(q_p, v))
    assert jump <= lipschitz * abs(dv) * (1 + 1e-9) + 1e-9


def test_pam_static_pressure_balances_prismatic_row(robot: Robot) -> None:
    """Arm straight, p_M = p_s(q_p, q̇_p): A[0, PAM]·p_s = g[0] + e[0] (stage held still)."""
    prism = robot.description.prismatic
    for q_p in np.linspace(0.0, prism.stroke_m, 9):
        for v in (-0.02, prism.pam_contraction_threshold_m_s, -0.001, 0.0, 0.003, 0.02):
            q = np.zeros(robot.nq)
            q[0] = q_p
            q_dot = np.zeros(robot.nq)
            q_dot[0] = v
            d = robot.dynamics(q, q_dot)
            p_s = robot.pam.static_pressure_pa(q_p, v)
            assert d.A[0, -1] * p_s == pytest.approx(d.g[0] + d.e[0], rel=1e-9)
            # p₀ is where the PAMs exert no force: e = A_pam·p₀.
            assert d.e[0] == pytest.approx(
                d.A[0, -1] * robot.pam.zero_force_pressure_pa(q_p, v), rel=1e-12
            )


def test_stiffness_and_damping_from_description(arm: Robot) -> None:
    """K and D are diagonal: 0 and the shaft damping on q_p, each segment's k and d twice."""
    desc = arm.description
    d = arm.dynamics(np.zeros(arm.nq), np.zeros(arm.nq))
    k = [0.0, *[s.stiffness_nm_per_rad for s in desc.segments for _ in (0, 1)]]
    damp = [
        desc.prismatic.damping_ns_per_m,
        *[s.damping_nms_per_rad for s in desc.segments for _ in (0, 1)],
    ]
    np.testing.assert_array_equal(d.K, np.diag(k))
    np.testing.assert_array_equal(d.D, np.diag(damp))


def test_forward_terms_equal_the_full_update(arm: Robot, rng: np.random.Generator) -> None:
    """The simulator's lean pass (CRBA in the WORLD convention, no separate Jacobian pass)
    gives the same B, c + g, tip Jacobian and tip position as `update`."""
    for q in _test_qs(arm, rng, 10):
        q_dot = rng.normal(0.0, 0.5, arm.nq)
        B, h, J_tip, p_tip = arm.forward_terms(q, q_dot)
        full = arm.update(q, q_dot)
        np.testing.assert_allclose(B, full.dynamics.B, atol=1e-12)
        np.testing.assert_allclose(h, full.dynamics.c + full.dynamics.g, atol=1e-10)
        np.testing.assert_allclose(J_tip, full.J_tip, atol=1e-12)
        np.testing.assert_allclose(p_tip, full.T_world_tip[:3, 3], atol=1e-12)


def test_update_is_the_same_whatever_was_updated_before(
    arm: Robot, rng: np.random.Generator
) -> None:
    """`update` and `forward_terms` reuse the robot's chain buffer: after other states, they
    give exactly a fresh robot's terms, and a result kept from before is not overwritten."""
    qs = _test_qs(arm, rng, 6)
    q_dots = [rng.normal(0.0, 0.5, arm.nq) for _ in qs]
    kept = [arm.update(q, q_dot) for q, q_dot in zip(qs, q_dots, strict=True)]
    for q, q_dot, before in zip(qs, q_dots, kept, strict=True):
        fresh = Robot(arm.description)
        ours, theirs = arm.update(q, q_dot), fresh.update(q, q_dot)
        for a, b, c in zip(
            (*ours.dynamics, ours.T_world_tip, ours.J_tip, ours.Jdot_qdot_tip),
            (*theirs.dynamics, theirs.T_world_tip, theirs.J_tip, theirs.Jdot_qdot_tip),
            (*before.dynamics, before.T_world_tip, before.J_tip, before.Jdot_qdot_tip),
            strict=True,
        ):
            np.testing.assert_array_equal(a, b)
            np.testing.assert_array_equal(c, b)
        for a, b in zip(arm.forward_terms(q, q_dot), fresh.forward_terms(q, q_dot), strict=True):
            np.testing.assert_array_equal(a, b)


def test_compiled_pull_back_equals_the_products(arm: Robot, rng: np.random.Generator) -> None:
    """B = Jmᵀ B_ξ Jm, c = Jmᵀ(nle − g_ξ + B_ξ J̇m q̇), g = Jmᵀ g_ξ and J_tip = J[:3] Jm,
    compiled (control/jit.py), equal numpy's products on random matrices of the arm's sizes
    (Jm with the map's sparsity: each row on at most two columns)."""
    from control.model import _pull_back

    n_xi, nq = arm.chain.n_xi, arm.nq
    for _ in range(5):
        M, J_world = rng.normal(size=(n_xi, n_xi)), rng.normal(size=(6, n_xi))
        nle, g, bias = rng.normal(size=(3, n_xi))
        Jm = rng.normal(size=(n_xi, nq)) * (rng.random((n_xi, nq)) < 0.4)
        B, c, g_q, J = np.zeros((nq, nq)), np.zeros(nq), np.zeros(nq), np.zeros((3, nq))
        _pull_back(M, nle, g, bias, J_world, Jm, B, c, g_q, J)
        np.testing.assert_allclose(B, Jm.T @ M @ Jm, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(c, Jm.T @ (nle - g + M @ bias), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(g_q, Jm.T @ g, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(J, J_world[:3] @ Jm, rtol=1e-12, atol=1e-12)
