"""Controller and simulated plant in lockstep in one process: deterministic, faster than real
time, for experiments. The plant integrates at its own step; mocap frames are captured at
the mocap rate, delivered after their latency, and the controller runs at its rate on the
newest frame — the same data path as through Zenoh, without the transport."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from control.controller import Controller, Gains, Reference
from control.description import RobotDescription
from control.estimator import Estimator
from control.model import Robot
from control.trajectories import PointToPoint, Trajectory
from hw.frames import frame_bodies
from hw.scene import Scene
from hw.sim.config import PlantConfig
from hw.sim.mocap import MocapSynth
from hw.sim.plant import SimPlant

Array = NDArray[np.float64]


@dataclass
class Log:
    """What one run recorded, one row per control step."""

    t_s: list[float] = field(default_factory=list)
    reference_m: list[Array] = field(default_factory=list)
    tip_m: list[Array] = field(default_factory=list)
    """True tip position of the plant [m]."""
    pressure_pa: list[Array] = field(default_factory=list)
    q: list[Array] = field(default_factory=list)
    """The plant's true configuration in PCC coordinates (the rod's: its segments' bends)."""
    saturated: list[bool] = field(default_factory=list)

    def errors_m(self) -> Array:
        return np.linalg.norm(np.array(self.tip_m) - np.array(self.reference_m), axis=1)


class Lockstep:
    """One plant, one estimator, one controller, stepped together."""

    def __init__(
        self,
        description: RobotDescription,
        plant_config: PlantConfig | None = None,
        control_rate_hz: float = 200.0,
        mocap_rate_hz: float = 200.0,
        gains: Gains | None = None,
        scene: Scene | None = None,
        seed: int = 0,
    ) -> None:
        self.plant = SimPlant(description, plant_config or PlantConfig(), scene)
        self.mocap = MocapSynth(self.plant, self.plant.config, np.random.default_rng(seed))
        self.robot = Robot(description)
        self.estimator = Estimator(description, rate_hz=mocap_rate_hz)
        self.controller = Controller(self.robot, gains or Gains())
        dt = self.plant.config.dt_s
        self.steps_per_control = max(1, round(1.0 / (control_rate_hz * dt)))
        self.steps_per_mocap = max(1, round(1.0 / (mocap_rate_hz * dt)))
        self.control_dt_s = self.steps_per_control * dt
        self._step = 0
        self.gripper_closed = False

    @property
    def t_s(self) -> float:
        return self.plant.t_s

    def _advance(self) -> None:
        """Plant steps up to the next control instant, capturing and delivering frames."""
        for _ in range(self.steps_per_control):
            self.plant.step()
            self._step += 1
            now_ns = round(self.plant.t_s * 1e9)
            if self._step % self.steps_per_mocap == 0:
                self.mocap.capture(now_ns)
            for frame in self.mocap.due(now_ns):
                self.estimator.update(frame.seq, frame.t_ns, frame_bodies(frame))

    def settle(self, seconds: float) -> None:
        """Let the plant run with its current valve setpoints (e.g. vented, at start)."""
        for _ in range(round(seconds / self.control_dt_s)):
            self._advance()

    def tip_m(self) -> Array:
        """The plant's true tip position [m]."""
        return self.plant.body_poses()["tip"][:3, 3]

    def control_step(self, reference: Reference) -> tuple[bool, float]:
        """One control period: newest estimate → pressures → plant. (saturated, error_m)."""
        est = self.estimator.estimate
        if est is None:
            self.plant.vent()
            self._advance()
            return False, float("nan")
        out = self.controller.step(
            est.q, est.q_dot, reference, self.control_dt_s, p_world_tip=est.p_world_tip
        )
        self.plant.command(out.pressure_pa, self.gripper_closed)
        self._advance()
        return out.allocation.saturated, out.tip_error_m

    def follow(self, trajectory: Trajectory, log: Log | None = None, t0_s: float = 0.0) -> Log:
        """Track a trajectory from its start; returns the per-step log."""
        log = log if log is not None else Log()
        n = round(trajectory.duration_s / self.control_dt_s)
        for k in range(n + 1):
            ref = trajectory.sample(k * self.control_dt_s)
            saturated, _ = self.control_step(ref)
            log.t_s.append(t0_s + k * self.control_dt_s)
            log.reference_m.append(ref.position_m)
            log.tip_m.append(self.tip_m())
            log.pressure_pa.append(self.plant.setpoint_pa.copy())
            log.q.append(self.plant.pcc_q())
            log.saturated.append(saturated)
        return log

    def move_to(self, target_m: Array, speed_m_s: float = 0.04, settle_s: float = 1.0) -> None:
        """Point-to-point move from the measured tip, then hold `settle_s`."""
        est = self.estimator.estimate
        start = est.p_world_tip if est is not None else self.tip_m()
        self.follow(PointToPoint.between(start, target_m, speed_m_s))
        hold = Reference.hold(target_m)
        for _ in range(round(settle_s / self.control_dt_s)):
            self.control_step(hold)
