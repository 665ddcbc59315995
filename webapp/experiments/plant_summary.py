"""The simulated plant's mismatch and noise, in the words every experiment report uses."""

from __future__ import annotations

from typing import Any


def arm_line(p: dict[str, Any]) -> str:
    """Which arm model the plant integrates (`PlantConfig.arm_model`)."""
    if p.get("arm_model", "pcc") == "rod":
        return (
            f"arm: rod plant, each segment {p['rod_links']} rigid links on elastic bending "
            "joints (its curvature under gravity and load is not constant)"
        )
    return "arm: pcc plant, the controller's constant-curvature model with the plant's parameters"


def plant_lines(p: dict[str, Any]) -> list[str]:
    """The simulated plant's model, mismatch and noise, as experiment reports state them."""
    return [
        arm_line(p),
        f"plant mismatch: masses ×{p['mass_scale']:.2f}, stiffness ×{p['stiffness_scale']:.2f}, "
        f"damping ×{p['damping_scale']:.2f}, measured chamber matrix "
        f"{'yes' if p['measured_chamber_matrix'] else 'no'}, PAM curves "
        f"{p['pam_curve_shift_pa'] / 1e3:+.1f} kPa, piston friction {p['piston_friction_n']:g} N",
        f"mocap noise: {p['mocap_position_noise_m'] * 1e3:.1f} mm, "
        f"{p['mocap_rotation_noise_rad'] * 1e3:.1f} mrad; latency {p['mocap_latency_s'] * 1e3:.0f} "
        f"ms; valves τ {p['valve_time_constant_s'] * 1e3:.0f} ms",
    ]
