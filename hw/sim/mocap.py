"""Motion-capture frames of the simulated plant: rigid bodies with noise, latency and drops."""

from __future__ import annotations

from collections import deque

import numpy as np

from control.rotations import exp_so3, quat_from_matrix
from hw.messages import MocapBody, MocapFrame
from hw.sim.config import PlantConfig
from hw.sim.plant import SimPlant

ARM_BODIES = ("mount", "stage", "seg1", "tip")


class MocapSynth:
    """Turns plant snapshots into `mocap/frame` messages.

    `capture` snapshots the plant now (noise applied); `due` returns the frames whose
    latency has elapsed, each dropped with `mocap_drop_rate`. `seq` counts captures, so a
    drop shows as a gap.
    """

    def __init__(self, plant: SimPlant, config: PlantConfig, rng: np.random.Generator) -> None:
        self.plant = plant
        self.config = config
        self.rng = rng
        self.seq = 0
        self._pending: deque[tuple[int, MocapFrame]] = deque()
        n = plant.robot.description.n_segments
        self.arm_bodies = ("mount", "stage", *[f"seg{i}" for i in range(1, n)], "tip")

    def _noisy(self, name: str, T: np.ndarray) -> MocapBody:
        cfg = self.config
        p = T[:3, 3].copy()
        R = T[:3, :3]
        if name != "mount":  # the mount is the fixed reference body
            if cfg.mocap_position_noise_m > 0:
                p += self.rng.normal(0.0, cfg.mocap_position_noise_m, 3)
            if cfg.mocap_rotation_noise_rad > 0:
                R = exp_so3(self.rng.normal(0.0, cfg.mocap_rotation_noise_rad, 3)) @ R
        return MocapBody(
            name=name,
            position_m=p.tolist(),
            wxyz=quat_from_matrix(R).tolist(),
            valid=True,
        )

    def capture(self, t_ns: int) -> None:
        """Snapshot the plant's bodies and scene objects at time `t_ns` (sender's clock)."""
        poses = self.plant.body_poses()
        bodies = [self._noisy(name, poses[name]) for name in self.arm_bodies]
        for obj in self.plant.scene.objects:
            T = np.eye(4)
            T[:3, 3] = obj.position_m
            bodies.append(self._noisy(obj.name, T))
        frame = MocapFrame(seq=self.seq, t_ns=t_ns, bodies=bodies)
        self.seq += 1
        due_ns = t_ns + int(self.config.mocap_latency_s * 1e9)
        self._pending.append((due_ns, frame))

    def due(self, now_ns: int) -> list[MocapFrame]:
        """Frames whose latency has passed by `now_ns`, minus the dropped ones."""
        out = []
        while self._pending and self._pending[0][0] <= now_ns:
            _, frame = self._pending.popleft()
            if self.config.mocap_drop_rate > 0 and self.rng.random() < self.config.mocap_drop_rate:
                continue
            out.append(frame)
        return out
