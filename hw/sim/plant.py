"""The simulated arm: a model with the plant's own parameters, integrated at a fixed step.

Two arm models (`PlantConfig.arm_model`): `pcc`, the controller's own PCC model with the
plant's parameters, and `rod`, each segment N elastic links (hw/sim/rod.py), whose shape under
gravity and load is not an arc. Everything else (valves, PAMs, shaft, contact, gripper) is the
same for both.

Per step (semi-implicit Euler, dt ≤ 1 ms):
  valves    ṗ = clip((p_set − p)/τ_v, ±slew), p ∈ [0, limit] per channel;
  PAMs      the actuation-mode weight w ∈ [0, 1] (1 = contraction curve) follows the
            velocity rule of eq. 2 with a lag, so the hysteresis has memory at standstill;
  arm       B q̈ = A p − K q − D q̇ − c − g − e(w) − friction + J_tipᵀ f_tip; the rod's
            K and D are taken at the step's end (linearly implicit: B + dt·D + dt²·K on the
            left), as its short links' local modes are far faster than 1/dt;
  contact   a penalty spring-damper keeps the tip (or the held object's bottom) above the
            table; a held object's weight hangs on the tip;
  stops     the prismatic joint stops inelastically at 0 and at the stroke.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from control.description import RobotDescription
from control.jit import jit
from control.linalg import matvec, solve
from control.model import Robot
from hw.scene import Scene, default_scene
from hw.sim.config import MEASURED_CHAMBER_MATRIX, PlantConfig, plant_description
from hw.sim.rod import RodArm

Array = NDArray[np.float64]


def _plant_actuation(robot: Robot, config: PlantConfig) -> Array:
    A = robot.A.copy()
    if config.measured_chamber_matrix:
        for i, seg in enumerate(robot.description.segments):
            for k in range(3):
                A[1 + 2 * i, 3 * i + k] = -seg.chamber_moment_m3 * MEASURED_CHAMBER_MATRIX[0][k]
                A[2 + 2 * i, 3 * i + k] = -seg.chamber_moment_m3 * MEASURED_CHAMBER_MATRIX[1][k]
    return A


@jit("f8[:](f8[:], f8[:], f8[:], f8, f8)")
def _valve_step(
    setpoint: Array, pressure: Array, limits: Array, gain: float, max_dp: float
) -> Array:
    """The valves' pressures one step on: first order toward the setpoints (`gain` = dt/τ),
    each change within ±`max_dp`, each pressure within [0, limit] [Pa]."""
    out = np.empty(pressure.shape[0])
    for k in range(pressure.shape[0]):
        dp = min(max((setpoint[k] - pressure[k]) * gain, -max_dp), max_dp)
        out[k] = min(max(pressure[k] + dp, 0.0), limits[k])
    return out


@jit("f8[:](f8[:, :], f8[:], f8[:], f8[:], f8[:], f8[:], f8[:])")
def _joint_forces(
    A: Array, pressure: Array, K: Array, D: Array, q_k: Array, q_dot: Array, h: Array
) -> Array:
    """τ = A p − K q_k − D q̇ − h, with K and D diagonal (as vectors)."""
    tau = matvec(A, pressure)
    for k in range(tau.shape[0]):
        tau[k] = tau[k] - K[k] * q_k[k] - D[k] * q_dot[k] - h[k]
    return tau


@jit("Tuple((f8[:], f8[:]))(f8[:], f8[:], f8[:], f8)")
def _euler(q: Array, q_dot: Array, q_ddot: Array, dt: float) -> tuple[Array, Array]:
    """Semi-implicit Euler: q̇ += dt·q̈, then q += dt·q̇ (new arrays)."""
    v = q_dot + dt * q_ddot
    return q + dt * v, v


class PccArm:
    """The controller's PCC model with the plant's parameters; q = [q_p, θx1, θy1, …]."""

    implicit = False
    """Explicit stiffness and damping: the PCC chain's modes are slow against 1 kHz."""

    def __init__(self, robot: Robot) -> None:
        self.robot = robot
        self.nq = robot.nq
        self.K = np.diag(robot.K).copy()
        self.D = np.diag(robot.D).copy()

    def forward_terms(self, q: Array, q_dot: Array) -> tuple[Array, Array, Array, Array]:
        return self.robot.forward_terms(q, q_dot)

    def bends(self, q: Array) -> Array:
        return q

    def forces_of(self, tau_pcc: Array) -> Array:
        """Generalized forces of this arm from PCC ones (the same coordinates here)."""
        return tau_pcc

    def tip_position(self, q: Array) -> Array:
        return self.robot.tip_pose(q)[:3, 3]

    def body_poses(self, q: Array) -> dict[str, Array]:
        return self.robot.body_poses(q)


