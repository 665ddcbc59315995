"""Motion-capture frames of the simulated plant: rigid bodies with noise, latency and drops."""

from __future__ import annotations

from collections import deque

import numpy as np

from control.rotations import quat_products, quats_from_matrices, quats_from_rotation_vectors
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

    def capture(self, t_ns: int) -> None:
        """Snapshot the plant's bodies and scene objects at time `t_ns` (sender's clock).

        All bodies at once (positions (n, 3), quaternions (n, 4)): per-body rotation matrices
        and their products cost the simulator more than its plant step at 200 Hz."""
        cfg = self.config
        poses = self.plant.body_poses()
        arm = np.stack([poses[name] for name in self.arm_bodies])
        objects = self.plant.scene.objects
        names = [*self.arm_bodies, *(obj.name for obj in objects)]
        position = np.empty((len(names), 3))
        wxyz = np.zeros((len(names), 4))
        position[: len(arm)] = arm[:, :3, 3]
        wxyz[: len(arm)] = quats_from_matrices(arm[:, :3, :3])
        for i, obj in enumerate(objects, start=len(arm)):
            position[i] = obj.position_m
            wxyz[i, 0] = 1.0
        # Noise on every body but the mount (index 0), the fixed reference body.
        if cfg.mocap_position_noise_m > 0:
            position[1:] += self.rng.normal(0.0, cfg.mocap_position_noise_m, (len(names) - 1, 3))
        if cfg.mocap_rotation_noise_rad > 0:
            turn = self.rng.normal(0.0, cfg.mocap_rotation_noise_rad, (len(names) - 1, 3))
            noisy = quat_products(quats_from_rotation_vectors(turn), wxyz[1:])
            wxyz[1:] = noisy * np.where(noisy[:, :1] < 0.0, -1.0, 1.0)  # w ≥ 0
        bodies = [
            MocapBody(name=name, position_m=p, wxyz=q, valid=True)
            for name, p, q in zip(names, position.tolist(), wxyz.tolist(), strict=True)
        ]
        frame = MocapFrame(seq=self.seq, t_ns=t_ns, bodies=bodies)
        self.seq += 1
        due_ns = t_ns + int(self.config.mocap_latency_s * 1e9)
        self._pending.append((due_ns, frame))

    def next_due_ns(self) -> int | None:
        """When the oldest pending frame comes due [ns, the capture stamps' clock]."""
        return self._pending[0][0] if self._pending else None

    def due(self, now_ns: int) -> list[MocapFrame]:
        """Frames whose latency has passed by `now_ns`, minus the dropped ones."""
        out = []
        while self._pending and self._pending[0][0] <= now_ns:
            _, frame = self._pending.popleft()
            if self.config.mocap_drop_rate > 0 and self.rng.random() < self.config.mocap_drop_rate:
                continue
            out.append(frame)
        return out
