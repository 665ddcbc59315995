"""Tip reference trajectories (control/trajectories.py): feedforward consistent with the
position, rest at both ends, the minimum-jerk phase and the default geometry."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from control.trajectories import (
    PAPER_SHAPES,
    Helix,
    InclinedCircle,
    PointToPoint,
    Trajectory,
    VerticalLine,
    min_jerk,
)

KINDS: dict[str, Trajectory] = {
    "helix": Helix(),
    "circle": InclinedCircle(),
    "line": VerticalLine(),
    "move": PointToPoint(duration_s=2.5, start_m=(0.01, -0.02, -0.30), end_m=(0.05, 0.03, -0.33)),
}


def _times(traj: Trajectory, n: int = 101) -> np.ndarray:
    return np.linspace(0.0, traj.duration_s, n)


@pytest.mark.parametrize("traj", list(KINDS.values()), ids=list(KINDS))
def test_feedforward_equals_finite_differences(traj: Trajectory) -> None:
    """Velocity = d(position)/dt and acceleration = d(velocity)/dt by central differences,
    to 1e-5 of the peak speed / peak acceleration, everywhere inside [0, T]."""
    T = traj.duration_s
    h = 1e-4 * T
    ts = np.linspace(h, T - h, 199)
    refs = [traj.sample(t) for t in ts]
    v_peak = max(np.linalg.norm(r.velocity_m_s) for r in refs)
    a_peak = max(np.linalg.norm(r.acceleration_m_s2) for r in refs)
    assert v_peak > 0 and a_peak > 0
    for t, r in zip(ts, refs, strict=True):
        after, before = traj.sample(t + h), traj.sample(t - h)
        v_fd = (after.position_m - before.position_m) / (2 * h)
        a_fd = (after.velocity_m_s - before.velocity_m_s) / (2 * h)
        assert np.linalg.norm(r.velocity_m_s - v_fd) <= 1e-5 * v_peak, t
        assert np.linalg.norm(r.acceleration_m_s2 - a_fd) <= 1e-5 * a_peak, t


@pytest.mark.parametrize("traj", list(KINDS.values()), ids=list(KINDS))
def test_starts_and_ends_at_rest_and_holds_outside(traj: Trajectory) -> None:
    """At t = 0 and t = T velocity and acceleration are zero; before 0 and after T the
    reference holds the start and end points."""
    T = traj.duration_s
    start, end = traj.sample(0.0), traj.sample(T)
    for r in (start, end):
        np.testing.assert_array_equal(r.velocity_m_s, np.zeros(3))
        np.testing.assert_array_equal(r.acceleration_m_s2, np.zeros(3))
    for t, held in ((-1.0, start), (-1e-9, start), (T + 1e-9, end), (T + 5.0, end)):
        r = traj.sample(t)
        np.testing.assert_array_equal(r.position_m, held.position_m)
        np.testing.assert_array_equal(r.velocity_m_s, np.zeros(3))
    # Continuity into the hold: just inside the ends the reference is nearly at rest.
    eps = 1e-6 * T
    assert np.linalg.norm(traj.sample(eps).position_m - start.position_m) < 1e-9
    assert np.linalg.norm(traj.sample(T - eps).position_m - end.position_m) < 1e-9


def test_closed_paths_end_where_they_start() -> None:
    """The circle and the line (whole cycles) return to their start; the helix descends."""
    for traj in (InclinedCircle(), VerticalLine()):
        np.testing.assert_allclose(
            traj.sample(traj.duration_s).position_m, traj.sample(0.0).position_m, atol=1e-12
        )
    h = Helix()
    assert h.sample(h.duration_s).position_m[2] == pytest.approx(h.z_end_m)
    assert h.sample(0.0).position_m[2] == pytest.approx(h.z_start_m)


@pytest.mark.parametrize("T", [0.5, 1.0, 7.3])
def test_min_jerk_endpoints_and_shape(T: float) -> None:
    """u goes 0 → 1 with u̇ = ü = 0 at both ends, u(T/2) = ½, monotone, u̇ and ü the
    derivatives of u (central differences)."""
    assert min_jerk(0.0, T) == (0.0, 0.0, 0.0)
    assert min_jerk(T, T) == (1.0, 0.0, 0.0)
    assert min_jerk(-1.0, T) == (0.0, 0.0, 0.0)
    assert min_jerk(2 * T, T) == (1.0, 0.0, 0.0)
    u_mid, du_mid, ddu_mid = min_jerk(T / 2, T)
    assert u_mid == pytest.approx(0.5, abs=1e-15)
    assert du_mid == pytest.approx(1.875 / T)  # the peak rate, 15/8 of the mean
    assert ddu_mid == pytest.approx(0.0, abs=1e-12 / T**2)
    eps = 1e-7 * T
    for t_end in (eps, T - eps):
        _, du, ddu = min_jerk(t_end, T)
        assert abs(du) < 1e-10 / T and abs(ddu) < 1e-5 / T**2
    ts = np.linspace(0.0, T, 1001)
    us = [min_jerk(t, T)[0] for t in ts]
    assert all(b >= a for a, b in itertools.pairwise(us))
    h = 1e-5 * T
    for t in np.linspace(0.05 * T, 0.95 * T, 37):
        (u1, du1, _), (u0, du0, _) = min_jerk(t + h, T), min_jerk(t - h, T)
        _, du, ddu = min_jerk(t, T)
        assert (u1 - u0) / (2 * h) == pytest.approx(du, rel=1e-7, abs=1e-9 / T)
        assert (du1 - du0) / (2 * h) == pytest.approx(ddu, rel=1e-6, abs=1e-7 / T**2)


def test_default_geometry_stays_between_its_heights() -> None:
    """Each paper shape spans 4.5–5.5 cm of height within z ∈ [−0.34, −0.285] m (3.5 cm
    above the default table at −0.375 m), as the module documents."""
    for name, cls in PAPER_SHAPES.items():
        z = cls().positions(2000)[:, 2]
        assert z.min() >= -0.34 - 1e-9 and z.max() <= -0.285 + 1e-9, name
        assert 0.045 - 1e-3 <= np.ptp(z) <= 0.055 + 1e-9, (name, np.ptp(z))


def test_point_to_point_between_respects_the_speed() -> None:
    """`between` picks T = max(min_s, distance / speed): the average speed never exceeds it
    and the move goes from start to end along the straight line."""
    a, b = np.array([0.0, 0.0, -0.29]), np.array([0.06, 0.08, -0.31])
    move = PointToPoint.between(a, b, speed_m_s=0.04)
    dist = float(np.linalg.norm(b - a))
    assert move.duration_s == pytest.approx(dist / 0.04)
    np.testing.assert_allclose(move.sample(0.0).position_m, a)
    np.testing.assert_allclose(move.sample(move.duration_s).position_m, b)
    mid = move.sample(0.3 * move.duration_s).position_m
    cross = np.cross(mid - a, b - a)
    assert np.linalg.norm(cross) < 1e-12
    assert PointToPoint.between(a, a + 1e-4, speed_m_s=0.04).duration_s == 0.5
