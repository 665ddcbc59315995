"""The simulated plant's own parameters: its mismatch against the controller's description,
valve and friction dynamics, and mocap noise. Every figure here is printed by experiments."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from control.description import RobotDescription

# The lab's measured chamber matrix of one segment ([[−0.928, 0.486, 0.484],
# [0.009, 0.856, −0.802]], reference file), its x row sign-aligned to this project's chamber
# convention (the lab's nominal x row has the opposite sign). Used as the plant's true
# chamber directions instead of the nominal [[1, −½, −½], [0, √3/2, −√3/2]].
MEASURED_CHAMBER_MATRIX = ((0.928, -0.486, -0.484), (0.009, 0.856, -0.802))
ARM_MODELS = ("pcc", "rod")


@dataclass(frozen=True)
class PlantConfig:
    """What makes the simulated arm differ from the controller's model, and its noise."""

    arm_model: str = "pcc"
    """`pcc`: the controller's constant-curvature model; `rod`: each segment `rod_links`
    elastic links (hw/sim/rod.py), not held to an arc."""
    rod_links: int = 10
    """Links per segment of the rod model."""
    dt_s: float = 0.001
    """Fixed integration step [s] (semi-implicit Euler)."""
    mass_scale: float = 1.10
    """True masses (segments, connectors, stage) = description × this."""
    stiffness_scale: float = 0.90
    """True bending stiffness = description × this."""
    damping_scale: float = 1.20
    """True bending damping = description × this."""
    measured_chamber_matrix: bool = True
    """Use the lab's measured chamber matrix instead of the nominal one."""
    pam_curve_shift_pa: float = 6000.0
    """True PAM static-pressure curves = description + this [Pa]."""
    pam_hysteresis_time_s: float = 0.05
    """Time constant with which the PAM's actuation mode follows the stage velocity [s]."""
    valve_time_constant_s: float = 0.005
    """First-order valve response [s]."""
    valve_slew_pa_per_s: float = 1e7
    """Largest pressure rate a valve achieves [Pa/s]."""
    piston_friction_n: float = 0.15
    """Coulomb friction of the shaft, smoothed over `friction_velocity_m_s` [N]."""
    friction_velocity_m_s: float = 0.002
    piston_viscous_ns_per_m: float = 2.0
    """Viscous friction of the shaft [N·s/m]."""
    bend_limit_rad: float = 2.4
    """Bend beyond which the silicone stiffens quadratically (chosen; the chambers alone
    reach about 2 rad at their limit without gravity) [rad]."""
    bend_limit_stiffness_nm_per_rad2: float = 20.0
    contact_stiffness_n_per_m: float = 10000.0
    contact_damping_ns_per_m: float = 25.0
    contact_tangential_damping_ns_per_m: float = 5.0
    mocap_position_noise_m: float = 0.0005
    """Standard deviation of mocap position noise [m]."""
    mocap_rotation_noise_rad: float = 0.003
    """Standard deviation of mocap rotation noise (per axis, small angle) [rad]."""
    mocap_latency_s: float = 0.004
    """Delay between the plant state and the frame's publication [s]."""
    mocap_drop_rate: float = 0.0
    """Probability that a frame is not published."""
    payload_kg: float = 0.0
    """Extra mass hanging at the tip (payload experiments) [kg]."""

    def __post_init__(self) -> None:
        if self.arm_model not in ARM_MODELS:
            raise ValueError(
                f"plant.arm_model: one of {', '.join(ARM_MODELS)}, got {self.arm_model!r}"
            )
        if not isinstance(self.rod_links, int) or not 1 <= self.rod_links <= 100:
            raise ValueError(f"plant.rod_links: an integer in [1, 100], got {self.rod_links!r}")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool | str):
                continue
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"plant.{f.name}: must be finite and >= 0, got {value}")
        if not 0 < self.dt_s <= 0.001:
            raise ValueError(f"plant.dt_s: must be in (0, 0.001] s, got {self.dt_s}")
        if self.mocap_drop_rate >= 1:
            raise ValueError("plant.mocap_drop_rate: must be < 1")
        if self.mass_scale == 0 or self.stiffness_scale == 0:
            raise ValueError("plant.mass_scale and plant.stiffness_scale must be > 0")

    @classmethod
    def exact(cls, **overrides: Any) -> PlantConfig:
        """A plant equal to the description: no mismatch, no friction, no noise."""
        base = {
            "mass_scale": 1.0,
            "stiffness_scale": 1.0,
            "damping_scale": 1.0,
            "measured_chamber_matrix": False,
            "pam_curve_shift_pa": 0.0,
            "pam_hysteresis_time_s": 0.0,
            "piston_friction_n": 0.0,
            "piston_viscous_ns_per_m": 0.0,
            "mocap_position_noise_m": 0.0,
            "mocap_rotation_noise_rad": 0.0,
            "mocap_latency_s": 0.0,
        }
        base.update(overrides)
        return cls(**base)

    def summary(self) -> dict[str, float | bool | str]:
        """Mismatch and noise figures, for experiment reports."""
        return dataclasses.asdict(self)


def plant_description(description: RobotDescription, config: PlantConfig) -> RobotDescription:
    """The description with the plant's true masses, stiffness and PAM curves."""
    segments = tuple(
        dataclasses.replace(
            s,
            mass_kg=s.mass_kg * config.mass_scale,
            connector_mass_kg=s.connector_mass_kg * config.mass_scale,
            stiffness_nm_per_rad=s.stiffness_nm_per_rad * config.stiffness_scale,
            damping_nms_per_rad=s.damping_nms_per_rad * config.damping_scale,
        )
        for s in description.segments
    )
    p = description.prismatic
    shift = config.pam_curve_shift_pa
    prismatic = dataclasses.replace(
        p,
        stage_mass_kg=p.stage_mass_kg * config.mass_scale,
        pam_contraction_pa=tuple(v + shift for v in p.pam_contraction_pa),
        pam_relaxation_pa=tuple(v + shift for v in p.pam_relaxation_pa),
    )
    return dataclasses.replace(description, segments=segments, prismatic=prismatic)