class SimPlant:
    """State and stepping of the simulated arm, its valves and its scene.

    `q`, `q_dot`, `q_ddot` are the arm model's coordinates (`pcc_q()` gives the PCC
    coordinates of either: the rod's segments' total bends); q[0] is the stage for both.
    """

    def __init__(
        self,
        description: RobotDescription,
        config: PlantConfig | None = None,
        scene: Scene | None = None,
    ) -> None:
        self.config = config or PlantConfig()
        true_description = plant_description(description, self.config)
        self.robot = Robot(true_description)
        """The PCC model of the plant's parameters (channels, PAM curves, limits)."""
        self.arm: PccArm | RodArm
        if self.config.arm_model == "rod":
            self.arm = RodArm(true_description, self.config.rod_links)
        else:
            self.arm = PccArm(self.robot)
        self.A = self.arm.forces_of(_plant_actuation(self.robot, self.config))
        self.K, self.D = self.arm.K, self.arm.D
        self.scene = scene if scene is not None else default_scene()
        self.limits_pa = self.robot.pressure_limits_pa.copy()
        nq, nc = self.arm.nq, self.robot.n_channels
        self.t_s = 0.0
        self.q = np.zeros(nq)
        # Vented PAMs: the stage rests at the bottom of its stroke, or where the tip meets the
        # table if that comes first.
        z_tip_contracted = float(self.arm.tip_position(self.q)[2])
        self.q[0] = min(
            description.prismatic.stroke_m, max(0.0, z_tip_contracted - self.scene.table_z_m)
        )
        self.q_dot = np.zeros(nq)
        self.q_ddot = np.zeros(nq)
        self.pressure_pa = np.zeros(nc)
        self.setpoint_pa = np.zeros(nc)
        self.gripper_closed = False
        self.pam_mode = 0.0  # 1 = contraction curve, 0 = relaxation curve
        self._stroke = description.prismatic.stroke_m
        self._gravity = description.gravity_m_s2

    # --- inputs ---------------------------------------------------------------------------
    def command(self, pressure_pa: Sequence[float], gripper_closed: bool) -> None:
        """New valve setpoints; each channel is clamped to [0, limit], non-finite → 0."""
        p = np.asarray(pressure_pa, dtype=float)
        if p.shape != self.setpoint_pa.shape:
            raise ValueError(f"need {self.setpoint_pa.size} channels, got {p.shape}")
        p = np.where(np.isfinite(p), p, 0.0)
        self.setpoint_pa = np.clip(p, 0.0, self.limits_pa)
        if bool(gripper_closed) != self.gripper_closed:
            self.gripper_closed = bool(gripper_closed)
            self.scene.set_gripper(self.gripper_closed, self.tip_position_m())

    def vent(self) -> None:
        """Safe state: all setpoints to 0 Pa (the gripper keeps its state)."""
        self.setpoint_pa = np.zeros_like(self.setpoint_pa)

    # --- dynamics -------------------------------------------------------------------------
    def accelerations(self, q: Array, q_dot: Array, pressure_pa: Array) -> Array:
        """q̈ of the plant at a state and applied channel pressures (no valve dynamics); for
        the rod, the step's q̈ with stiffness and damping taken at the step's end (so it
        depends on dt), which `step` integrates."""
        cfg = self.config
        B, h, J_tip, p_tip = self.arm.forward_terms(q, q_dot)
        p = np.asarray(pressure_pa, dtype=float)
        if self.arm.implicit:
            dt = cfg.dt_s
            B = B + np.diag(dt * self.D + dt * dt * self.K)
            tau = _joint_forces(self.A, p, self.K, self.D, q + dt * q_dot, q_dot, h)
        else:
            tau = _joint_forces(self.A, p, self.K, self.D, q, q_dot, h)
        # PAM elastic force with the lagged actuation mode (eq. 2 with memory).
        pam = self.robot.pam
        p0 = (
            self.pam_mode * pam.contraction_pa(q[0])
            + (1.0 - self.pam_mode) * pam.relaxation_pa(q[0])
            - pam.weight_pressure_pa
        )
        tau[0] -= self.A[0, -1] * p0
        if cfg.piston_friction_n > 0 or cfg.piston_viscous_ns_per_m > 0:
            v = q_dot[0]
            tau[0] -= cfg.piston_friction_n * math.tanh(v / cfg.friction_velocity_m_s)
            tau[0] -= cfg.piston_viscous_ns_per_m * v
        self._bend_limit(q, tau)
        f_tip = self._tip_force(p_tip, J_tip @ q_dot)
        if f_tip is not None:
            tau += J_tip.T @ f_tip
        # At an end stop the stop's reaction holds the stage (q̈_p = 0) whenever the free
        # motion would push into it; the arm then moves with the stage fixed. Solved the
        # constrained way first: with B a_c = τ + e₀λ, the free a₀ = −λ (B⁻¹)₀₀ and
        # (B⁻¹)₀₀ > 0, so the stop holds iff its reaction λ points out of it — one solve
        # instead of two while the stage rests at a stop (the common case).
        at_top = q[0] <= 0.0 and q_dot[0] <= 0.0
        at_bottom = q[0] >= self._stroke and q_dot[0] >= 0.0
        if at_top or at_bottom:
            arm = solve(B[1:, 1:], tau[1:])
            reaction = float(B[0, 1:] @ arm) - tau[0]
            if (at_top and reaction > 0.0) or (at_bottom and reaction < 0.0):
                q_ddot = np.zeros_like(tau)
                q_ddot[1:] = arm
                return q_ddot
        return solve(B, tau)

    def _bend_limit(self, q: Array, tau: Array) -> None:
        """Strain stiffening beyond `bend_limit_rad` of a segment's total bend: keeps every
        segment well short of the PCC chain's Euler singularity at θ = π·sections, whatever
        the pressures (on the rod, the torque acts at each of the segment's joints)."""
        cfg = self.config
        bends = self.arm.bends(q)
        stiffening: Array | None = None
        for i in range(self.robot.description.n_segments):
            tx, ty = bends[1 + 2 * i], bends[2 + 2 * i]
            theta = math.hypot(tx, ty)
            excess = theta - cfg.bend_limit_rad
            if excess > 0:
                if stiffening is None:
                    stiffening = np.zeros(bends.size)
                scale = cfg.bend_limit_stiffness_nm_per_rad2 * excess * excess / theta
                stiffening[1 + 2 * i] = -scale * tx
                stiffening[2 + 2 * i] = -scale * ty
        if stiffening is not None:
            tau += self.arm.forces_of(stiffening)

    def _tip_force(self, p_tip: Array, v_tip: Array) -> Array | None:
        """Payload weight and table contact at the tip [N], or None when there is none."""
        cfg = self.config
        mass = cfg.payload_kg + self.scene.held_mass_kg()
        bottom_z = p_tip[2] - self.scene.held_height_m()
        depth = self.scene.table_z_m - bottom_z
        if mass == 0 and depth <= 0:
            return None
        f = np.array([0.0, 0.0, -mass * self._gravity])
        if depth > 0:
            normal = cfg.contact_stiffness_n_per_m * depth - cfg.contact_damping_ns_per_m * v_tip[2]
            if normal > 0:
                f[2] += normal
                f[:2] -= cfg.contact_tangential_damping_ns_per_m * v_tip[:2]
        return f

    def step(self, n_steps: int = 1) -> None:
        """Advance the plant by `n_steps` fixed steps."""
        cfg = self.config
        dt = cfg.dt_s
        tau_v = max(cfg.valve_time_constant_s, dt)
        max_dp = cfg.valve_slew_pa_per_s * dt
        pam = self.robot.pam
        for _ in range(n_steps):
            self.pressure_pa = _valve_step(
                self.setpoint_pa, self.pressure_pa, self.limits_pa, dt / tau_v, max_dp
            )
            target = pam.contraction_weight(float(self.q_dot[0]))
            if cfg.pam_hysteresis_time_s > 0:
                self.pam_mode += (target - self.pam_mode) * min(1.0, dt / cfg.pam_hysteresis_time_s)
            else:
                self.pam_mode = target
            self.q_ddot = self.accelerations(self.q, self.q_dot, self.pressure_pa)
            self.q, self.q_dot = _euler(self.q, self.q_dot, self.q_ddot, dt)
            if self.q[0] < 0.0 or self.q[0] > self._stroke:
                self.q[0] = min(max(self.q[0], 0.0), self._stroke)
                self.q_dot[0] = 0.0
            self.t_s += dt
            if self.scene.held is not None:
                self.scene.follow_tip(self.tip_position_m())

    def tip_position_m(self) -> Array:
        """The tip's position at the current state [m]."""
        return self.arm.tip_position(self.q)

    def body_poses(self) -> dict[str, Array]:
        """T_world_body (4, 4) of the arm's bodies (mount, stage, seg<i>, tip)."""
        return self.arm.body_poses(self.q)

    def pcc_q(self) -> Array:
        """The state in PCC coordinates [q_p, θx1, θy1, …] (the rod's: each segment's
        total bend, which need not be an arc)."""
        return self.arm.bends(self.q)
