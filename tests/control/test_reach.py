"""Reachability (control/reach.py): the paper's trajectories need the prismatic joint, far
targets say why, bad targets raise, and a reachable answer is one the arm can hold."""

from __future__ import annotations

import numpy as np
import pytest

from control.allocation import Allocator
from control.model import Robot
from control.reach import solve_reach, static_pressures
from control.trajectories import PAPER_SHAPES


@pytest.fixture(scope="module")
def allocator(robot: Robot) -> Allocator:
    return Allocator(robot.A, robot.pressure_limits_pa)


@pytest.mark.parametrize("shape", list(PAPER_SHAPES))
def test_paper_trajectories_need_the_prismatic_joint(
    robot: Robot, allocator: Allocator, shape: str
) -> None:
    """20 points along each default trajectory: all reachable with the prismatic joint,
    fewer than half with it locked at 0 (fully contracted)."""
    points = PAPER_SHAPES[shape]().positions(20)
    free = [solve_reach(robot, p, allocator=allocator) for p in points]
    locked = [
        solve_reach(robot, p, prismatic_enabled=False, q_p_lock_m=0.0, allocator=allocator)
        for p in points
    ]
    assert all(r.reachable for r in free), [r.reason for r in free if not r.reachable]
    fraction = sum(r.reachable for r in locked) / len(locked)
    print(f"{shape}: reachable with the joint locked at 0: {fraction:.0%}")
    assert fraction < 0.5
    for r in locked:
        if not r.reachable:
            assert "locked at 0.0 cm" in r.reason


def test_a_reachable_answer_can_be_held(robot: Robot, allocator: Allocator) -> None:
    """reachable ⇒ the tip at q is within tol of the target, q within the joint ranges, and
    the static pressures fit the limits and hold q still on the model."""
    stroke = robot.description.prismatic.stroke_m
    for target in ([0.03, 0.01, -0.31], [0.08, -0.05, -0.30], [-0.05, 0.02, -0.34]):
        r = solve_reach(robot, np.array(target), allocator=allocator)
        assert r.reachable, r.reason
        assert r.reason == ""
        assert np.linalg.norm(robot.tip_pose(r.q)[:3, 3] - target) == pytest.approx(r.error_m)
        assert r.error_m <= 0.002
        assert 0.0 <= r.q[0] <= stroke
        p, saturated = static_pressures(robot, allocator, r.q)
        assert not saturated
        np.testing.assert_allclose(p, r.pressure_pa)
        d = robot.dynamics(r.q, np.zeros(5))
        residual = d.A @ p - d.e - d.K @ r.q - d.g
        np.testing.assert_allclose(residual, 0.0, atol=1e-9)


def test_locked_joint_stays_at_its_lock(robot: Robot, allocator: Allocator) -> None:
    """With the joint locked at 3 cm, the answer's q_p is exactly 3 cm."""
    r = solve_reach(
        robot,
        np.array([0.02, 0.01, -0.315]),
        prismatic_enabled=False,
        q_p_lock_m=0.03,
        allocator=allocator,
    )
    assert r.reachable, r.reason
    assert r.q[0] == 0.03


@pytest.mark.parametrize(
    ("target", "at_least_m"),
    [([0.0, 0.0, -0.6], 0.23), ([0.5, 0.0, -0.3], 0.21), ([0.0, 0.0, 0.5], 0.21)],
    ids=["below", "beside", "above"],
)
def test_far_targets_say_how_far(robot: Robot, target: list[float], at_least_m: float) -> None:
    """A target outside the workspace is unreachable with a reason naming the distance of the
    closest point found (at least the distance to the arm's reach: the straight arm ends at
    z = −0.37 m at most, and it is 0.29 m long) and the mode."""
    r = solve_reach(robot, np.array(target))
    assert not r.reachable
    assert "outside the workspace" in r.reason and "cm away" in r.reason
    assert f"{r.error_m * 100:.1f} cm" in r.reason
    assert r.error_m >= at_least_m - 1e-3
    assert np.linalg.norm(robot.tip_pose(r.q)[:3, 3] - target) == pytest.approx(r.error_m)
    assert "with the prismatic joint" in r.reason


def test_target_below_reports_the_exact_distance(robot: Robot) -> None:
    """Straight below the arm the closest point is the straight arm at full extension:
    the reported distance is exactly 23.0 cm for a target at z = −0.6 m."""
    r = solve_reach(robot, np.array([0.0, 0.0, -0.6]))
    assert r.error_m == pytest.approx(0.23, abs=1e-4)
    assert "23.0 cm away" in r.reason


@pytest.mark.parametrize(
    "target",
    [[np.nan, 0.0, -0.3], [0.0, np.inf, -0.3], [0.0, 0.0, -np.inf], [0.0, 0.0], [[0.0] * 3]],
    ids=["nan", "inf", "-inf", "short", "2d"],
)
def test_bad_targets_raise(robot: Robot, target: list) -> None:
    """Non-finite or wrongly shaped targets raise ValueError."""
    with pytest.raises(ValueError, match="3 finite numbers"):
        solve_reach(robot, np.array(target, dtype=float))


@pytest.mark.parametrize("z", [-0.2856, -0.288])
def test_on_axis_target_above_the_contracted_tip_is_reachable(
    robot: Robot, allocator: Allocator, z: float
) -> None:
    """A point on the mount's axis 2–4 mm above the contracted straight tip (z = −0.29 m) is
    reachable by an S-bend within the limits, and solve_reach says so."""
    # The witness: q = (0, a, 0, −b, 0) with the tip back on the axis at height z.
    q_witness = solve_reach(
        robot, np.array([0.0, 0.0, z]), q_start=np.array([0.0, 0.4, 0.0, -0.4, 0.0])
    ).q
    tip = robot.tip_pose(q_witness)[:3, 3]
    assert np.linalg.norm(tip - [0.0, 0.0, z]) < 0.002
    assert not static_pressures(robot, allocator, q_witness)[1]
    r = solve_reach(robot, np.array([0.0, 0.0, z]), allocator=allocator)
    assert r.reachable, r.reason
