"""Workspace sampling, volume estimators and the hull mesh (control.workspace)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from sopra_control_helpers import make_robot, random_q, small_bend_qs

from control import workspace as ws
from control.allocation import Allocator
from control.model import Robot
from control.reach import static_pressures

SAMPLES = 200_000  # the estimators' test sets: the CLI's default per-mode sample count


def _shell_points(
    rng: np.random.Generator,
    n: int,
    r_inner: float,
    r_outer: float,
    centre_z: float = 0.0,
    cap_rad: float = math.pi / 2,
) -> tuple[np.ndarray, float]:
    """Uniform samples of a solid spherical shell sector opening downward, and its volume."""
    r = rng.uniform(r_inner**3, r_outer**3, n) ** (1.0 / 3.0)
    c = rng.uniform(math.cos(cap_rad), 1.0, n)  # cosine of the polar angle from −z
    phi = rng.uniform(-math.pi, math.pi, n)
    s = np.sqrt(1.0 - c * c)
    P = np.stack([r * s * np.cos(phi), r * s * np.sin(phi), centre_z - r * c], axis=1)
    volume = 2.0 * math.pi / 3.0 * (r_outer**3 - r_inner**3) * (1.0 - math.cos(cap_rad))
    return P, volume


SHELLS = {
    "hemispherical": (0.15, 0.25, 0.0, math.pi / 2),
    "thin_cap": (0.24, 0.253, -0.036, 0.7),  # like the locked arm's set
    "full_sphere": (0.10, 0.20, 0.0, math.pi),
}


@pytest.mark.parametrize("name", list(SHELLS))
def test_voxel_volume_of_a_spherical_shell(name: str, rng: np.random.Generator) -> None:
    """The voxel volume of a uniformly sampled solid shell is within 2 % of its volume."""
    P, volume = _shell_points(rng, SAMPLES, *SHELLS[name])
    estimate = ws.voxel_volume(P, ws.default_voxel_m(P))
    assert estimate == pytest.approx(volume, rel=0.02)


@pytest.mark.parametrize("size", [(0.1, 0.2, 0.08), (0.3, 0.3, 0.013)])
def test_voxel_volume_of_a_box(size: tuple[float, float, float], rng) -> None:
    """The voxel volume of a uniformly sampled box (also a thin slab) is within 2 %."""
    P = rng.uniform(0.0, 1.0, (SAMPLES, 3)) * np.array(size) + np.array([0.1, -0.2, -0.3])
    estimate = ws.voxel_volume(P, ws.default_voxel_m(P))
    assert estimate == pytest.approx(math.prod(size), rel=0.02)


def test_voxel_volume_is_stable_across_voxel_sizes(rng: np.random.Generator) -> None:
    """The partial-volume weighting makes the estimate nearly independent of the voxel edge."""
    P, volume = _shell_points(rng, SAMPLES, *SHELLS["hemispherical"])
    edge = ws.default_voxel_m(P)
    for factor in (0.7, 1.0, 1.5):
        assert ws.voxel_volume(P, factor * edge) == pytest.approx(volume, rel=0.02)


@pytest.mark.parametrize("name", list(SHELLS))
def test_shell_fit_recovers_a_shell(name: str, rng: np.random.Generator) -> None:
    """The paper's estimator: the fitted shell's radii, cap, centre and volume match (2 %)."""
    r_inner, r_outer, centre_z, cap = SHELLS[name]
    P, volume = _shell_points(rng, SAMPLES, r_inner, r_outer, centre_z, cap)
    fit = ws.fit_shell(P)
    assert ws.shell_fit_volume(P) == pytest.approx(volume, rel=0.02)
    assert fit.volume_m3 == pytest.approx(volume, rel=0.02)
    assert fit.r_inner_m == pytest.approx(r_inner, rel=0.02)
    assert fit.r_outer_m == pytest.approx(r_outer, rel=0.02)
    assert fit.cap_angle_rad == pytest.approx(cap, rel=0.02)
    assert fit.centre_z_m == pytest.approx(centre_z, abs=0.005)
    hemisphere = 2.0 * math.pi / 3.0 * (r_outer**3 - r_inner**3)
    assert fit.hemisphere_volume_m3 == pytest.approx(hemisphere, rel=0.02)


def test_swept_shell_volume_of_a_hemispherical_shell(rng: np.random.Generator) -> None:
    """A hemispherical shell swept down by a stroke: the closed form equals the voxel volume
    of uniform samples of the swept set (2 %)."""
    r_inner, r_outer, sweep = 0.15, 0.25, 0.08
    P, _ = _shell_points(rng, SAMPLES, r_inner, r_outer)
    # Uniform over the swept set by rejection from its bounding box: a point is in it when
    # some lift a ∈ [0, sweep] puts it in the shell; every vertical line meets it once.
    box = rng.uniform(
        [-r_outer, -r_outer, -r_outer - sweep], [r_outer, r_outer, 0.0], (6 * SAMPLES, 3)
    )
    rho2 = box[:, 0] ** 2 + box[:, 1] ** 2
    top = -np.sqrt(np.maximum(r_inner**2 - rho2, 0.0))  # the shell's upper surface
    bottom = -np.sqrt(np.maximum(r_outer**2 - rho2, 0.0)) - sweep
    swept = box[(rho2 <= r_outer**2) & (box[:, 2] >= bottom) & (box[:, 2] <= top)]
    assert swept.shape[0] > SAMPLES // 2
    expected = ws.swept_shell_volume(ws.fit_shell(P), sweep)
    exact = 2.0 * math.pi / 3.0 * (r_outer**3 - r_inner**3) + sweep * math.pi * r_outer**2
    assert expected == pytest.approx(exact, rel=0.02)
    assert ws.voxel_volume(swept, ws.default_voxel_m(swept)) == pytest.approx(exact, rel=0.02)
    with pytest.raises(ValueError):
        ws.swept_shell_volume(ws.fit_shell(P), -0.01)


def test_voxel_surface_of_a_shell_is_not_its_convex_hull(rng: np.random.Generator) -> None:
    """The surface of a hollow shell's samples is watertight and leaves the hollow outside."""
    P, volume = _shell_points(rng, 50_000, 0.10, 0.20, 0.0, math.pi)
    mesh = ws.surface_mesh(P, 0.01)
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    inside = ws.mesh_contains(mesh, np.array([[0.0, 0.0, 0.0], [0.03, -0.02, 0.01]]))
    assert not inside.any()  # the hollow: inside the convex hull, outside the set
    in_wall = ws.mesh_contains(mesh, np.array([[0.15, 0.0, 0.0], [0.0, 0.0, -0.15]]))
    assert in_wall.all()
    assert not ws.mesh_contains(mesh, np.array([[0.3, 0.0, 0.0]])).any()
    assert mesh.volume == pytest.approx(volume, rel=0.1)
    hull = 4.0 / 3.0 * math.pi * 0.20**3  # the convex hull: the outer ball
    assert mesh.volume < 0.95 * hull


