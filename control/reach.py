"""Reachability of a tip target: inverse kinematics plus a static pressure check.

A target is reachable when some configuration within the joint ranges (prismatic stroke or
its locked extension; bends up to `bend_limit_rad`) puts the tip within `tol_m` of it and
the pressures that hold that configuration still, K q + g(q) + e = A p, fit within the
channel limits. The IK is damped least squares from several starts, with a nullspace pull
toward the straight arm so the solution found is the least bent (and least pressurized).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from control.allocation import Allocator
from control.model import Robot

Array = NDArray[np.float64]


class Reach(NamedTuple):
    """Answer of `solve_reach`."""

    reachable: bool
    q: Array
    """Best configuration found."""
    error_m: float
    """Distance from the target to the tip at `q` [m]."""
    pressure_pa: Array
    """Static pressures that hold `q`."""
    reason: str
    """Why not reachable (empty when reachable)."""


def static_pressures(robot: Robot, allocator: Allocator, q: Array) -> tuple[Array, bool]:
    """Pressures holding `q` at rest and whether they saturate a channel."""
    dyn = robot.dynamics(q, np.zeros(robot.nq))
    tau = dyn.K @ q + dyn.g
    alloc = allocator.allocate(tau, robot.pam.zero_force_pressure_pa(float(q[0]), 0.0))
    return alloc.pressure_pa, alloc.saturated


def _dls_step(J: Array, err: Array, q_cols: Array, cols: list[int]) -> Array:
    """Damped least-squares step toward the target, with a nullspace pull of the bends to 0."""
    Jp = J.T @ np.linalg.inv(J @ J.T + 1e-6 * np.eye(3))
    posture = -0.2 * q_cols
    if cols[0] == 0:
        posture[0] = 0.0  # the prismatic extension is free in the nullspace
    return Jp @ err + (np.eye(len(cols)) - Jp @ J) @ posture


def solve_reach(
    robot: Robot,
    target_m: Array,
    q_start: Array | None = None,
    *,
    prismatic_enabled: bool = True,
    q_p_lock_m: float | None = None,
    tol_m: float = 0.002,
    bend_limit_rad: float = 1.6,
    iterations: int = 60,
    allocator: Allocator | None = None,
) -> Reach:
    """Find whether `target_m` (3,) can be reached and held, and how."""
    target = np.asarray(target_m, dtype=float)
    if target.shape != (3,) or not np.isfinite(target).all():
        raise ValueError("target must be 3 finite numbers [m]")
    allocator = allocator or Allocator(robot.A, robot.pressure_limits_pa)
    stroke = robot.description.prismatic.stroke_m
    nq = robot.nq
    lock = None if prismatic_enabled else (q_p_lock_m if q_p_lock_m is not None else 0.0)
    lo = np.full(nq, -bend_limit_rad)
    hi = np.full(nq, bend_limit_rad)
    lo[0], hi[0] = (0.0, stroke) if lock is None else (lock, lock)
    seeds = []
    if q_start is not None:
        seeds.append(np.clip(np.asarray(q_start, dtype=float), lo, hi))
    # Starts: each end and the middle of the stroke (unless locked), straight and bent toward
    # the target's side either way (a straight arm is a singular start for lateral targets).
    # A target on the axis has no side: pick +x (any plane will do by symmetry), else every
    # bent start collapses to the straight arm, where the gradient toward "up" vanishes.
    radial = float(np.hypot(target[0], target[1]))
    side = np.array([target[0], target[1]]) / radial if radial > 1e-9 else np.array([1.0, 0.0])
    extensions = (0.5 * stroke, 0.0, stroke) if lock is None else (lock,)
    for bend in (0.0, 0.4, -0.4):
        for q_p in extensions:
            s = np.zeros(nq)
            s[0] = q_p
            s[1], s[2] = bend * side[0], bend * side[1]
            s[3], s[4] = -bend * side[0], -bend * side[1]
            seeds.append(s)
    free = slice(0, nq) if lock is None else slice(1, nq)
    best: Reach | None = None
    for q in seeds:
        q = q.copy()
        stalled, last = 0, np.inf
        for _ in range(iterations):
            err = target - robot.tip_pose(q)[:3, 3]
            dist = float(np.linalg.norm(err))
            if dist < 0.1 * tol_m:
                break
            stalled = stalled + 1 if dist > last - 1e-5 else 0
            if stalled >= 5:  # no progress: a boundary or limit holds it
                break
            last = min(last, dist)
            J_full = robot.tip_jacobian(q)
            cols = list(range(nq)[free])
            dq = _dls_step(J_full[:, cols], err, q[cols], cols)
            # Active set: a prismatic joint at an end of its stroke that the step pushes
            # further out leaves the problem for this step (else the clip eats the motion).
            if cols[0] == 0 and ((q[0] <= lo[0] and dq[0] < 0) or (q[0] >= hi[0] and dq[0] > 0)):
                cols = cols[1:]
                dq = _dls_step(J_full[:, cols], err, q[cols], cols)
            full = np.zeros(nq)
            full[cols] = dq
            dq = full[free]
            step = float(np.linalg.norm(dq))
            if step > 0.3:
                dq *= 0.3 / step
            q[free] = np.clip(q[free] + dq, lo[free], hi[free])
        error = float(np.linalg.norm(target - robot.tip_pose(q)[:3, 3]))
        pressure, saturated = static_pressures(robot, allocator, q)
        if error > tol_m:
            reason = (
                f"outside the workspace: the closest point reached is {error * 100:.1f} cm away"
            )
            ok = False
        elif saturated:
            reason = "holding it needs more pressure than the channel limits allow"
            ok = False
        else:
            reason, ok = "", True
        candidate = Reach(ok, q, error, pressure, reason)
        if ok:
            return candidate
        if best is None or error < best.error_m:
            best = candidate
    assert best is not None
    mode = (
        "with the prismatic joint"
        if lock is None
        else f"with the prismatic joint locked at {lock * 100:.1f} cm"
    )
    return best._replace(reason=f"{best.reason} ({mode})")
