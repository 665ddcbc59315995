"""Task-space inverse-dynamics controller with bounded pressure allocation (paper eqs. 5–8).

`Controller.step` turns the measured state and a `Reference` into channel pressures: a
saturated task-space PID, a damped pseudo-inverse with a nullspace posture term, inverse
dynamics, then `control.allocation` with the PAM fed its static pressure; it also reports
saturation and targets it cannot reach. `Gains` holds every gain and limit.

Why: docs/architecture.md, "Controller".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from control.allocation import Allocation, Allocator
from control.estimator import AlphaBetaFilter
from control.jit import jit
from control.linalg import matvec
from control.model import Robot

Array = NDArray[np.float64]


@jit("f8(f8[:, :])")
def smallest_eigenvalue_sym3(m: Array) -> float:
    """Smallest eigenvalue of a symmetric 3×3 matrix (trigonometric closed form)."""
    p1 = m[0, 1] ** 2 + m[0, 2] ** 2 + m[1, 2] ** 2
    tr = (m[0, 0] + m[1, 1] + m[2, 2]) / 3.0
    if p1 < 1e-30:
        return min(m[0, 0], m[1, 1], m[2, 2])
    p2 = (m[0, 0] - tr) ** 2 + (m[1, 1] - tr) ** 2 + (m[2, 2] - tr) ** 2 + 2.0 * p1
    p = math.sqrt(p2 / 6.0)
    b = (m - tr * np.eye(3)) / p
    det_b = (
        b[0, 0] * (b[1, 1] * b[2, 2] - b[1, 2] * b[2, 1])
        - b[0, 1] * (b[1, 0] * b[2, 2] - b[1, 2] * b[2, 0])
        + b[0, 2] * (b[1, 0] * b[2, 1] - b[1, 1] * b[2, 0])
    )
    phi = math.acos(min(1.0, max(-1.0, det_b / 2.0))) / 3.0
    return tr + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)


@jit("f8[:, :](f8[:, :])")
def inverse3(m: Array) -> Array:
    """Inverse of a regular 3×3 matrix by its adjugate, computed on the matrix scaled to a
    largest entry of 1 (inv(M) = inv(M/s)/s): entries near 1e-250 or 1e250 would under- or
    overflow the determinant, the cube of their size."""
    s = np.abs(m).max()
    if s == 0.0 or not math.isfinite(s):
        return np.full((3, 3), np.nan)
    n = m / s
    a, b, c = n[0, 0], n[0, 1], n[0, 2]
    d, e, f = n[1, 0], n[1, 1], n[1, 2]
    g, h, i = n[2, 0], n[2, 1], n[2, 2]
    A, B, C = e * i - f * h, -(d * i - f * g), d * h - e * g
    det = a * A + b * B + c * C
    out = np.empty((3, 3))
    out[0, 0], out[0, 1], out[0, 2] = A, -(b * i - c * h), b * f - c * e
    out[1, 0], out[1, 1], out[1, 2] = B, a * i - c * g, -(a * f - c * d)
    out[2, 0], out[2, 1], out[2, 2] = C, -(a * h - b * g), a * e - b * d
    return out / (det * s)


@jit("f8[:, :](f8[:, :], f8, f8)")
def damped_pinv(J: Array, singular_m: float, damping_m: float) -> Array:
    """Jᵀ(JJᵀ + λ²I)⁻¹ for J (3, n), the SVD form V·σ/(σ² + λ²)·Uᵀ, with damping λ that
    grows from 0 to `damping_m` as σ_min falls from `singular_m` to 0 [m]."""
    n = J.shape[1]
    M = np.zeros((3, 3))  # its eigenvalues are the squared singular values of J
    for r in range(3):
        for c in range(3):
            acc = 0.0
            for k in range(n):
                acc += J[r, k] * J[c, k]
            M[r, c] = acc
    s_min2 = max(smallest_eigenvalue_sym3(M), 0.0)
    lam2 = 1e-12
    if s_min2 < singular_m**2:
        lam2 += damping_m**2 * (1.0 - s_min2 / singular_m**2)
    for r in range(3):
        M[r, r] += lam2
    inv = inverse3(M)
    out = np.zeros((n, 3))
    for k in range(n):
        for c in range(3):
            acc = 0.0
            for r in range(3):
                acc += J[r, k] * inv[r, c]
            out[k, c] = acc
    return out


@jit("Tuple((f8[:], f8[:], f8, f8[:]))(f8[:, :], " + "f8[:], " * 9 + "f8, " * 6 + "f8)")
def _task_terms(
    J: Array,
    jdot_qdot: Array,
    q: Array,
    q_dot: Array,
    x: Array,
    x_ref: Array,
    x_dot_ref: Array,
    x_ddot_ff: Array,
    integral: Array,
    posture: Array,
    kp: float,
    kd: float,
    ki: float,
    max_error_m: float,
    max_accel_m_s2: float,
    null_kp: float,
    null_kd: float,
) -> tuple[Array, Array, float, Array]:
    """The task-space side of a step: (bias = ẍ_ref − J̇q̇, nullspace acceleration, distance
    to the target [m], the saturated error [m]).

    ẍ_ref = ẍ_ff + kp·e_sat + kd·(ẋ_ref − Jq̇) + ki·∫e, bounded in norm by `max_accel_m_s2`;
    e_sat is the error cut to `max_error_m`. The nullspace term pulls the bends toward the
    posture and damps every joint; the prismatic joint is free in the nullspace.
    """
    err = x_ref - x
    dist = math.sqrt(err[0] ** 2 + err[1] ** 2 + err[2] ** 2)
    err_sat = err if dist <= max_error_m else err * (max_error_m / dist)
    x_ddot = x_ddot_ff + kp * err_sat + kd * (x_dot_ref - matvec(J, q_dot)) + ki * integral
    norm = math.sqrt(x_ddot[0] ** 2 + x_ddot[1] ** 2 + x_ddot[2] ** 2)
    if norm > max_accel_m_s2:
        x_ddot = x_ddot * (max_accel_m_s2 / norm)
    null = -null_kp * (q - posture) - null_kd * q_dot
    null[0] = -null_kd * q_dot[0]
    return x_ddot - jdot_qdot, null, dist, err_sat


@jit("f8[:](f8[:, :], f8[:], f8[:], f8, f8)")
def _resolve(J: Array, bias: Array, null: Array, singular_m: float, damping_m: float) -> Array:
    """q̈ = J⁺·bias + (I − J⁺J)·null with the damped pseudo-inverse J⁺ (`damped_pinv`)."""
    Jp = damped_pinv(J, singular_m, damping_m)
    return matvec(Jp, bias - matvec(J, null)) + null


@jit("f8[:](f8[:, :], f8[:, :], f8[:, :], f8[:], f8[:], f8[:], f8[:], f8[:])")
def _inverse_dynamics(
    B: Array, K: Array, D: Array, c: Array, g: Array, q: Array, q_dot: Array, q_ddot: Array
) -> Array:
    """τ = B q̈ + K q + D q̇ + c + g."""
    return matvec(B, q_ddot) + matvec(K, q) + matvec(D, q_dot) + c + g


@jit("void(f8[:], f8[:], f8, f8)")
def _integrate(integral: Array, err: Array, dt_s: float, limit: float) -> None:
    """integral += err·dt_s in place, each entry clamped to [−limit, limit]."""
    for k in range(integral.shape[0]):
        integral[k] = min(max(integral[k] + err[k] * dt_s, -limit), limit)


@dataclass(frozen=True)
class Gains:
    """Controller gains and limits (SI units)."""

    kp: float = 150.0
    """Task stiffness [1/s²] (the lab's OSC used 120–170)."""
    kd: float = 20.0
    """Task damping [1/s]."""
    ki: float = 200.0
    """Task integral gain [1/s³]."""
    integral_limit_m_s: float = 0.05
    """Bound on each component of ∫e dt [m·s]."""
    integral_leak_s: float = 1.0
    """Time constant with which the integral decays while allocation saturates [s]."""
    max_error_m: float = 0.04
    """Position error is saturated at this length (paper: gains saturate) [m]."""
    max_accel_m_s2: float = 6.0
    """Bound on |ẍ_ref| [m/s²]."""
    null_kp: float = 800
    """Nullspace pull toward the posture [1/s²] (why 800: docs/architecture.md,
    "Controller")."""
    null_kd: float = 30
    """Nullspace damping, the paper's τ_null = −k_d q̇ [1/s]."""
    damping_m: float = 0.03
    """Largest damping λ of the pseudo-inverse, used when σ_min → 0 [m]."""
    singular_m: float = 0.05
    """σ_min below which damping starts [m]."""
    prismatic_kp: float = 400.0
    """Holding the locked prismatic joint [1/s²]."""
    prismatic_kd: float = 40.0
    stop_margin_m: float = 0.001
    """Within this of an end stop the prismatic joint counts as at the stop [m]."""
    stall_s: float = 1.0
    """Saturated allocation (or the prismatic joint held at an end stop) for this long
    without getting closer → target unreachable [s]."""
    reached_m: float = 0.002
    """Within this of the target it counts as reached, never as a stall [m]."""
    stop_stall_m: float = 0.01
    """Held at an end stop (allocation unsaturated), only this far from the target or farther
    counts as a stall: closer, the arm may still get there on its own, e.g. by the S-bend a
    point just above the contracted tip needs (the vertical line's start) [m]."""
    pam_observer_hz: float = 8.0
    """Bandwidth of the stage-velocity observer behind the PAM feedforward [Hz]."""
    pam_mode_time_s: float = 0.05
    """Lag with which the PAM's actuation mode follows eq. 2's velocity rule [s]."""
    pam_observer_reset_m: float = 0.005
    """A measured extension this far from the observer's prediction restarts it [m]."""


class Reference(NamedTuple):
    """Desired tip motion in the world [m, m/s, m/s²]."""

    position_m: Array
    velocity_m_s: Array
    acceleration_m_s2: Array

    @staticmethod
    def hold(position_m: Array) -> Reference:
        p = np.asarray(position_m, dtype=float)
        return Reference(p.copy(), np.zeros(3), np.zeros(3))


class ControlOutput(NamedTuple):
    """One step's result."""

    pressure_pa: Array
    allocation: Allocation
    p_world_tip: Array
    tip_error_m: float
    q_ddot_ref: Array
    unreachable: bool
    """The target could not be reached (saturated without progress for `stall_s`)."""


@dataclass
class Controller:
    """Stateful controller (integral, stall detection); one per control loop."""

    robot: Robot
    gains: Gains = field(default_factory=Gains)
    prismatic_enabled: bool = True
    q_p_lock_m: float = 0.0
    posture: Array | None = None

    def __post_init__(self) -> None:
        self.allocator = Allocator(self.robot.A, self.robot.pressure_limits_pa)
        if self.posture is None:
            self.posture = np.zeros(self.robot.nq)
            self.posture[0] = 0.5 * self.robot.description.prismatic.stroke_m
        self.posture = np.asarray(self.posture, dtype=float)
        self._integral = np.zeros(3)
        self._stall_s = 0.0
        self._best_error = math.inf
        self.unreachable = False
        # PAM actuation-mode tracking: stage extension and velocity, mode weight, and the
        # prismatic acceleration the last command asked for, the observer gains per step length.
        self._pam_x: float | None = None
        self._pam_v = 0.0
        self._pam_w = 0.0
        self._observer: tuple[float, AlphaBetaFilter] | None = None
        self._pam_a = 0.0

    def set_prismatic(self, enabled: bool, q_p_m: float) -> None:
        """Enable the prismatic joint, or lock it at extension `q_p_m` [m]."""
        stroke = self.robot.description.prismatic.stroke_m
        self.prismatic_enabled = enabled
        self.q_p_lock_m = min(max(q_p_m, 0.0), stroke)
        self.reset()

    def reset(self) -> None:
        """Forget the integral and stall state (new target, re-arm, mode change)."""
        self._integral[:] = 0.0
        self._stall_s = 0.0
        self._best_error = math.inf
        self.unreachable = False

    def step(
        self,
        q: Array,
        q_dot: Array,
        reference: Reference,
        dt_s: float,
        p_world_tip: Array | None = None,
    ) -> ControlOutput:
        """Pressures for one control period. `p_world_tip`: measured tip (else the model's)."""
        g = self.gains
        robot = self.robot
        stop: float | None = None
        # Float arrays for the compiled terms (callers may hand lists or integer arrays).
        q, q_dot = np.asarray(q, dtype=float), np.asarray(q_dot, dtype=float)
        ref_p, ref_v, ref_a = (np.asarray(v, dtype=float) for v in reference)
        up = robot.update(q, q_dot)
        B, c, grav, K, D, _, _ = up.dynamics
        J = up.J_tip
        x = up.T_world_tip[:3, 3] if p_world_tip is None else np.asarray(p_world_tip, float)
        bias, null, dist, err_sat = _task_terms(
            J,
            up.Jdot_qdot_tip,
            q,
            q_dot,
            x,
            ref_p,
            ref_v,
            ref_a,
            self._integral,
            self.posture,
            g.kp,
            g.kd,
            g.ki,
            g.max_error_m,
            g.max_accel_m_s2,
            g.null_kp,
            g.null_kd,
        )
        q_ddot = np.zeros(robot.nq)
        if self.prismatic_enabled:
            q_ddot = _resolve(J, bias, null, g.singular_m, g.damping_m)
            stop = self._prismatic_stop(float(q[0]), float(q_ddot[0]))
        if not self.prismatic_enabled or stop is not None:
            # Locked, or at an end stop and asked to go beyond it: hold the joint (at the
            # stop) and do the task with the arm alone.
            hold = self.q_p_lock_m if not self.prismatic_enabled else stop
            q_ddot[0] = g.prismatic_kp * (hold - q[0]) - g.prismatic_kd * q_dot[0]
            arm_bias = bias - J[:, 0] * q_ddot[0]
            q_ddot[1:] = _resolve(J[:, 1:], arm_bias, null[1:], g.singular_m, g.damping_m)
        tau = _inverse_dynamics(B, K, D, c, grav, q, q_dot, q_ddot)
        p0 = self._pam_zero_force_pa(float(q[0]), float(q_dot[0]), dt_s)
        alloc = self.allocator.allocate(tau, p0)
        self._pam_a = float(q_ddot[0])
        if alloc.saturated:  # the stage gets what was delivered, not what was asked
            self._pam_a -= float(np.linalg.solve(B, alloc.unmet)[0])
        constrained = alloc.saturated or (stop is not None and dist >= g.stop_stall_m)
        self._track_progress(dist, alloc.saturated, constrained, dt_s, err_sat)
        return ControlOutput(alloc.pressure_pa, alloc, x, dist, q_ddot, self.unreachable)

    def _pam_zero_force_pa(self, q_p: float, q_p_dot: float, dt_s: float) -> float:
        """p₀ of eq. 3 with the tracked actuation mode [Pa] (docs/architecture.md, "Controller").

        On the first step (or after a jump) the mode is eq. 2's weight of the measured
        velocity, so p₀ is then exactly `PamModel.zero_force_pressure_pa(q_p, q̇_p)`.
        """
        g = self.gains
        pam = self.robot.pam
        x_prev = self._pam_x
        if x_prev is not None:
            a = self._pam_a
            x_pred = x_prev + self._pam_v * dt_s + 0.5 * a * dt_s * dt_s
            v_pred = self._pam_v + a * dt_s
            r = q_p - x_pred
        if x_prev is None or abs(r) > g.pam_observer_reset_m:
            self._pam_x, self._pam_v = q_p, q_p_dot
            self._pam_w = pam.contraction_weight(q_p_dot)
        else:
            gains = self._observer_gains(dt_s)
            self._pam_x = x_pred + gains.alpha * r
            self._pam_v = v_pred + gains.beta / dt_s * r
            target = pam.contraction_weight(self._pam_v)
            lag = min(1.0, dt_s / g.pam_mode_time_s) if g.pam_mode_time_s > 0 else 1.0
            self._pam_w += (target - self._pam_w) * lag
        w = self._pam_w
        p_s = w * pam.contraction_pa(q_p) + (1.0 - w) * pam.relaxation_pa(q_p)
        return p_s - pam.weight_pressure_pa

    def _observer_gains(self, dt_s: float) -> AlphaBetaFilter:
        """The stage observer's gains at step `dt_s`, computed once per step length."""
        cached = self._observer
        if cached is None or cached[0] != dt_s:
            gains = AlphaBetaFilter.tuned(self.gains.pam_observer_hz, 1.0 / dt_s)
            cached = self._observer = (dt_s, gains)
        return cached[1]

    def _prismatic_stop(self, q_p: float, q_p_ddot: float) -> float | None:
        """The end stop the prismatic joint is at and pushed beyond, else None [m]."""
        stroke = self.robot.description.prismatic.stroke_m
        margin = self.gains.stop_margin_m
        if q_p <= margin and q_p_ddot < 0.0:
            return 0.0
        if q_p >= stroke - margin and q_p_ddot > 0.0:
            return stroke
        return None

    def _track_progress(
        self, dist: float, saturated: bool, constrained: bool, dt_s: float, err: Array
    ) -> None:
        g = self.gains
        if saturated:  # anti-windup: let the integral leak instead of growing
            self._integral *= max(0.0, 1.0 - dt_s / g.integral_leak_s)
        else:
            _integrate(self._integral, err, dt_s, g.integral_limit_m_s)
        # Stall detection: constrained (allocation saturated, or the prismatic joint held at
        # an end stop the task pushes beyond), not at the target, and no new best distance
        # (by 1 mm) for `stall_s`. Unconstrained steps without progress count down rather
        # than reset, so mocap noise flickering the end-stop test does not hide a stall.
        if dist <= g.reached_m or dist <= self._best_error - 0.001:
            self._stall_s = 0.0
        elif constrained:
            self._stall_s += dt_s
        else:
            self._stall_s = max(0.0, self._stall_s - dt_s)
        self._best_error = min(self._best_error, dist)
        if self._stall_s >= g.stall_s:
            self.unreachable = True