def test_estimators_reject_bad_input() -> None:
    """Malformed sample arrays and voxel edges are refused with ValueError."""
    with pytest.raises(ValueError):
        ws.voxel_volume(np.zeros((0, 3)), 0.01)
    with pytest.raises(ValueError):
        ws.voxel_volume(np.zeros((10, 2)), 0.01)
    with pytest.raises(ValueError):
        ws.voxel_volume(np.full((10, 3), np.nan), 0.01)
    with pytest.raises(ValueError):
        ws.voxel_volume(np.zeros((10, 3)), 0.0)
    with pytest.raises(ValueError):
        ws.fit_shell(np.zeros((5, 3)))


# --- statics -------------------------------------------------------------------------------


def test_gravity_matches_pinocchio(arm: Robot, rng: np.random.Generator) -> None:
    """The vectorized g(q) equals Pinocchio's g (Robot.dynamics) on random configurations."""
    Q = random_q(arm, rng, 25)
    G = ws.gravity_forces(arm, Q)
    for q, g in zip(Q, G, strict=True):
        expected = arm.dynamics(q, np.zeros(arm.nq)).g
        np.testing.assert_allclose(g, expected, rtol=1e-7, atol=1e-8)


def test_gravity_is_smooth_at_straight(arm: Robot) -> None:
    """At bends of norm 0, 1e-9 and 1e-3 the vectorized g still equals Pinocchio's."""
    Q = np.array(small_bend_qs(arm))
    G = ws.gravity_forces(arm, Q)
    for q, g in zip(Q, G, strict=True):
        np.testing.assert_allclose(g, arm.dynamics(q, np.zeros(arm.nq)).g, rtol=1e-7, atol=1e-8)


