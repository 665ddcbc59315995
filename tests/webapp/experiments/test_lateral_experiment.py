"""The lateral-stiffness experiment (webapp/experiments/lateral.py): shaft loads from inverse
dynamics, and the circle run with the joint contracted and extended (lockstep)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from control.description import RobotDescription, load_description
from control.model import Robot
from webapp.cli import main
from webapp.experiments.lateral import shaft_wrench


@pytest.fixture(scope="module")
def description() -> RobotDescription:
    return load_description()


@pytest.mark.parametrize("q", [[0.0, 0, 0, 0, 0], [0.05, 0.3, -0.2, 0.1, 0.4]])
def test_static_shaft_wrench_carries_the_weight_about_the_centre_of_mass(
    description: RobotDescription, q: list[float]
) -> None:
    """At rest the shaft carries the arm's weight, with the moment of that weight about the
    stage: F = (0, 0, W), M = (y_c W, −x_c W, 0) for the centre of mass (x_c, y_c)."""
    robot = Robot(description)
    q_a = np.array(q)
    zero = np.zeros(robot.nq)
    force, moment = shaft_wrench(robot, q_a, zero, zero)
    xi = robot.chain_state(q_a, zero).xi
    com = pin.centerOfMass(robot.model, robot.data, xi)
    weight = sum(i.mass for i in robot.model.inertias) * description.gravity_m_s2
    np.testing.assert_allclose(force, [0.0, 0.0, weight], atol=1e-9)
    np.testing.assert_allclose(moment[:2], [com[1] * weight, -com[0] * weight], atol=1e-9)
    assert moment[2] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.timeout(60)
def test_lateral_contracted_and_extended(
    description: RobotDescription, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`sopra experiment lateral --json --out`: both cases track the circle, the joint stays at
    its lock, the rigid shaft's stage does not move sideways, the shaft carries a load whose
    push follows the tip reference, and the figure is written."""
    assert main(["experiment", "lateral", "--json", "--out", str(tmp_path)]) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)
    assert "contracted (12 s simulated)" in captured.err
    assert result["simulation"] is True
    assert result["plant"]["mass_scale"] == 1.1
    stroke = description.prismatic.stroke_m
    for case, lock in (("contracted", 0.0), ("extended", stroke)):
        r = result[case]
        assert r["q_p_lock_m"] == lock
        assert abs(r["q_p_measured_m"]["min"] - lock) < 0.003
        assert abs(r["q_p_measured_m"]["max"] - lock) < 0.003
        assert r["stage_lateral_displacement_mm"]["max"] == 0.0
        assert 0.005 < r["shaft_moment_at_mount_nm"]["rms"] < 0.2
        assert r["shaft_lateral_force_n"]["max"] > 0.0
        assert r["base_push_vs_tip_reference_cos_mean"] > 0.8
        assert r["mean_tip_error_m"] < 0.012
        assert "_series" not in r
    assert Path(result["plot"]).stat().st_size > 10_000
