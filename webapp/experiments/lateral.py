"""`sopra experiment lateral`: the base while the tip tracks a circle, with the prismatic joint
locked fully contracted and fully extended (the paper's lateral-stiffness figure, Sec. IV-D).

Lockstep simulation (controller and plant in one process), no table in the way. The tip
follows a horizontal circle (chosen: radius `RADIUS_M`, two loops in `DURATION_S`; the paper
gives no size) centred on the axis, `CLEARANCE_M` above the lowest height at which every
point of it is reachable with the joint locked.

What is measured, per control step:
- the stage body's lateral displacement in the plant. The plant models the shaft as a
  perfect prismatic guide (no play, no lateral compliance), so this is zero by construction;
  the paper's base motion (larger when extended, "likely because the piston has more play")
  cannot appear. It is reported so that a plant with a compliant shaft would show it.
- the lateral load the shaft must carry instead: the wrench the shaft applies to the stage
  and everything below it, from inverse dynamics (RNEA) of the plant's own model at its true
  q, q̇, q̈ — lateral force [N] and bending moment at the stage [N·m], and the bending moment
  about the mount (where the shaft is guided) [N·m], which grows with the extension.
- the direction in which that moment pushes the base (toward the arm's centre of mass)
  against the tip reference's direction from the circle's centre (mean cosine): the paper
  observes that "the path taken by the base is similar to the tip reference trajectory" and
  attributes it to the weight of the arm's body.
- the tip error (plant's true tip against the reference).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from control.description import RobotDescription
from control.model import Robot
from control.reach import solve_reach
from control.trajectories import InclinedCircle
from hw.scene import Scene
from hw.sim.config import PlantConfig, plant_description
from webapp.experiments.lockstep import Lockstep
from webapp.experiments.plant_summary import plant_lines

Array = NDArray[np.float64]
Progress = Callable[[str], None]

RADIUS_M = 0.03
DURATION_S = 12.0
CLEARANCE_M = 0.003
CASES = ("contracted", "extended")


def circle_for(robot: Robot, q_p_lock_m: float, duration_s: float = DURATION_S) -> InclinedCircle:
    """The horizontal tip circle reachable with the joint locked at `q_p_lock_m`."""
    z_straight = float(robot.tip_pose(np.r_[q_p_lock_m, np.zeros(robot.nq - 1)])[2, 3])
    for dz in np.arange(0.0, 0.06, 0.002):
        circle = InclinedCircle(
            duration_s=duration_s,
            center_m=(0.0, 0.0, z_straight + dz),
            radius_m=RADIUS_M,
            inclination_rad=0.0,
        )
        if all(
            solve_reach(robot, p, prismatic_enabled=False, q_p_lock_m=q_p_lock_m).reachable
            for p in circle.positions(24)
        ):
            return dataclasses.replace(circle, center_m=(0.0, 0.0, z_straight + dz + CLEARANCE_M))
    raise RuntimeError(f"no reachable {RADIUS_M * 100:.0f} cm circle at q_p = {q_p_lock_m} m")


def shaft_wrench(robot: Robot, q: Array, q_dot: Array, q_ddot: Array) -> tuple[Array, Array]:
    """Force [N] and moment about the stage origin [N·m] (world axes) that the shaft applies
    to the stage and everything below it, at a state and its acceleration (RNEA)."""
    chain = robot.chain_state(q, q_dot)
    xi_ddot = chain.Jm @ q_ddot + chain.xi_ddot_bias
    pin.rnea(robot.model, robot.data, chain.xi, chain.xi_dot, xi_ddot)
    f = robot.data.f[1]  # joint 1 = the prismatic joint; its frame is world-aligned
    return np.array(f.linear), np.array(f.angular)


def _stats(values: Array) -> dict[str, float]:
    return {"max": float(values.max()), "rms": float(np.sqrt(np.mean(values**2)))}


def run_case(
    description: RobotDescription,
    case: str,
    plant_config: PlantConfig,
    duration_s: float = DURATION_S,
    seed: int = 0,
) -> dict[str, Any]:
    """One case (`contracted` or `extended`): tracking log and base figures."""
    stroke = description.prismatic.stroke_m
    q_lock = 0.0 if case == "contracted" else stroke
    robot = Robot(description)
    truth = Robot(plant_description(description, plant_config))
    circle = circle_for(robot, q_lock, duration_s)
    sim = Lockstep(description, plant_config, scene=Scene(table_z_m=-10.0), seed=seed)
    sim.settle(0.3)
    sim.controller.set_prismatic(False, q_lock)
    sim.move_to(circle.sample(0.0).position_m, settle_s=1.5)
    n = round(circle.duration_s / sim.control_dt_s)
    t, ref, tip, stage, force, moment, q_p = [], [], [], [], [], [], []
    for k in range(n + 1):
        r = circle.sample(k * sim.control_dt_s)
        sim.control_step(r)
        plant = sim.plant
        f, m = shaft_wrench(truth, plant.q, plant.q_dot, plant.q_ddot)
        t.append(k * sim.control_dt_s)
        ref.append(r.position_m)
        tip.append(sim.tip_m())
        stage.append(plant.body_poses()["stage"][:3, 3])
        force.append(f)
        moment.append(m)
        q_p.append(plant.q[0])
    ref_a, tip_a, stage_a = np.array(ref), np.array(tip), np.array(stage)
    force_a, moment_a, q_p_a = np.array(force), np.array(moment), np.array(q_p)
    error = np.linalg.norm(tip_a - ref_a, axis=1)
    lateral = np.linalg.norm(stage_a[:, :2] - stage_a[0, :2], axis=1)
    f_lat = np.linalg.norm(force_a[:, :2], axis=1)
    m_stage = np.linalg.norm(moment_a[:, :2], axis=1)
    # About the mount: M_o = M_s + (p_s − p_o) × F, p_s − p_o = (0, 0, −q_p).
    m_mount_v = moment_a + np.cross(stage_a, force_a)
    m_mount = np.linalg.norm(m_mount_v[:, :2], axis=1)
    # The moment's push on the base points toward the arm's centre of mass: (−M_y, M_x).
    push = np.stack([-moment_a[:, 1], moment_a[:, 0]], axis=1)
    radial = ref_a[:, :2] - np.asarray(circle.center_m[:2])
    cos = np.sum(push * radial, axis=1) / (
        np.linalg.norm(push, axis=1) * np.linalg.norm(radial, axis=1) + 1e-12
    )
    return {
        "q_p_lock_m": q_lock,
        "q_p_measured_m": {"min": float(q_p_a.min()), "max": float(q_p_a.max())},
        "circle": {
            "center_m": list(circle.center_m),
            "radius_m": circle.radius_m,
            "duration_s": circle.duration_s,
            "loops": circle.loops,
        },
        "stage_lateral_displacement_mm": {k: v * 1e3 for k, v in _stats(lateral).items()},
        "shaft_lateral_force_n": _stats(f_lat),
        "shaft_moment_at_stage_nm": _stats(m_stage),
        "shaft_moment_at_mount_nm": _stats(m_mount),
        "shaft_axial_force_n_mean": float(force_a[:, 2].mean()),
        "base_push_vs_tip_reference_cos_mean": float(cos.mean()),
        "mean_tip_error_m": float(error.mean()),
        "max_tip_error_m": float(error.max()),
        "_series": {
            "t_s": np.array(t),
            "reference_m": ref_a,
            "tip_m": tip_a,
            "push_m": push / np.maximum(force_a[:, 2:3], 1e-9),
            "moment_at_mount_nm": m_mount,
        },
    }


def plot_lateral(result: dict[str, Any], path: Path) -> None:
    """Per case: tip path vs reference (top view) and the base's push path; loads over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 9))
    for col, case in enumerate(CASES):
        s = result[case]["_series"]
        ax = axes[0, col]
        ax.plot(*(s["reference_m"][:, :2].T * 100), "k--", lw=1.0, label="tip reference")
        ax.plot(*(s["tip_m"][:, :2].T * 100), "C0", lw=0.9, label="tip")
        ax.plot(*(s["push_m"].T * 100), "C3", lw=1.2, label="arm's CoM over the base (load path)")
        ax.plot([0], [0], "k+", ms=10, label="stage (plant: rigid shaft, no motion)")
        ax.set_aspect("equal")
        ax.set_xlabel("x [cm]")
        ax.set_ylabel("y [cm]")
        r = result[case]
        ax.set_title(
            f"{case} (q_p {r['q_p_lock_m'] * 100:.0f} cm) — simulation\n"
            f"stage lateral max {r['stage_lateral_displacement_mm']['max']:.2f} mm; "
            f"tip error mean {r['mean_tip_error_m'] * 1e3:.1f} mm",
            fontsize=9,
        )
        ax.legend(fontsize=7, loc="upper right")
        a = axes[1, col]
        a.plot(s["t_s"], s["moment_at_mount_nm"] * 1e3, "C3", lw=0.9)
        a.set_xlabel("t [s]")
        a.set_ylabel("shaft bending moment at the mount [N·mm]")
        a.set_title(
            f"lateral force max {r['shaft_lateral_force_n']['max'] * 1e3:.0f} mN, moment max "
            f"{r['shaft_moment_at_mount_nm']['max'] * 1e3:.1f} N·mm",
            fontsize=9,
        )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_lateral(
    description: RobotDescription,
    *,
    duration_s: float = DURATION_S,
    out_dir: Path | None = None,
    progress: Progress = lambda _m: None,
) -> dict[str, Any]:
    """Both cases; the command's JSON (series dropped, plot written when `out_dir`)."""
    plant = PlantConfig()
    result: dict[str, Any] = {
        "simulation": True,
        "mode": "lockstep in one process, figures from the plant's true state",
        "plant": dataclasses.asdict(plant),
        "paper": "base movement very small in both cases, slightly more when fully extended "
        "(piston play); base path similar to the tip reference (figure only, no numbers)",
        "plant_shaft": "rigid prismatic guide: no play or lateral compliance modelled",
    }
    for case in CASES:
        progress(f"  {case} ({duration_s:.0f} s simulated)…")
        result[case] = run_case(description, case, plant, duration_s)
    if out_dir is not None:
        path = out_dir / "lateral.png"
        plot_lateral(result, path)
        result["plot"] = str(path)
    for case in CASES:
        result[case].pop("_series")
    return result


