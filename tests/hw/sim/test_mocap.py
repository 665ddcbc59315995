"""Mocap frames of the simulated plant: bodies, noise, latency and drops (in process)."""

from __future__ import annotations

import numpy as np
import pytest

from control.description import RobotDescription
from control.rotations import log_so3, matrix_from_quat, quat_from_matrix
from hw.messages import validate_mocap_frame
from hw.sim.config import PlantConfig
from hw.sim.mocap import MocapSynth
from hw.sim.plant import SimPlant

BODIES = ["mount", "stage", "seg1", "tip", "table", "object", "tape_roll_1", "tape_roll_2"]


def synth(description: RobotDescription, **config: float) -> tuple[SimPlant, MocapSynth]:
    cfg = PlantConfig.exact(**config)
    plant = SimPlant(description, cfg)
    plant.q = np.array([0.02, 0.3, -0.2, 0.1, 0.4])
    return plant, MocapSynth(plant, cfg, np.random.default_rng(3))


def test_noiseless_frame_equals_the_plant_bodies(description: RobotDescription) -> None:
    """No noise, no latency: each body's pose is the plant's, frames validate."""
    plant, mocap = synth(description)
    mocap.capture(1000)
    (frame,) = mocap.due(1000)
    validate_mocap_frame(frame)
    assert [b.name for b in frame.bodies] == BODIES
    poses = plant.body_poses()
    for b in frame.bodies:
        if b.name in poses:
            np.testing.assert_allclose(b.position_m, poses[b.name][:3, 3], atol=1e-15)
            q_want = quat_from_matrix(poses[b.name][:3, :3])
            assert abs(abs(np.dot(b.wxyz, q_want)) - 1.0) < 1e-12
        else:
            np.testing.assert_allclose(b.position_m, plant.scene.get(b.name).position_m)
    # And the straight arm's closed form: stage at −q_p, seg1 after l₁ + connector, tip 0.29 m.
    plant.q = np.array([0.03, 0.0, 0.0, 0.0, 0.0])
    straight = plant.body_poses()
    np.testing.assert_allclose(straight["stage"][:3, 3], [0, 0, -0.03], atol=1e-15)
    np.testing.assert_allclose(straight["seg1"][:3, 3], [0, 0, -0.03 - 0.145], atol=1e-15)
    np.testing.assert_allclose(straight["tip"][:3, 3], [0, 0, -0.03 - 0.29], atol=1e-15)


def test_noise_has_the_configured_spread_and_spares_the_mount(
    description: RobotDescription,
) -> None:
    """Position noise has the configured σ on every body but the fixed mount."""
    sigma = 0.001
    plant, mocap = synth(description, mocap_position_noise_m=sigma, mocap_rotation_noise_rad=0.01)
    poses = plant.body_poses()
    tip = poses["tip"][:3, 3]
    errors, mounts, angles = [], [], []
    for i in range(400):
        mocap.capture(i)
        (frame,) = mocap.due(i)
        validate_mocap_frame(frame)  # noisy quaternions stay unit
        by_name = {b.name: b for b in frame.bodies}
        errors.append(np.array(by_name["tip"].position_m) - tip)
        mounts.append((by_name["mount"].position_m, by_name["mount"].wxyz))
        turn = matrix_from_quat(by_name["seg1"].wxyz) @ poses["seg1"][:3, :3].T
        angles.append(np.linalg.norm(log_so3(turn)))
        assert all(b.wxyz[0] >= 0.0 for b in frame.bodies)
    assert np.std(errors) == pytest.approx(sigma, rel=0.1)
    assert np.abs(np.mean(errors, axis=0)).max() < 4 * sigma / np.sqrt(400)  # unbiased
    assert all(p == [0.0, 0.0, 0.0] and q == [1.0, 0.0, 0.0, 0.0] for p, q in mounts)
    # A rotation vector of σ per axis turns by √3 σ RMS.
    assert np.sqrt(np.mean(np.square(angles))) == pytest.approx(np.sqrt(3) * 0.01, rel=0.1)


def test_frames_come_due_after_the_latency(description: RobotDescription) -> None:
    """A frame captured at t is released at t + latency, not before."""
    _, mocap = synth(description, mocap_latency_s=0.004)
    mocap.capture(10_000_000)
    assert mocap.due(13_999_999) == []
    (frame,) = mocap.due(14_000_000)
    assert frame.t_ns == 10_000_000 and frame.seq == 0


def test_drops_show_as_seq_gaps(description: RobotDescription) -> None:
    """With a drop rate about that fraction of frames is missing; seq still counts captures."""
    _, mocap = synth(description, mocap_drop_rate=0.25)
    seqs = []
    for i in range(2000):
        mocap.capture(i)
        seqs += [f.seq for f in mocap.due(i)]
    assert seqs == sorted(set(seqs))
    assert 1 - len(seqs) / 2000 == pytest.approx(0.25, abs=0.04)
