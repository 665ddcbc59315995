"""The rod plant (hw/sim/rod.py): its geometry against the PCC arc, its statics without and
with gravity, and that it runs as a plant (stable, at rest where it should be)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from control.description import RobotDescription, load_description
from control.model import Robot
from hw.scene import Scene
from hw.sim.config import PlantConfig
from hw.sim.plant import SimPlant
from hw.sim.rod import RodArm

# Chamber 1 of segment 1 and chamber 2 of segment 2: two bends in different directions.
PRESSURES_PA = np.array([40000.0, 0, 0, 0, 30000.0, 0, 0, 0])
BOTH_BENT_PA = np.array([60000.0, 0, 0, 60000.0, 0, 0, 0, 0])
SETTLE_STEPS = 4000  # 4 s at 1 kHz: the slowest bending mode decays well before


@pytest.fixture(scope="module")
def description() -> RobotDescription:
    return load_description()


def settled(description: RobotDescription, config: PlantConfig, p: np.ndarray) -> SimPlant:
    plant = SimPlant(description, config, Scene(table_z_m=-10.0))
    plant.command(p, False)
    plant.step(SETTLE_STEPS)
    return plant


@pytest.mark.parametrize("links", [5, 20])
def test_a_uniform_bend_of_the_rod_is_the_pcc_arc_to_second_order(
    description: RobotDescription, links: int
) -> None:
    """Each joint at θ/N: every body lies where the closed-form arc puts it, within the
    tangent polygon's O(1/N²) error (≈ 0.25 mm at the tip at N = 20 for bends of 1.8 and
    1 rad; it quarters with each doubling of N), and
    the segments' summed bends are the PCC coordinates back."""
    robot, rod = Robot(description), RodArm(description, links)
    q = np.array([0.03, 1.3, -1.2, 0.8, 0.6])
    poses, arcs = rod.body_poses(rod.from_pcc(q)), robot.body_poses(q)
    bound_m = 0.3e-3 * (20 / links) ** 2
    for name in ("stage", "seg1", "tip"):
        assert np.linalg.norm(poses[name][:3, 3] - arcs[name][:3, 3]) < bound_m, name
        # Orientation: the alternating joint order leaves a twist that falls as 1/N.
        R = poses[name][:3, :3].T @ arcs[name][:3, :3]
        assert np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)) < 0.25 / links, name
    np.testing.assert_allclose(rod.bends(rod.from_pcc(q)), q, atol=1e-12)
    np.testing.assert_allclose(rod.tip_position(rod.from_pcc(q)), poses["tip"][:3, 3])


def test_without_gravity_the_rod_settles_on_the_pcc_arc_as_n_grows(
    description: RobotDescription,
) -> None:
    """Gravity off, a static pressure input: the rod's settled tip approaches the closed-form
    PCC arc of θ = K⁻¹A·p as N grows, within 1 mm at N = 20."""
    weightless = dataclasses.replace(description, gravity_m_s2=0.0)
    robot = Robot(weightless)
    errors = {}
    for links in (5, 10, 20):
        plant = settled(
            weightless, PlantConfig.exact(arm_model="rod", rod_links=links), PRESSURES_PA
        )
        assert np.abs(plant.q_dot).max() < 1e-3
        q = np.zeros(robot.nq)
        q[0] = plant.q[0]
        q[1:] = np.linalg.solve(robot.K[1:, 1:], (robot.A @ PRESSURES_PA)[1:])
        errors[links] = float(np.linalg.norm(plant.tip_position_m() - robot.tip_pose(q)[:3, 3]))
    shown = ", ".join(f"N={n}: {e * 1e3:.3f} mm" for n, e in errors.items())
    print(f"\nrod vs PCC arc, no gravity: tip error {shown}")
    assert errors[20] < 0.001
    assert errors[20] < errors[10] < errors[5]


def test_under_gravity_the_rods_curvature_is_not_constant_and_payload_bends_it_more(
    description: RobotDescription,
) -> None:
    """With gravity, a bent segment's joints near its base (carrying the weight below them)
    bend less than those near its end, so the settled rod is not an arc; its tip departs from
    the PCC plant's at the same pressures; and a payload lowers the rod's tip by more than the
    PCC plant's, the more the heavier it is. (Without payload the rod's tip sits above the
    PCC plant's: its ends, nearly unloaded, keep the chambers' curvature.)"""
    links = 10
    drops_rod, drops_pcc, gaps = [], [], []
    base_z = {}
    for payload in (0.0, 0.05, 0.1, 0.2):
        rod = settled(
            description, PlantConfig.exact(arm_model="rod", payload_kg=payload), BOTH_BENT_PA
        )
        pcc = settled(description, PlantConfig.exact(payload_kg=payload), BOTH_BENT_PA)
        z_rod, z_pcc = rod.tip_position_m()[2], pcc.tip_position_m()[2]
        if payload == 0.0:
            base_z = {"rod": z_rod, "pcc": z_pcc}
            bends = np.hypot(*rod.q[1:].reshape(-1, links, 2).transpose(2, 0, 1))
            for segment in bends:
                assert np.all(np.diff(segment) > 0), segment  # monotone from base to end
                assert segment[-1] > 1.5 * segment[0]
            assert abs(z_rod - z_pcc) > 0.005
        else:
            drops_rod.append(base_z["rod"] - z_rod)
            drops_pcc.append(base_z["pcc"] - z_pcc)
        gaps.append(z_pcc - z_rod)
    print(
        f"\nboth segments bent, payload 0/50/100/200 g: PCC tip z − rod tip z "
        f"{[f'{g * 1e3:+.1f} mm' for g in gaps]}"
    )
    assert all(r > p > 0 for r, p in zip(drops_rod, drops_pcc, strict=True))
    assert np.all(np.diff(gaps) > 0)  # the rod sags further below the PCC plant with payload


def test_the_rod_plant_comes_to_rest_straight_when_vented(description: RobotDescription) -> None:
    """Vented, default mismatch, released from a random bent shape with every joint moving:
    the rod's many stiff joints (integrated at 1 kHz) come to rest straight, the stage at the
    bottom of its stroke, where the PCC plant rests."""
    rod = SimPlant(description, PlantConfig(arm_model="rod"), Scene(table_z_m=-10.0))
    rng = np.random.default_rng(3)
    rod.q[1:] = rng.uniform(-0.08, 0.08, rod.q.size - 1)  # ~0.8 rad per segment at most
    rod.q_dot[1:] = rng.uniform(-2.0, 2.0, rod.q.size - 1)
    rod.command(np.zeros(8), False)
    rod.step(SETTLE_STEPS)
    pcc = settled(description, PlantConfig(), np.zeros(8))
    # From 0.08 rad and 2 rad/s per joint to below 1e-4 in 4 s: damped, not exploding.
    assert np.abs(rod.q_dot).max() < 1e-4
    assert np.abs(rod.q[1:]).max() < 1e-4
    np.testing.assert_allclose(rod.tip_position_m(), pcc.tip_position_m(), atol=1e-4)
    assert set(rod.body_poses()) == set(pcc.body_poses())


def test_the_arm_model_is_checked(description: RobotDescription) -> None:
    with pytest.raises(ValueError, match="arm_model"):
        PlantConfig(arm_model="spring")
    with pytest.raises(ValueError, match="rod_links"):
        PlantConfig(arm_model="rod", rod_links=0)