def format_report(result: dict[str, Any]) -> str:
    """Human-readable table of a lateral result."""

    lines = [
        f"Lateral stiffness (SIMULATION, {result['mode']})",
        *plant_lines(result["plant"]),
        f"plant shaft: {result['plant_shaft']}",
        "",
        f"{'case':11} {'stage lat. max/rms':>19} {'F_lat max':>10} {'M_mount max/rms':>16} "
        f"{'push·ref cos':>13} {'tip err mean/max':>17}",
    ]
    for case in CASES:
        r = result[case]
        d, f, m = (
            r["stage_lateral_displacement_mm"],
            r["shaft_lateral_force_n"],
            r["shaft_moment_at_mount_nm"],
        )
        lines.append(
            f"{case:11} {d['max']:8.2f}/{d['rms']:.2f} mm {f['max'] * 1e3:7.0f} mN "
            f"{m['max'] * 1e3:6.1f}/{m['rms'] * 1e3:.1f} N·mm "
            f"{r['base_push_vs_tip_reference_cos_mean']:12.2f} "
            f"{r['mean_tip_error_m'] * 1e3:8.1f}/{r['max_tip_error_m'] * 1e3:.1f} mm"
        )
    lines.append(f"paper (hardware): {result['paper']}")
    if "plot" in result:
        lines.append(f"plot: {result['plot']}")
    return "\n".join(lines)
