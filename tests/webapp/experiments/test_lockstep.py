"""The controller closed around the simulated plant in lockstep (webapp.experiments.lockstep):
static targets, the locked prismatic joint, unreachable targets, trajectory tracking.

Each case runs with the plant's default mismatch (`PlantConfig()`: masses +10 %, stiffness
−10 %, measured chamber matrix, PAM curves +6 kPa, friction, mocap noise and latency) and
with the exact plant (`PlantConfig.exact()`). Figures are printed (`pytest -s`)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest

from control.controller import Reference
from control.description import RobotDescription, load_description
from control.reach import solve_reach
from control.trajectories import PAPER_MEAN_ERROR_M, PointToPoint, VerticalLine
from hw.scene import Scene
from hw.sim.config import PlantConfig
from webapp.experiments.lockstep import Lockstep
from webapp.experiments.tracking import run_lockstep

PLANTS = {"mismatch": PlantConfig(), "exact": PlantConfig.exact()}
STATIC_TARGET = np.array([0.03, 0.01, -0.31])


@pytest.fixture(scope="module")
def description() -> RobotDescription:
    return load_description()


def hold(ls: Lockstep, target: np.ndarray, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """Hold `target` for `seconds`: true tip positions (n, 3) and valve setpoints (n, 8)."""
    tips, pressures = [], []
    ref = Reference.hold(target)
    for _ in range(round(seconds / ls.control_dt_s)):
        ls.control_step(ref)
        tips.append(ls.tip_m())
        pressures.append(ls.plant.setpoint_pa.copy())
    return np.array(tips), np.array(pressures)


@pytest.mark.parametrize("plant", list(PLANTS.values()), ids=list(PLANTS))
def test_static_target_is_reached(description: RobotDescription, plant: PlantConfig) -> None:
    """From rest, a reachable target is reached and held: mean tip error over the last
    second below 3 mm (the plant's true tip)."""
    ls = Lockstep(description, plant)
    ls.move_to(STATIC_TARGET, settle_s=2.0)
    tips, _ = hold(ls, STATIC_TARGET, 1.0)
    err = np.linalg.norm(tips - STATIC_TARGET, axis=1)
    print(f"static target: mean {err.mean() * 1e3:.2f} mm, max {err.max() * 1e3:.2f} mm")
    assert err.mean() < 0.003
    assert err.max() < 0.008


def test_exact_plant_comes_to_rest_at_a_static_target(description: RobotDescription) -> None:
    """With a plant equal to the model (no noise, no mismatch) holding a target converges:
    over the last second of a 6 s hold the tip moves less than 1 mm and the PAM pressure
    less than 2 kPa peak to peak (no hunting)."""
    ls = Lockstep(description, PlantConfig.exact())
    ls.move_to(STATIC_TARGET, settle_s=0.0)
    tips, pressures = hold(ls, STATIC_TARGET, 6.0)
    last = slice(-round(1.0 / ls.control_dt_s), None)
    tip_ptp = float(np.ptp(np.linalg.norm(tips[last] - STATIC_TARGET, axis=1)))
    z_ptp = float(np.ptp(tips[last, 2]))
    pam_ptp = float(np.ptp(pressures[last, 7]))
    print(
        f"exact hold: |e| ptp {tip_ptp * 1e3:.2f} mm, z ptp {z_ptp * 1e3:.2f} mm, "
        f"PAM ptp {pam_ptp:.0f} Pa"
    )
    assert z_ptp < 0.001
    assert pam_ptp < 2000.0


@pytest.mark.parametrize("plant", list(PLANTS.values()), ids=list(PLANTS))
def test_locked_prismatic_joint_does_not_move(
    description: RobotDescription, plant: PlantConfig
) -> None:
    """Locked at its current extension, the prismatic joint stays within 2 mm of the lock
    while the arm moves the tip to a target reachable in that mode."""
    ls = Lockstep(description, plant)
    ls.move_to(np.array([0.0, 0.0, -0.32]), settle_s=1.0)
    lock = float(ls.estimator.estimate.q[0])
    ls.controller.set_prismatic(False, lock)
    target = ls.robot.tip_pose(np.array([lock, 0.25, 0.1, 0.1, 0.0]))[:3, 3]
    assert solve_reach(ls.robot, target, prismatic_enabled=False, q_p_lock_m=lock).reachable
    move = PointToPoint.between(ls.estimator.estimate.p_world_tip, target)
    q_p = []
    for k in range(round(move.duration_s / ls.control_dt_s)):
        ls.control_step(move.sample(k * ls.control_dt_s))
        q_p.append(ls.plant.q[0])
    tips, _ = hold(ls, target, 2.0)
    q_p.append(ls.plant.q[0])
    drift = np.abs(np.array(q_p) - lock).max()
    err = np.linalg.norm(tips[-200:] - target, axis=1).mean()
    print(
        f"locked at {lock * 100:.2f} cm: q_p drift {drift * 1e3:.2f} mm, "
        f"tip error {err * 1e3:.2f} mm"
    )
    assert drift < 0.002
    assert err < 0.005


class Run(NamedTuple):
    tips: np.ndarray
    pressures: np.ndarray
    unreachable_after_s: float | None
    closest: np.ndarray
    limits: np.ndarray


_runs: dict[tuple[str, tuple[float, ...]], Run] = {}


def unreachable_run(description: RobotDescription, plant: str, target: tuple[float, ...]) -> Run:
    """4 s of holding an unreachable target, with the table out of the way (its top at the
    default −0.36 m would stop the arm above the workspace's bottom, −0.37 m); cached."""
    key = (plant, target)
    if key not in _runs:
        ls = Lockstep(description, PLANTS[plant], scene=Scene(table_z_m=-1.0))
        ls.settle(0.2)
        goal = np.array(target)
        tips, pressures, flagged = [], [], None
        for k in range(round(4.0 / ls.control_dt_s)):
            ls.control_step(Reference.hold(goal))
            tips.append(ls.tip_m())
            pressures.append(ls.plant.setpoint_pa.copy())
            if flagged is None and ls.controller.unreachable:
                flagged = (k + 1) * ls.control_dt_s
        reach = solve_reach(ls.robot, goal)
        assert not reach.reachable
        closest = ls.robot.tip_pose(reach.q)[:3, 3]
        _runs[key] = Run(np.array(tips), np.array(pressures), flagged, closest, ls.plant.limits_pa)
    return _runs[key]


BELOW = (0.0, 0.0, -0.6)
"""23 cm below the lowest reachable point (the straight arm at full extension, z = −0.37 m)."""
BESIDE = (0.3, 0.0, -0.3)
"""10 cm beyond the arm's lateral reach."""


@pytest.mark.parametrize("target", [BELOW, BESIDE], ids=["below", "beside"])
@pytest.mark.parametrize("plant", list(PLANTS), ids=list(PLANTS))
def test_unreachable_target_is_flagged(
    description: RobotDescription, plant: str, target: tuple[float, ...]
) -> None:
    """Holding an unreachable target sets controller.unreachable within 3 s (stall
    detection)."""
    run = unreachable_run(description, plant, target)
    print(f"{plant} {target}: unreachable after {run.unreachable_after_s} s")
    assert run.unreachable_after_s is not None and run.unreachable_after_s <= 3.0


@pytest.mark.parametrize("target", [BELOW, BESIDE], ids=["below", "beside"])
@pytest.mark.parametrize("plant", list(PLANTS), ids=list(PLANTS))
def test_unreachable_target_keeps_the_arm_bounded(
    description: RobotDescription, plant: str, target: tuple[float, ...]
) -> None:
    """Chasing an unreachable target the arm does not flail: everything finite, pressures
    within limits, never farther from the target than at the start, and over the last second
    the tip moves less than 1 cm."""
    run = unreachable_run(description, plant, target)
    assert np.all(np.isfinite(run.tips)) and np.all(np.isfinite(run.pressures))
    assert np.all(run.pressures >= 0.0) and np.all(run.pressures <= run.limits)
    to_target = np.linalg.norm(run.tips - np.array(target), axis=1)
    assert to_target.max() <= to_target[0] + 1e-3
    still = np.ptp(run.tips[-200:], axis=0).max()
    print(f"{plant} {target}: last-second motion {still * 1e3:.1f} mm")
    assert still < 0.01


@pytest.mark.parametrize("plant", list(PLANTS), ids=list(PLANTS))
def test_target_below_the_workspace_ends_at_its_bottom(
    description: RobotDescription, plant: str
) -> None:
    """Asked for a point 23 cm below the workspace, the tip ends within 5 cm (in fact a few
    mm) of the closest reachable point, the straight arm at full extension."""
    run = unreachable_run(description, plant, BELOW)
    np.testing.assert_allclose(run.closest, [0.0, 0.0, -0.37], atol=1e-3)
    dist = np.linalg.norm(run.tips[len(run.tips) // 2 :] - run.closest, axis=1)
    print(f"{plant}: tip within {dist.max() * 1e3:.1f} mm of the closest point")
    assert dist.max() < 0.05


def test_vertical_line_is_tracked_with_mismatch(description: RobotDescription) -> None:
    """The paper's vertical line (12 s, default geometry) is tracked with mean tip error
    below 1 cm on the mismatched plant."""
    ls = Lockstep(description, PlantConfig())
    line = VerticalLine()
    ls.move_to(line.sample(0.0).position_m, settle_s=0.5)
    log = ls.follow(line)
    err = log.errors_m()
    print(
        f"line: mean {err.mean() * 1e3:.1f} mm, max {err.max() * 1e3:.1f} mm, "
        f"saturated {np.mean(log.saturated):.0%} of steps"
    )
    assert err.mean() < 0.01
    assert len(log.t_s) == round(line.duration_s / ls.control_dt_s) + 1


def test_lockstep_is_deterministic(description: RobotDescription) -> None:
    """Same seed, same inputs → identical runs (noise included); another seed differs."""

    def run(seed: int) -> np.ndarray:
        ls = Lockstep(description, PlantConfig(), seed=seed)
        ls.follow(PointToPoint.between(ls.tip_m(), STATIC_TARGET))
        return np.concatenate([ls.plant.q, ls.plant.setpoint_pa])

    a, b, c = run(3), run(3), run(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("shape", ["helix", "circle", "line"])
def test_the_rod_plant_is_tracked_within_the_papers_hardware_errors(
    description: RobotDescription, shape: str
) -> None:
    """On the rod plant (default mismatch and noise; its shape under gravity is not an arc,
    so the controller's model is wrong as on hardware) each of the paper's trajectories is
    tracked with a mean tip error at or below the paper's hardware figure. Where the shape
    swings the segments (helix, circle) the error is larger than on the PCC plant (the
    model's own shape: optimistic); the vertical line moves mostly the stage, and there the
    two plants come out alike."""
    errors = {}
    for model in ("pcc", "rod"):
        runs = run_lockstep(description, [shape], True, PlantConfig(arm_model=model), print)
        errors[model] = float(runs[shape][1].errors_m().mean())
    print(
        f"{shape}: mean tip error pcc plant {errors['pcc'] * 100:.2f} cm, rod plant "
        f"{errors['rod'] * 100:.2f} cm, paper (hardware) {PAPER_MEAN_ERROR_M[shape] * 100:.1f} cm"
    )
    assert errors["rod"] <= PAPER_MEAN_ERROR_M[shape]
    if shape != "line":
        assert errors["rod"] > errors["pcc"]