def test_gravity_near_the_series_switch(robot: Robot) -> None:
    """Either side of θ² = 1e-2 (series vs closed form) g agrees with Pinocchio's."""
    for theta in (0.0999, 0.1, 0.1001):
        q = np.array([0.02, theta * 0.6, theta * 0.8, -theta, 0.0])
        g = ws.gravity_forces(robot, q[None, :])[0]
        np.testing.assert_allclose(g, robot.dynamics(q, np.zeros(5)).g, rtol=1e-7, atol=1e-8)


def test_potential_energy_matches_pinocchio(arm: Robot, rng: np.random.Generator) -> None:
    """V(q) of the vectorized statics equals Pinocchio's potential energy."""
    Q = random_q(arm, rng, 10)
    V = ws.potential_energies(arm, Q)
    expected = [arm.potential_energy(q) for q in Q]
    np.testing.assert_allclose(V, expected, rtol=1e-9, atol=1e-12)


def test_fast_tip_positions_match_the_model(arm: Robot, rng: np.random.Generator) -> None:
    """workspace.tip_positions equals Robot.tip_positions."""
    Q = np.concatenate([random_q(arm, rng, 200), np.array(small_bend_qs(arm))])
    np.testing.assert_allclose(ws.tip_positions(arm, Q), arm.tip_positions(Q), atol=1e-12)


def test_pressure_load_matches_the_allocator(robot: Robot, rng: np.random.Generator) -> None:
    """pressure_load ≤ 1 exactly when the static allocation stays within the limits."""
    allocator = Allocator(robot.A, robot.pressure_limits_pa)
    Q = random_q(robot, rng, 300, max_bend_rad=1.3)
    load = ws.pressure_load(robot, Q)
    ok = ws.feasible(robot, Q)
    assert 0 < ok.sum() < len(Q)  # both kinds present
    for q, lo, fe in zip(Q, load, ok, strict=True):
        p, saturated = static_pressures(robot, allocator, q)
        if abs(lo - 1.0) < 1e-6:
            continue
        assert fe == (lo <= 1.0)
        assert saturated == (lo > 1.0)
        if fe:
            assert (p >= -1e-9).all() and (p <= robot.pressure_limits_pa + 1e-6).all()
            assert np.max(p / robot.pressure_limits_pa) == pytest.approx(lo, abs=1e-6)


# --- sampling ------------------------------------------------------------------------------


@pytest.mark.parametrize("prismatic", [True, False], ids=["prismatic", "locked"])
def test_samples_are_feasible_and_within_the_stroke(arm: Robot, prismatic: bool) -> None:
    """Every sample can be held, keeps q_p in [0, stroke] (0 when locked) and the bend limit."""
    n = 2000
    Q = ws.sample_configurations(arm, n, prismatic, np.random.default_rng(1))
    assert Q.shape == (n, arm.nq)
    stroke = arm.description.prismatic.stroke_m
    if prismatic:
        assert Q[:, 0].min() >= 0.0 and Q[:, 0].max() <= stroke
        assert Q[:, 0].max() - Q[:, 0].min() > 0.8 * stroke  # spread over the stroke
    else:
        assert (Q[:, 0] == 0.0).all()
    assert ws.feasible(arm, Q).all()
    assert (ws.pressure_load(arm, Q) <= 1.0).all()
    bends = np.hypot(Q[:, 1::2], Q[:, 2::2])
    assert bends.max() <= ws.DEFAULT_BEND_LIMIT_RAD
    assert (bends.max(axis=0) > 0.1).all()  # every segment bends, not just the straight arm


