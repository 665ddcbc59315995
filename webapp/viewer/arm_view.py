"""The arm in the 3D scene: mount plate, prismatic stage, soft segments, connectors, gripper.

The soft segments and the rigid tubes (shaft, connectors) are two meshes of fixed topology
whose vertices are replaced on every redraw (`ArmMesh`); the stage and the gripper are
small nodes posed from the same configuration, so all of the arm moves in one frame. A
redraw is one vertex buffer per mesh plus three transforms, and happens only when the arm
moved visibly (`redraw.ArmRedrawGate`).
"""

from __future__ import annotations

import numpy as np
import viser
from numpy.typing import NDArray

from control.description import RobotDescription
from control.rotations import quat_from_matrix
from hw.messages import TelemetryState
from webapp.viewer.arm_mesh import ArmMesh
from webapp.viewer.redraw import ArmRedrawGate

Array = NDArray[np.float64]
SEGMENT_RGB = (70, 140, 210)
RIGID_RGB = (105, 105, 118)
GRIPPER_OPEN_RGB = (80, 200, 120)
GRIPPER_CLOSED_RGB = (235, 90, 60)
FINGER_LENGTH_M = 0.022
FINGER_BELOW_TIP_M = 0.004
FINGER_GAP_OPEN_M = 0.034
FINGER_GAP_CLOSED_M = 0.025
SEGMENTS_NAME = "/arm/segments"
RIGID_NAME = "/arm/rigid"


class ArmView:
    """Scene nodes of the arm; `update(state)` redraws it when its estimated q moved visibly."""

    def __init__(
        self,
        server: viser.ViserServer,
        description: RobotDescription,
        gate: ArmRedrawGate | None = None,
    ) -> None:
        self.mesh = ArmMesh(description)
        self.gate = gate if gate is not None else ArmRedrawGate(description)
        scene = server.scene
        g = self.mesh.geometry(np.zeros(description.nq))
        scene.add_box(
            "/mount/plate",
            color=(70, 70, 82),
            dimensions=(0.16, 0.16, 0.008),
            position=(0.0, 0.0, 0.034),
        )
        scene.add_box(
            "/mount/housing",
            color=(95, 95, 108),
            dimensions=(0.05, 0.05, 0.03),
            position=(0.0, 0.0, 0.015),
        )
        self.segments = scene.add_mesh_simple(
            SEGMENTS_NAME, g.segment_vertices, self.mesh.segment_faces, color=SEGMENT_RGB
        )
        self.rigid = scene.add_mesh_simple(
            RIGID_NAME, g.rigid_vertices, self.mesh.rigid_faces, color=RIGID_RGB
        )
        self.stage = scene.add_box(
            "/arm/stage", color=(85, 85, 100), dimensions=(0.07, 0.07, 0.008)
        )
        self.gripper = scene.add_frame("/arm/gripper", show_axes=False)
        self.fingers = [
            scene.add_box(
                f"/arm/gripper/finger{i}",
                color=GRIPPER_OPEN_RGB,
                dimensions=(0.004, 0.012, FINGER_LENGTH_M),
            )
            for i in (0, 1)
        ]
        self._closed: bool | None = None
        self.updates = 0
        """Redraws of the arm's meshes so far."""
        self.skipped = 0
        """New configurations not redrawn: no visible change since the last redraw."""

    def redraw_next(self) -> None:
        """Make the next `update` redraw whatever the configuration (a browser connected)."""
        self.gate.reset()

    def update(self, state: TelemetryState) -> bool:
        """Redraw the arm at `state.q` if it moved visibly, colour the gripper by
        `state.gripper_closed`; whether the meshes were redrawn."""
        self._update_gripper(state.gripper_closed)
        q = np.asarray(state.q, dtype=float)
        if q.shape != (self.mesh.description.nq,) or not np.isfinite(q).all():
            return False
        q_drawn = self.gate.offer(q, state.t_ns * 1e-9)
        if q_drawn is None:
            self.skipped += 1
            return False
        g = self.mesh.geometry(q_drawn)
        self.segments.vertices = g.segment_vertices
        self.rigid.vertices = g.rigid_vertices
        self.stage.position = tuple(g.T_world_stage[:3, 3] + np.array([0.0, 0.0, 0.004]))
        self.gripper.wxyz = tuple(quat_from_matrix(g.T_world_tip[:3, :3]))
        self.gripper.position = tuple(g.T_world_tip[:3, 3])
        self.updates += 1
        return True

    def _update_gripper(self, closed: bool) -> None:
        if closed != self._closed:
            self._closed = closed
            gap = FINGER_GAP_CLOSED_M if self._closed else FINGER_GAP_OPEN_M
            rgb = GRIPPER_CLOSED_RGB if self._closed else GRIPPER_OPEN_RGB
            for side, finger in zip((-1.0, 1.0), self.fingers, strict=True):
                # Along the last connector (tip frame +z points back up the arm), either
                # side of it, reaching a little past the tip.
                z = FINGER_LENGTH_M / 2 - FINGER_BELOW_TIP_M
                finger.position = (side * gap / 2, 0.0, z)
                finger.color = rgb
