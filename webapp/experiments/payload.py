"""`sopra experiment payload`: the largest payload with which the prismatic joint still fully
contracts at its PAM pressure limit (paper: 200 g; SoPrA alone carries 75 g).

In the simulated plant (its default mismatch), with a payload hanging at the tip, the arm
straight and unpressurized, the piston vented and the PAMs at their limit: the joint counts
as fully contracted when the stage rests within `CONTRACTED_M` of the top of its stroke
after `HOLD_S`. Bisection on the payload mass.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from control.description import RobotDescription
from hw.scene import Scene
from hw.sim.config import PlantConfig
from hw.sim.plant import SimPlant
from webapp.experiments.plant_summary import arm_line

CONTRACTED_M = 0.001
HOLD_S = 3.0


def final_extension_m(
    description: RobotDescription, payload_kg: float, config: PlantConfig | None = None
) -> float:
    """Stage extension after `HOLD_S` with PAMs at their limit and `payload_kg` at the tip."""
    cfg = dataclasses.replace(config or PlantConfig(), payload_kg=payload_kg)
    plant = SimPlant(description, cfg, Scene(table_z_m=-10.0))  # no table in the way
    p = np.zeros(plant.robot.n_channels)
    p[-1] = plant.limits_pa[-1]
    plant.command(p, False)
    plant.step(round(HOLD_S / cfg.dt_s))
    return float(plant.q[0])


def max_payload(
    description: RobotDescription,
    config: PlantConfig | None = None,
    resolution_kg: float = 0.005,
    progress: Callable[[str], None] = lambda _m: None,
) -> dict[str, Any]:
    """Bisect for the largest payload that still contracts the joint fully."""
    cfg = config or PlantConfig()
    lo, hi = 0.0, 0.1
    if final_extension_m(description, 0.0, cfg) > CONTRACTED_M:
        return {"max_payload_kg": 0.0, "note": "does not contract fully even without payload"}
    while final_extension_m(description, hi, cfg) <= CONTRACTED_M:  # bracket
        lo, hi = hi, 2.0 * hi
        if hi > 10.0:
            break
    while hi - lo > resolution_kg:
        mid = 0.5 * (lo + hi)
        ext = final_extension_m(description, mid, cfg)
        progress(f"  payload {mid * 1e3:.0f} g → stage at {ext * 1e3:.1f} mm")
        if ext <= CONTRACTED_M:
            lo = mid
        else:
            hi = mid
    return {
        "simulation": True,
        "max_payload_kg": lo,
        "resolution_kg": resolution_kg,
        "paper_max_payload_kg": 0.200,
        "sopra_alone_payload_kg": 0.075,
        "pam_pressure_limit_pa": description.prismatic.pam_pressure_limit_pa,
        "criterion": f"stage within {CONTRACTED_M * 1e3:.0f} mm of the top after {HOLD_S:g} s",
        "plant": dataclasses.asdict(cfg),
    }


def format_report(result: dict[str, Any]) -> str:
    """The payload figure for a person, beside the paper's, with the plant's mismatch."""
    lines: list[str] = []
    out = lines.append
    p = result["plant"]
    out(
        f"Payload (SIMULATION; plant masses ×{p['mass_scale']:.2f}, PAM curves "
        f"{p['pam_curve_shift_pa'] / 1e3:+.1f} kPa)"
    )
    out(arm_line(p))
    limit_bar = result["pam_pressure_limit_pa"] / 1e5
    out(
        f"largest payload that still fully contracts the prismatic joint at {limit_bar:.1f} "
        f"bar: {result['max_payload_kg'] * 1e3:.0f} g (±{result['resolution_kg'] * 1e3:.0f} g;"
        " paper 200 g, SoPrA alone 75 g)"
    )
    out(f"criterion: {result['criterion']}")
    return "\n".join(lines)