def test_tip_samples_are_the_tips_of_feasible_configurations(robot: Robot) -> None:
    """tip_samples is deterministic per seed and gives (n, 3) tips below the mount."""
    a = ws.tip_samples(robot, 3000, True, seed=4)
    b = ws.tip_samples(robot, 3000, True, seed=4)
    assert a.shape == (3000, 3)
    np.testing.assert_array_equal(a, b)
    assert (a[:, 2] < 0.0).all()
    assert not np.array_equal(a, ws.tip_samples(robot, 3000, True, seed=5))


def test_workers_do_not_change_the_samples(robot: Robot) -> None:
    """Checking proposals on two threads gives the same samples as on one."""
    one = ws.sample_configurations(robot, 5000, True, np.random.default_rng(2), workers=1)
    two = ws.sample_configurations(robot, 5000, True, np.random.default_rng(2), workers=2)
    np.testing.assert_array_equal(one, two)
    with pytest.raises(ValueError):
        ws.sample_configurations(robot, 10, True, np.random.default_rng(2), workers=0)


def test_paired_samples_are_the_locked_set_lifted(robot: Robot) -> None:
    """The locked samples are the prismatic samples with q_p set to 0, all feasible."""
    pair = ws.paired_tip_samples(robot, 3000, seed=3)
    locked_q = pair.q.copy()
    locked_q[:, 0] = 0.0
    assert ws.feasible(robot, locked_q).all()
    np.testing.assert_allclose(pair.locked_m, robot.tip_positions(locked_q), atol=1e-12)
    np.testing.assert_allclose(pair.prismatic_m, robot.tip_positions(pair.q), atol=1e-12)


def test_bend_feasibility_does_not_depend_on_the_extension(
    robot: Robot, rng: np.random.Generator
) -> None:
    """The bends the arm can hold are the same at every q_p (what pairing relies on)."""
    Q = random_q(robot, rng, 2000, max_bend_rad=1.3)
    Q0 = Q.copy()
    Q0[:, 0] = 0.0
    np.testing.assert_array_equal(ws.feasible(robot, Q), ws.feasible(robot, Q0))


def test_sampling_rejects_bad_arguments(robot: Robot) -> None:
    """n < 1 and a non-positive bend limit raise ValueError."""
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError):
        ws.sample_configurations(robot, 0, True, rng)
    with pytest.raises(ValueError):
        ws.sample_configurations(robot, 10, True, rng, bend_limit_rad=0.0)


def test_more_segments_reach_further_down() -> None:
    """Adding segments lowers the lowest reachable tip (the arms of the paper's first figure)."""
    lowest = []
    for k in (1, 2, 3):
        P = ws.tip_samples(make_robot(k), 2000, False, seed=0)
        lowest.append(P[:, 2].min())
    assert lowest[0] > lowest[1] > lowest[2]


# --- the paper's set: forward kinematics over the chambers' bend ranges ----------------------


