"""Motion-capture frames of the simulated plant: rigid bodies with noise, latency and drops."""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from control.rotations import quat_of_rotation_vector, quat_product, shepperd_wxyz
from hw.messages import MocapBody, MocapFrame
from hw.sim.config import PlantConfig
from hw.sim.plant import SimPlant

ARM_BODIES = ("mount", "stage", "seg1", "tip")


def _body(name: str, position_m: list[float], q: tuple[float, float, float, float]) -> MocapBody:
    """A valid wire body; the quaternion normalized with w ≥ 0."""
    w, x, y, z = q
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        norm = -norm
    return MocapBody(
        name=name, position_m=position_m, wxyz=[w / norm, x / norm, y / norm, z / norm], valid=True
    )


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

        On plain floats, one random draw for all bodies: per-body numpy rotation products
        cost the simulator more than its plant step at 200 Hz."""
        cfg = self.config
        poses = self.plant.body_poses()
        names: list[str] = []
        positions: list[list[float]] = []
        quats: list[tuple[float, float, float, float]] = []
        for name in self.arm_bodies:
            (r00, r01, r02, x), (r10, r11, r12, y), (r20, r21, r22, z), _ = poses[name].tolist()
            names.append(name)
            positions.append([x, y, z])
            quats.append(shepperd_wxyz(r00, r01, r02, r10, r11, r12, r20, r21, r22))
        for obj in self.plant.scene.objects:
            names.append(obj.name)
            positions.append([float(v) for v in obj.position_m])
            quats.append((1.0, 0.0, 0.0, 0.0))
        # Noise on every body but the mount (index 0), the fixed reference body.
        n = len(names) - 1
        dp = self.rng.normal(0.0, cfg.mocap_position_noise_m, (n, 3)).tolist()
        dr = self.rng.normal(0.0, cfg.mocap_rotation_noise_rad, (n, 3)).tolist()
        bodies = [_body(names[0], positions[0], quats[0])]
        for i in range(n):
            p, (ex, ey, ez) = positions[i + 1], dp[i]
            q = quat_product(quat_of_rotation_vector(*dr[i]), quats[i + 1])
            bodies.append(_body(names[i + 1], [p[0] + ex, p[1] + ey, p[2] + ez], q))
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
