"""The rod plant's arm: each segment N rigid links on elastic 2-DoF bending joints (Pinocchio).

Unlike the controller's model, nothing here holds a segment to constant curvature: under
gravity and load each joint bends by its own torque, so the shape the mocap sees has a
residual against any PCC fit (docs/simulation.md, "The rod plant").

Geometry: joint j of a segment (j = 1 … N) sits at −(j − ½)·L/N along it; the links between
joints are L/N long and the two end pieces L/2N, so a uniform bend is the arc's tangent
polygon, whose end frame matches the arc's within O(1/N²). A joint rotates about body x then
y, or y then x on every other joint, so the two orders' second-order twists cancel in pairs.

Elasticity: a segment's bending stiffness k and damping d become N·k and N·d per joint axis
(N joints bending θ/N each store ½kθ², as the arc does). A chamber's moment is uniform along
the segment, so it acts, whole, at every joint.

q = [q_p, then each joint's two angles in chain order, base → tip]. A PCC bend (θx, θy) is the
rotation vector ω = (θy, −θx, 0) (control/pcc.py), so a joint angle about x adds to θy and
one about y subtracts from θx: `S` (nq, 1 + 2·segments) maps PCC generalized forces onto the
rod's (τ_rod = S·τ_pcc) and the rod's angles onto the segments' total bends (Sᵀ·q).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from control.description import RobotDescription

Array = NDArray[np.float64]

STAGE_RADIUS_M, STAGE_HEIGHT_M = 0.02, 0.01  # the stage's inertia, as in control/urdf.py


def _cylinder(mass_kg: float, radius_m: float, length_m: float, z_m: float) -> pin.Inertia:
    """A solid cylinder along z centred at (0, 0, z_m)."""
    ixx = mass_kg * (3.0 * radius_m**2 + length_m**2) / 12.0
    izz = mass_kg * radius_m**2 / 2.0
    return pin.Inertia(mass_kg, np.array([0.0, 0.0, z_m]), np.diag([ixx, ixx, izz]))


def _down(z_m: float) -> pin.SE3:
    return pin.SE3(np.eye(3), np.array([0.0, 0.0, z_m]))


class RodArm:
    """The Pinocchio model of the discretized arm and its q-space terms."""

    implicit = True
    """Stiffness and damping are integrated implicitly: N links make the chain stiff."""

    def __init__(self, description: RobotDescription, links_per_segment: int) -> None:
        if links_per_segment < 1:
            raise ValueError(f"need at least one link per segment, got {links_per_segment}")
        n = links_per_segment
        self.links_per_segment = n
        self.description = description
        model = pin.Model()
        model.gravity.linear = np.array([0.0, 0.0, -description.gravity_m_s2])
        p = description.prismatic
        axis_down = np.array([0.0, 0.0, -1.0])
        parent = model.addJoint(0, pin.JointModelPrismaticUnaligned(axis_down), _down(0.0), "q_p")
        model.appendBodyToJoint(
            parent, _cylinder(p.stage_mass_kg, STAGE_RADIUS_M, STAGE_HEIGHT_M, 0.0), _down(0.0)
        )
        model.addFrame(pin.Frame("stage", parent, _down(0.0), pin.FrameType.OP_FRAME))
        # z of the next segment's base in the parent joint's frame.
        base_z = 0.0
        n_pcc = 1 + 2 * description.n_segments
        S_rows: list[Array] = [np.eye(1, n_pcc, 0)[0]]
        stiffness, damping = [0.0], [p.damping_ns_per_m]
        for i, seg in enumerate(description.segments):
            step = seg.length_m / n

            def radius(fraction: float, seg=seg) -> float:  # outer diameter tapers linearly
                return 0.5 * (
                    seg.diameter_base_m + fraction * (seg.diameter_end_m - seg.diameter_base_m)
                )

            # The segment's first half piece hangs on the parent joint.
            model.appendBodyToJoint(
                parent,
                _cylinder(seg.mass_kg / (2 * n), radius(0.25 / n), step / 2, base_z - step / 4),
                _down(0.0),
            )
            for j in range(n):
                offset = base_z - step / 2 if j == 0 else -step
                axes = "xy" if j % 2 == 0 else "yx"
                first = model.addJoint(
                    parent, _axis_joint(axes[0]), _down(offset), f"seg{i + 1}_j{j + 1}_r{axes[0]}"
                )
                parent = model.addJoint(
                    first, _axis_joint(axes[1]), _down(0.0), f"seg{i + 1}_j{j + 1}_r{axes[1]}"
                )
                for axis in axes:
                    # About x: θy += φ (column 2 + 2i); about y: θx −= φ (column 1 + 2i).
                    row = np.zeros(n_pcc)
                    row[2 + 2 * i if axis == "x" else 1 + 2 * i] = 1.0 if axis == "x" else -1.0
                    S_rows.append(row)
                    stiffness.append(n * seg.stiffness_nm_per_rad)
                    damping.append(n * seg.damping_nms_per_rad)
                last = j == n - 1
                length = step / 2 if last else step
                mid = (j + 1) / n if not last else 1.0 - 0.25 / n
                model.appendBodyToJoint(
                    parent,
                    _cylinder(
                        seg.mass_kg * length / seg.length_m, radius(mid), length, -length / 2
                    ),
                    _down(0.0),
                )
            end_z = -step / 2 - seg.connector_length_m
            model.appendBodyToJoint(
                parent,
                _cylinder(
                    seg.connector_mass_kg,
                    seg.diameter_end_m / 2,
                    seg.connector_length_m,
                    -step / 2 - seg.connector_length_m / 2,
                ),
                _down(0.0),
            )
            model.addFrame(pin.Frame(f"seg{i + 1}", parent, _down(end_z), pin.FrameType.OP_FRAME))
            base_z = end_z
        self._tip_frame = model.addFrame(
            pin.Frame("tip", parent, _down(base_z), pin.FrameType.OP_FRAME)
        )
        self.model = model
        self.data = model.createData()
        self.nq = model.nq
        self.S = np.array(S_rows)
        self.K = np.array(stiffness)
        """Joint stiffness (nq,) [N·m/rad; 0 for the prismatic joint]."""
        self.D = np.array(damping)
        """Joint damping (nq,) [N·m·s/rad; N·s/m for the prismatic joint]."""
        self._frames = {
            name: model.getFrameId(name)
            for name in ("stage", *[f"seg{i}" for i in range(1, description.n_segments + 1)])
        }
        self._frames["tip"] = self._tip_frame

    def from_pcc(self, q_pcc: Array) -> Array:
        """The rod's configuration that is the PCC arc of `q_pcc` (each joint θ/N)."""
        q = self.S @ np.asarray(q_pcc, dtype=float) / self.links_per_segment
        q[0] = q_pcc[0]
        return q

    def bends(self, q: Array) -> Array:
        """Each segment's total bend, the PCC coordinates [q_p, θx1, θy1, …] it sums to."""
        return self.S.T @ q

    def forces_of(self, tau_pcc: Array) -> Array:
        """The joints' generalized forces of PCC ones [q_p force, segment moments]: S·τ."""
        return self.S @ tau_pcc

    def forward_terms(self, q: Array, q_dot: Array) -> tuple[Array, Array, Array, Array]:
        """B (nq, nq), h = c + g (nq,), J_tip (3, nq) and p_world_tip (3,)."""
        model, data = self.model, self.data
        # The WORLD convention also places the joints and fills their world Jacobians.
        B = pin.crba(model, data, q, pin.Convention.WORLD)
        h = pin.nonLinearEffects(model, data, q, q_dot)
        world = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        J_tip = pin.getFrameJacobian(model, data, self._tip_frame, world)[:3]
        p_tip = pin.updateFramePlacement(model, data, self._tip_frame).translation
        return B, h, J_tip, np.array(p_tip)

    def tip_position(self, q: Array) -> Array:
        """p_world_tip (3,) [m]."""
        pin.forwardKinematics(self.model, self.data, q)
        return np.array(
            pin.updateFramePlacement(self.model, self.data, self._tip_frame).translation
        )

    def body_poses(self, q: Array) -> dict[str, Array]:
        """T_world_body (4, 4) of mount, stage, seg<i> and tip: the mocap's bodies."""
        model, data = self.model, self.data
        pin.forwardKinematics(model, data, q)
        out = {"mount": np.eye(4)}
        for name, frame in self._frames.items():
            out[name] = pin.updateFramePlacement(model, data, frame).homogeneous
        return out


def _axis_joint(axis: str) -> pin.JointModel:
    return pin.JointModelRX() if axis == "x" else pin.JointModelRY()