def test_bend_ranges_are_what_the_chambers_reach_against_the_stiffness(robot: Robot) -> None:
    """The derived range is a·p_max/k per segment, and the hexagon is exactly the set
    K⁻¹A·p for chamber pressures p in [0, p_max]³: every such bend lies inside, its corners
    are reached (one chamber, or two neighbours, at the limit), and just beyond them is out."""
    rng = np.random.default_rng(3)
    for i, (seg, radius) in enumerate(
        zip(robot.description.segments, ws.bend_ranges_rad(robot.description), strict=True)
    ):
        assert radius == pytest.approx(
            seg.chamber_moment_m3 * seg.chamber_pressure_limit_pa / seg.stiffness_nm_per_rad
        )
        rows, cols = slice(1 + 2 * i, 3 + 2 * i), slice(3 * i, 3 * i + 3)
        A = robot.A[rows, cols] / robot.K[1 + 2 * i, 1 + 2 * i]
        p = rng.uniform(0.0, seg.chamber_pressure_limit_pa, size=(20_000, 3))
        theta = p @ A.T
        assert ws.in_bend_hexagon(theta[:, 0], theta[:, 1], radius * (1 + 1e-12)).all()
        corners = np.array([[1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1], [1, 0, 1]])
        theta = (corners * seg.chamber_pressure_limit_pa) @ A.T
        np.testing.assert_allclose(np.hypot(theta[:, 0], theta[:, 1]), radius, rtol=1e-12)
        beyond = 1.001 * theta
        assert not ws.in_bend_hexagon(beyond[:, 0], beyond[:, 1], radius).any()


def test_kinematic_samples_fill_the_hexagons_uniformly(robot: Robot) -> None:
    """Bends uniform over each segment's hexagon (the share within half its circumradius is
    that of the areas: π/(6√3)), q_p 0 locked and uniform over the stroke with the joint; one seed
    gives the same bends in both modes."""
    n = 40_000
    locked = ws.kinematic_configurations(robot, n, False, seed=5)
    with_p = ws.kinematic_configurations(robot, n, True, seed=5)
    np.testing.assert_array_equal(locked[:, 1:], with_p[:, 1:])
    assert (locked[:, 0] == 0.0).all()
    stroke = robot.description.prismatic.stroke_m
    assert with_p[:, 0].min() >= 0.0 and with_p[:, 0].max() <= stroke
    assert abs(with_p[:, 0].mean() - stroke / 2) < 0.01 * stroke
    for i, radius in enumerate(ws.bend_ranges_rad(robot.description)):
        tx, ty = locked[:, 1 + 2 * i], locked[:, 2 + 2 * i]
        assert ws.in_bend_hexagon(tx, ty, radius).all()
        inner = np.mean(np.hypot(tx, ty) <= 0.5 * radius)
        assert inner == pytest.approx(math.pi / (6 * math.sqrt(3)), abs=0.01)


def test_fk_samples_without_the_stage_lie_on_a_shell_of_nearly_constant_radius(
    robot: Robot,
) -> None:
    """The paper's "hemisphere with only a slightly variable radius": the locked tips keep
    within ±10 % of one distance from the fitted centre (±6 % here); the stroke makes the
    volume grow."""
    Q = ws.kinematic_configurations(robot, 100_000, True, seed=0)
    with_p = ws.tip_positions(robot, Q)
    Q[:, 0] = 0.0
    locked = ws.tip_positions(robot, Q)
    shell = ws.fit_shell(locked)
    thickness = (shell.r_outer_m - shell.r_inner_m) / (shell.r_outer_m + shell.r_inner_m)
    print(f"\nfk locked shell: r {shell.r_inner_m:.3f}–{shell.r_outer_m:.3f} m (±{thickness:.1%})")
    assert thickness < 0.10
    grown = ws.fit_shell(with_p)
    assert grown.hemisphere_volume_m3 > 1.5 * shell.hemisphere_volume_m3
    assert ws.voxel_volume(with_p, ws.default_voxel_m(with_p)) > 1.5 * ws.voxel_volume(
        locked, ws.default_voxel_m(locked)
    )


def test_kinematic_sampling_rejects_bad_arguments(robot: Robot) -> None:
    with pytest.raises(ValueError, match="n must be"):
        ws.kinematic_configurations(robot, 0, True, seed=0)
