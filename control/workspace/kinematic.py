"""The paper's workspace set: forward kinematics over the bends the chambers can reach.

Each segment's bending vector (θx, θy) is sampled uniformly over the set its three chambers
reach at their pressure limit against the segment's stiffness, without gravity or load: with
chamber k at 120°·k (`control.model.actuation_matrix`), K θ = A p for p ∈ [0, p_max]³ is a
regular hexagon in θ with corners at multiples of 60° (one chamber at the limit, or two
neighbours), of circumradius a·p_max/k (a: the chamber's moment per pressure, k: the bending
stiffness). Derived from the description, no range chosen. The stage's extension is uniform
over [0, stroke] with the prismatic joint, 0 without. Gravity and load are what
`control.workspace.statics` adds (the `statics` method).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from control.description import RobotDescription
from control.model import Robot

Array = NDArray[np.float64]
_SQRT3 = math.sqrt(3.0)


def bend_ranges_rad(description: RobotDescription) -> list[float]:
    """Per segment, the bend [rad] one chamber at its pressure limit holds against the
    segment's stiffness, without gravity: a·p_max / k (the hexagon's circumradius)."""
    return [
        s.chamber_moment_m3 * s.chamber_pressure_limit_pa / s.stiffness_nm_per_rad
        for s in description.segments
    ]


def in_bend_hexagon(theta_x: Array, theta_y: Array, radius_rad: float) -> NDArray[np.bool_]:
    """Whether bending vectors lie in the reachable hexagon of circumradius `radius_rad`
    (corners at multiples of 60° from +θx)."""
    ax, ay = np.abs(theta_x), np.abs(theta_y)
    return (ay <= 0.5 * _SQRT3 * radius_rad) & (_SQRT3 * ax + ay <= _SQRT3 * radius_rad)


def kinematic_configurations(robot: Robot, n: int, prismatic: bool, seed: int) -> Array:
    """`n` configurations (n, nq): each segment's bend uniform over its reachable hexagon,
    q_p uniform over [0, stroke] [m] if `prismatic`, else 0. The bends do not depend on
    `prismatic` (one seed gives the same arm poses in both modes)."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    description = robot.description
    bends_rng, stage_rng = np.random.default_rng([seed, 0]), np.random.default_rng([seed, 1])
    Q = np.zeros((n, description.nq))
    for i, radius in enumerate(bend_ranges_rad(description)):
        filled = 0
        while filled < n:  # uniform on the bounding square, kept inside (65 % are)
            batch = bends_rng.uniform(-radius, radius, size=(max(2 * (n - filled), 64), 2))
            inside = batch[in_bend_hexagon(batch[:, 0], batch[:, 1], radius)][: n - filled]
            Q[filled : filled + inside.shape[0], 1 + 2 * i : 3 + 2 * i] = inside
            filled += inside.shape[0]
    if prismatic:
        Q[:, 0] = stage_rng.uniform(0.0, description.prismatic.stroke_m, n)
    return Q
