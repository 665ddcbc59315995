"""The arm's combined dynamic model in q-space (paper eq. 4), computed with Pinocchio.

    A(q)·p + Jᵀf = B(q)·q̈ + K·q + D·q̇ + c(q, q̇) + g(q) + e(q, q̇)

q = [q_p, θx1, θy1, …] (docs/architecture.md, "Conventions"). Pinocchio evaluates the
augmented rigid chain ξ = m(q) built from the generated URDF; the terms are pulled back to
q-space: B = Jmᵀ B_ξ Jm, c = Jmᵀ(B_ξ J̇m q̇ + c_ξ), g = Jmᵀ g_ξ. e is the PAMs' own elastic
force on the prismatic row, A_pam·p₀(q_p, q̇_p) (see `control.pam`); with it the PAM column
of A acts on the PAM pressure itself and p_M = p_s(q, q̇) holds the nominal load still
(paper eqs. 2–3).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from control.chain_map import ChainMap, ChainState
from control.description import RobotDescription, load_description
from control.jit import jit
from control.kinematics import body_transforms, tip_positions
from control.pam import PamModel
from control.urdf import robot_urdf, section_joint_names

Array = NDArray[np.float64]


class Dynamics(NamedTuple):
    """Terms of the q-space model at one (q, q̇); shapes with nq = len(q)."""

    B: Array
    """Inertia matrix (nq, nq) [kg, kg·m², …]."""
    c: Array
    """Coriolis and centrifugal forces (nq,), including Jmᵀ B_ξ J̇m q̇."""
    g: Array
    """Gravity forces (nq,) = ∂V/∂q."""
    K: Array
    """Stiffness (nq, nq) [N·m/rad per segment; 0 for the prismatic joint]."""
    D: Array
    """Damping (nq, nq)."""
    A: Array
    """Actuation matrix (nq, n_channels): generalized force per Pa of each channel."""
    e: Array
    """PAM elastic force (nq,): A_pam·p₀(q_p, q̇_p) on the prismatic row, 0 elsewhere."""


class ModelUpdate(NamedTuple):
    """Everything the controller needs at one (q, q̇), from one Pinocchio pass."""

    dynamics: Dynamics
    T_world_tip: Array
    """Tip pose (4, 4)."""
    J_tip: Array
    """∂p_world_tip/∂q, shape (3, nq)."""
    Jdot_qdot_tip: Array
    """J̇_tip·q̇, shape (3,) [m/s²]."""


def channel_names(description: RobotDescription) -> list[str]:
    """Valve channel names in wire order: seg<i>_chamber<k>, piston, pam."""
    names = [f"seg{i}_chamber{k}" for i in range(1, description.n_segments + 1) for k in (1, 2, 3)]
    return [*names, "piston", "pam"]


def actuation_matrix(description: RobotDescription) -> Array:
    """A (nq, n_channels). Chamber k sits at 120°·(k−1) from body +x; pressurizing it
    lengthens its side, bending the segment away from it: τ = −a·p·(cos β_k, sin β_k) with
    a = chamber area × centroid distance (virtual work of p·A on the fibre length change).
    Piston (eq. 1) pushes the stage down (+q_p), PAMs (eq. 3) pull it up."""
    A = np.zeros((description.nq, description.n_channels))
    for i, seg in enumerate(description.segments):
        for k in range(3):
            beta = 2.0 * math.pi * k / 3.0
            A[1 + 2 * i, 3 * i + k] = -seg.chamber_moment_m3 * math.cos(beta)
            A[2 + 2 * i, 3 * i + k] = -seg.chamber_moment_m3 * math.sin(beta)
    A[0, -2] = description.prismatic.piston_area_m2
    A[0, -1] = -description.prismatic.pam_force_per_pa_m2
    return A


@jit("void(f8[:, :], f8[:], f8[:], f8[:], f8[:, :], f8[:, :], f8[:, :], f8[:], f8[:], f8[:, :])")
def _pull_back(
    M: Array,
    nle: Array,
    g: Array,
    xi_ddot_bias: Array,
    J_world: Array,
    Jm: Array,
    B: Array,
    c: Array,
    g_q: Array,
    J_tip: Array,
) -> None:
    """Write B = Jmᵀ B_ξ Jm, c = Jmᵀ(nle − g_ξ + B_ξ J̇m q̇), g_q = Jmᵀ g_ξ and
    J_tip = J_world[:3] Jm into the zeroed outputs (nle = c_ξ + g_ξ, Pinocchio's)."""
    n_xi, nq = Jm.shape
    MJ = np.zeros((n_xi, nq))
    for k in range(n_xi):
        for a in range(nq):
            jka = Jm[k, a]
            if jka == 0.0:  # Jm has at most two nonzero columns per row: skip the rest
                continue
            for r in range(n_xi):
                MJ[r, a] += M[r, k] * jka
    c_xi = np.empty(n_xi)
    for r in range(n_xi):
        acc = nle[r] - g[r]
        for k in range(n_xi):
            acc += M[r, k] * xi_ddot_bias[k]
        c_xi[r] = acc
    for k in range(n_xi):
        for a in range(nq):
            jka = Jm[k, a]
            if jka == 0.0:  # Jm has at most two nonzero columns per row
                continue
            for b in range(nq):
                B[a, b] += jka * MJ[k, b]
            c[a] += jka * c_xi[k]
            g_q[a] += jka * g[k]
            for r in range(3):
                J_tip[r, a] += J_world[r, k] * jka


class Robot:
    """One arm: description, closed-form kinematics and the Pinocchio dynamic model."""

    def __init__(self, description: RobotDescription) -> None:
        self.description = description
        self.nq = description.nq
        self.n_channels = description.n_channels
        self.chain = ChainMap(
            tuple(s.length_m for s in description.segments),
            tuple(s.sections for s in description.segments),
        )
        self.model = pin.buildModelFromXML(robot_urdf(description))
        self.model.gravity.linear = np.array([0.0, 0.0, -description.gravity_m_s2])
        self.data = self.model.createData()
        self._chain_scratch = self.chain.zeros()
        """The chain map's output inside `update` and `forward_terms`, reused like `data`."""
        self._zero_xi = np.zeros(self.chain.n_xi)
        """Zeros that `forward_terms` hands `_pull_back` as g_ξ and J̇m q̇ (read only)."""
        expected = section_joint_names(description)
        if list(self.model.names)[1:] != expected or self.model.nq != self.chain.n_xi:
            raise RuntimeError("Pinocchio's joint order differs from the chain map's ξ order")
        self._tip_frame = self.model.getFrameId("tip")
        self.K = np.diag(
            [0.0, *[s.stiffness_nm_per_rad for s in description.segments for _ in (0, 1)]]
        )
        self.D = np.diag(
            [
                description.prismatic.damping_ns_per_m,
                *[s.damping_nms_per_rad for s in description.segments for _ in (0, 1)],
            ]
        )
        self.A = actuation_matrix(description)
        self._a_pam = float(self.A[0, -1])
        self.pam = PamModel(
            description.prismatic, description.moving_mass_kg * description.gravity_m_s2
        )
        self.pressure_limits_pa = np.array(description.pressure_limits_pa)
        self.channel_names = channel_names(description)

    # --- kinematics (closed form) -------------------------------------------------------
    def tip_pose(self, q: Array) -> Array:
        """T_world_tip (4, 4)."""
        return body_transforms(self.description, np.asarray(q, dtype=float))["tip"]

    def body_poses(self, q: Array) -> dict[str, Array]:
        """T_world_body (4, 4) for mount, stage, seg<i> and tip."""
        return body_transforms(self.description, np.asarray(q, dtype=float))

    def tip_positions(self, Q: Array) -> Array:
        """Tip positions (N, 3) for configurations (N, nq)."""
        return tip_positions(self.description, Q)

    def tip_jacobian(self, q: Array) -> Array:
        """∂p_world_tip/∂q (3, nq)."""
        return self.update(q, np.zeros(self.nq)).J_tip

    # --- dynamics (Pinocchio) -----------------------------------------------------------
    def chain_state(self, q: Array, q_dot: Array) -> ChainState:
        """ξ, ξ̇, Jm, J̇m of the augmented rigid chain."""
        return self.chain.evaluate(q, q_dot)

    def dynamics(self, q: Array, q_dot: Array) -> Dynamics:
        """B, c, g, K, D, A and the PAM elastic force e at (q, q̇)."""
        return self.update(q, q_dot).dynamics

    def update(self, q: Array, q_dot: Array) -> ModelUpdate:
        """All model terms at (q, q̇): dynamics, tip pose, tip Jacobian and J̇q̇."""
        model, data = self.model, self.data
        # ξ̈ when q̈ = 0; into this robot's own buffer (like `data`): none of it leaves here
        xi, xi_dot, Jm, _, xi_ddot = self.chain.evaluate_into(q, q_dot, self._chain_scratch)
        frame = self._tip_frame
        world = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        # One pass for B_ξ, c_ξ + g_ξ, g_ξ and the joint Jacobians (the binding hands back
        # the full symmetric B_ξ), then kinematics again with ξ̈ = J̇m q̇ for the tip's J̇q̇.
        pin.computeAllTerms(model, data, xi, xi_dot)
        J_world = pin.getFrameJacobian(model, data, frame, world)
        nq = self.nq
        # The terms leave in the update, so they are fresh each time: rows of one array,
        # made in one numpy call (on the control thread each call into numpy costs more
        # than these few numbers).
        terms = np.zeros((nq + 6, nq))
        B, c, g, e, J_tip = terms[:nq], terms[nq], terms[nq + 1], terms[nq + 2], terms[nq + 3 :]
        _pull_back(data.M, data.nle, data.g, xi_ddot, J_world, Jm, B, c, g, J_tip)
        pin.forwardKinematics(model, data, xi, xi_dot, xi_ddot)
        T_world_tip = pin.updateFramePlacement(model, data, frame).homogeneous
        jdot_qdot = pin.getFrameClassicalAcceleration(model, data, frame, world).linear
        e[0] = self._a_pam * self.pam.zero_force_pressure_pa(float(q[0]), float(q_dot[0]))
        dyn = Dynamics(B, c, g, self.K, self.D, self.A, e)
        return ModelUpdate(dyn, T_world_tip, J_tip, np.array(jdot_qdot))

    def forward_terms(self, q: Array, q_dot: Array) -> tuple[Array, Array, Array, Array]:
        """The lean set a simulator needs: B, h = c + g, J_tip (3, nq) and p_world_tip (3,).

        Skips the tip's J̇q̇ and the second kinematics pass of `update`.
        """
        model, data = self.model, self.data
        xi, xi_dot, Jm, _, xi_ddot = self.chain.evaluate_into(q, q_dot, self._chain_scratch)
        # The WORLD convention also places the joints (data.oMi) and fills the world joint
        # Jacobians (data.J), so no computeJointJacobians pass is needed for J_tip.
        M = pin.crba(model, data, xi, pin.Convention.WORLD)
        h_xi = pin.rnea(model, data, xi, xi_dot, xi_ddot)  # B_ξ J̇m q̇ + c_ξ + g_ξ
        world = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        J_world = pin.getFrameJacobian(model, data, self._tip_frame, world)
        nq = self.nq
        terms = np.zeros((nq + 5, nq))  # fresh each call, in one numpy call (as in `update`)
        B, h, unused_g, J_tip = terms[:nq], terms[nq], terms[nq + 1], terms[nq + 2 :]
        zero = self._zero_xi  # h_ξ holds every force already: no g, no bias
        _pull_back(M, h_xi, zero, zero, J_world, Jm, B, h, unused_g, J_tip)
        p_tip = pin.updateFramePlacement(model, data, self._tip_frame).translation
        return B, h, J_tip, np.array(p_tip)

    def potential_energy(self, q: Array) -> float:
        """Gravitational potential energy V(q) [J] (zero at the mount's height)."""
        xi = self.chain_state(q, np.zeros(self.nq)).xi
        return float(pin.computePotentialEnergy(self.model, self.data, xi))


def load_robot(path: str | Path | None = None) -> Robot:
    """The robot of a description file (default ``urdf/sopra.toml``)."""
    return Robot(load_description(path))
