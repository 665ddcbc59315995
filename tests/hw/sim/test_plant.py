"""The simulated plant in process: its dynamics against the model, energy, actuation
directions, stability, input clamping, the grasp rule and table contact."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control import load_robot
from control.description import RobotDescription
from control.model import Robot
from hw.scene import GRASP_RADIUS_M, Scene, default_scene
from hw.sim.config import PlantConfig
from hw.sim.plant import SimPlant, _euler, _joint_forces, _valve_step

NQ, NC = 5, 8
PISTON, PAM = 6, 7


@pytest.fixture(scope="module")
def model() -> Robot:
    """The controller's model of the default arm."""
    return load_robot()


def free_scene() -> Scene:
    """A scene with the table far out of reach and nothing on it."""
    return Scene(table_z_m=-10.0)


def chamber_direction(k: int) -> np.ndarray:
    """Unit xy direction of chamber k = 0, 1, 2 (120°·k from body +x)."""
    beta = 2.0 * math.pi * k / 3.0
    return np.array([math.cos(beta), math.sin(beta)])


def hold(plant: SimPlant, pressure_pa: np.ndarray, seconds: float, gripper: bool = False) -> None:
    """Command `pressure_pa` and step the plant for `seconds`."""
    plant.command(pressure_pa, gripper)
    plant.step(round(seconds / plant.config.dt_s))


def channels(**pa: float) -> np.ndarray:
    """A setpoint vector from channel indices given as c0=…, c7=… [Pa]."""
    p = np.zeros(NC)
    for name, value in pa.items():
        p[int(name[1:])] = value
    return p


# --- dynamics against the model -------------------------------------------------------------

finite = {"allow_nan": False, "allow_infinity": False}
bends = st.lists(st.floats(-1.2, 1.2, **finite), min_size=4, max_size=4)
rates = st.lists(st.floats(-2.0, 2.0, **finite), min_size=4, max_size=4)
fractions = st.lists(st.floats(0.0, 1.0, **finite), min_size=NC, max_size=NC)


def assert_model_forward_dynamics(
    plant: SimPlant, model: Robot, q: np.ndarray, q_dot: np.ndarray, p: np.ndarray
) -> None:
    plant.pam_mode = model.pam.contraction_weight(float(q_dot[0]))
    got = plant.accelerations(q, q_dot, p)
    B, c, g, K, D, A, e = model.dynamics(q, q_dot)
    want = np.linalg.solve(B, A @ p - K @ q - D @ q_dot - c - g - e)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())


@settings(max_examples=80, deadline=None)
@given(
    q_p=st.floats(0.002, 0.04, **finite),
    bend=bends,
    q_p_dot=st.floats(-0.02, 0.02, **finite),
    bend_rate=rates,
    fraction=fractions,
)
def test_exact_plant_accelerations_equal_model_forward_dynamics(
    description: RobotDescription,
    model: Robot,
    q_p: float,
    bend: list[float],
    q_p_dot: float,
    bend_rate: list[float],
    fraction: list[float],
) -> None:
    """Exact plant, no contact or payload: q̈ = B⁻¹(A p − K q − D q̇ − c − g − e) of the model."""
    # q_p < 0.045 m keeps the tip (at most 0.29 m below the stage) above the table top.
    plant = SimPlant(description, PlantConfig.exact())
    q = np.array([q_p, *bend])
    q_dot = np.array([q_p_dot, *bend_rate])
    p = np.array(fraction) * model.pressure_limits_pa
    assert plant.robot.tip_pose(q)[2, 3] > plant.scene.table_z_m + 0.004
    assert_model_forward_dynamics(plant, model, q, q_dot, p)


@pytest.mark.parametrize("theta", [0.0, 1e-9, 1e-3])
def test_exact_plant_matches_model_near_straight(
    description: RobotDescription, model: Robot, theta: float
) -> None:
    """The match with the model holds at θ = 0, 1e-9 and 1e-3 (no singularity at straight)."""
    plant = SimPlant(description, PlantConfig.exact())
    q = np.array([0.02, theta, -theta, 0.5 * theta, theta])
    q_dot = np.array([0.001, 0.3, -0.2, 0.1, 0.4])
    p = np.linspace(0.1, 0.9, NC) * model.pressure_limits_pa
    assert_model_forward_dynamics(plant, model, q, q_dot, p)


# --- energy -----------------------------------------------------------------------------------


def energy_error(description: RobotDescription, dt_s: float) -> tuple[float, float]:
    """Max |E(t) − E(0)| and the kinetic energy's swing over 0.5 s of the conservative plant."""
    plant = SimPlant(description, PlantConfig.exact(dt_s=dt_s), free_scene())
    plant.K[:] = 0.0
    plant.D[:] = 0.0
    plant.A[0, -1] = 0.0  # the PAMs' elastic force e is A[0, -1]·p₀: gone with the column
    stroke = description.prismatic.stroke_m
    plant.q = np.array([stroke, 0.4, -0.2, -0.3, 0.5])
    plant.q_dot = np.array([0.0, 1.0, 0.5, -1.0, 0.8])

    def energies() -> tuple[float, float]:
        B = plant.robot.dynamics(plant.q, plant.q_dot).B
        kinetic = 0.5 * plant.q_dot @ B @ plant.q_dot
        return kinetic + plant.robot.potential_energy(plant.q), kinetic

    E0, _ = energies()
    errors, kinetic = [], []
    for _ in range(round(0.5 / dt_s)):
        plant.step()
        # The stage must stay on its stop, else the inelastic stop would take energy away.
        assert plant.q[0] == stroke and plant.q_dot[0] == 0.0
        assert np.abs(plant.q[1:]).max() < plant.config.bend_limit_rad
        E, T = energies()
        errors.append(abs(E - E0))
        kinetic.append(T)
    return max(errors), max(kinetic) - min(kinetic)


def test_unactuated_undamped_plant_conserves_energy_to_first_order(
    description: RobotDescription,
) -> None:
    """K = D = 0, no pressure, no PAM force: energy error is first order in dt and small.

    With zero pressures gravity holds the stage on its bottom stop (q_p = stroke, q̇_p = 0, the
    stop does no work) while the arm swings as a double pendulum; the table is out of reach.
    """
    err_1ms, swing = energy_error(description, 1e-3)
    err_half, _ = energy_error(description, 0.5e-3)
    ratio = err_1ms / err_half
    assert 1.6 < ratio < 2.6, f"energy error ratio {ratio:.3f} (dt 1 ms / 0.5 ms)"
    assert err_half < 0.01 * swing, f"error {err_half:.3g} J vs kinetic swing {swing:.3g} J"


# --- actuation directions ---------------------------------------------------------------------


@pytest.mark.parametrize("exact", [False, True], ids=["mismatch", "exact"])
@pytest.mark.parametrize("channel", range(6))
def test_chamber_step_bends_the_arm_away_from_the_chamber(
    description: RobotDescription, exact: bool, channel: int
) -> None:
    """A pressure step on a chamber moves the tip opposite to that chamber's xy direction."""
    config = PlantConfig.exact() if exact else PlantConfig()
    plant = SimPlant(description, config, free_scene())
    plant.step(200)
    before = plant.tip_position_m().copy()
    hold(plant, channels(**{f"c{channel}": 40000.0}), 0.8)
    moved = (plant.tip_position_m() - before)[:2]
    u = chamber_direction(channel % 3)
    assert np.linalg.norm(moved) > 0.01
    assert -moved @ u > 0.99 * np.linalg.norm(moved), f"tip moved {moved} for chamber {u}"
    segment = channel // 3
    bend = plant.q[1 + 2 * segment : 3 + 2 * segment]
    assert -bend @ u > 0.95 * np.linalg.norm(bend), f"segment bend {bend} for chamber {u}"


def test_pam_step_lifts_the_stage_and_a_piston_step_lowers_it(
    description: RobotDescription,
) -> None:
    """PAM at 1.9 bar pulls the stage up (q_p falls); then the piston at 0.5 bar pushes it down."""
    plant = SimPlant(description, PlantConfig(), free_scene())
    plant.step(200)
    start = plant.q[0]
    hold(plant, channels(c7=1.9e5), 0.6)
    lifted = plant.q[0]
    assert lifted < start - 0.05, f"q_p {start:.4f} → {lifted:.4f} m with the PAMs at 1.9 bar"
    stage_z_up = plant.body_poses()["stage"][2, 3]
    hold(plant, channels(c6=0.5e5), 0.6)
    assert plant.q[0] > lifted + 0.03, f"q_p {lifted:.4f} → {plant.q[0]:.4f} m with the piston"
    assert plant.body_poses()["stage"][2, 3] < stage_z_up - 0.03


# --- stability and inputs ---------------------------------------------------------------------


def test_random_setpoints_keep_the_state_finite_and_bounded(description: RobotDescription) -> None:
    """200 random setpoints in [0, limit], each held 50 ms: finite state, bends < 3 rad."""
    plant = SimPlant(description, PlantConfig())
    rng = np.random.default_rng(7)
    limits = plant.limits_pa
    stroke = description.prismatic.stroke_m
    for _ in range(200):
        plant.command(rng.uniform(0.0, 1.0, NC) * limits, bool(rng.random() < 0.3))
        for _ in range(50):
            plant.step()
            assert np.isfinite(plant.q).all() and np.isfinite(plant.q_dot).all()
            assert 0.0 <= plant.q[0] <= stroke
            for i in range(description.n_segments):
                assert math.hypot(*plant.q[1 + 2 * i : 3 + 2 * i]) < 3.0
            assert (plant.pressure_pa >= 0).all() and (plant.pressure_pa <= limits).all()


def test_command_clamps_setpoints_to_the_channel_limits(description: RobotDescription) -> None:
    """Setpoints are clamped to [0, limit]; NaN and ±inf become 0 Pa."""
    plant = SimPlant(description, PlantConfig())
    limits = plant.limits_pa
    sent = np.array([1e7, -5e4, math.nan, math.inf, -math.inf, 3e4, 2e6, -1.0])
    plant.command(sent, False)
    want = np.array([limits[0], 0.0, 0.0, 0.0, 0.0, 3e4, limits[6], 0.0])
    np.testing.assert_array_equal(plant.setpoint_pa, want)
    plant.command(list(limits * 0.5), False)  # any sequence of floats
    np.testing.assert_array_equal(plant.setpoint_pa, limits * 0.5)


@pytest.mark.parametrize("n", [0, 7, 9, 16])
def test_command_with_the_wrong_channel_count_is_refused(
    description: RobotDescription, n: int
) -> None:
    """A setpoint vector of the wrong length raises ValueError and leaves the setpoints alone."""
    plant = SimPlant(description, PlantConfig())
    plant.command(np.full(NC, 1e4), False)
    with pytest.raises(ValueError, match="channels"):
        plant.command(np.full(n, 1e4), False)
    with pytest.raises(ValueError, match="channels"):
        plant.command(np.full((2, 4), 1e4), False)
    np.testing.assert_array_equal(plant.setpoint_pa, np.full(NC, 1e4))


def test_measured_pressures_stay_within_their_limits(description: RobotDescription) -> None:
    """Over-limit and negative setpoints: measured pressures stay in [0, limit] and reach it."""
    plant = SimPlant(description, PlantConfig())
    limits = plant.limits_pa
    for sent in (np.full(NC, 1e9), np.full(NC, -1e9), np.full(NC, 1e9)):
        plant.command(sent, False)
        for _ in range(100):
            plant.step()
            assert (plant.pressure_pa >= 0.0).all() and (plant.pressure_pa <= limits).all()
    np.testing.assert_allclose(plant.pressure_pa, limits, rtol=1e-3)
    plant.vent()
    plant.step(100)
    assert (plant.pressure_pa < 1000.0).all()


def test_vent_zeroes_setpoints_but_keeps_the_gripper(description: RobotDescription) -> None:
    """vent() sets every setpoint to 0 Pa and leaves the gripper as it was."""
    plant = SimPlant(description, PlantConfig())
    plant.command(plant.limits_pa, True)
    plant.vent()
    np.testing.assert_array_equal(plant.setpoint_pa, np.zeros(NC))
    assert plant.gripper_closed


# --- grasp rule -------------------------------------------------------------------------------


def lifted_plant(description: RobotDescription) -> SimPlant:
    """The default scene with the stage pulled up by the PAMs, tip clear of the table."""
    plant = SimPlant(description, PlantConfig())
    hold(plant, channels(c7=1.9e5), 0.5)
    assert plant.q[0] < 0.002
    return plant


def put_object_under_tip(plant: SimPlant, offset_m: np.ndarray | None = None) -> None:
    obj = plant.scene.get("object")
    top = plant.tip_position_m() + (offset_m if offset_m is not None else np.zeros(3))
    obj.position_m = top - np.array([0.0, 0.0, obj.size_m[2]])
    assert obj.position_m[2] > plant.scene.table_z_m


def assert_above_table(scene: Scene) -> None:
    for obj in scene.objects:
        if obj.kind != "table":
            assert obj.position_m[2] >= scene.table_z_m, f"{obj.name} below the table"


def test_closing_at_the_object_top_grasps_and_the_object_follows_the_tip(
    description: RobotDescription,
) -> None:
    """Gripper closed at the object's top: held, its top follows the tip, its weight on the tip."""
    plant = lifted_plant(description)
    put_object_under_tip(plant, np.array([0.008, -0.008, 0.005]))  # within the grasp radius
    assert plant.scene.held is None
    hold(plant, channels(c7=1.9e5), 0.01, gripper=True)
    assert plant.scene.held == "object"
    obj = plant.scene.get("object")
    hold(plant, channels(c0=4e4, c7=1.9e5), 0.6, gripper=True)
    top = obj.position_m + np.array([0.0, 0.0, obj.size_m[2]])
    np.testing.assert_allclose(top, plant.tip_position_m(), atol=1e-12)
    # p_world_tip is the tip at the start of the last step: one step behind plant.q.
    np.testing.assert_allclose(top, plant.robot.tip_pose(plant.q)[:3, 3], atol=1e-3)
    assert np.linalg.norm(top[:2]) > 0.03  # it went along with the bend
    assert_above_table(plant.scene)


def test_closing_away_from_the_object_grasps_nothing(description: RobotDescription) -> None:
    """Gripper closed with the tip just outside the grasp radius: nothing is held."""
    plant = lifted_plant(description)
    put_object_under_tip(plant, np.array([GRASP_RADIUS_M + 0.002, 0.0, 0.0]))
    before = plant.scene.get("object").position_m.copy()
    hold(plant, channels(c7=1.9e5), 0.2, gripper=True)
    assert plant.scene.held is None
    np.testing.assert_array_equal(plant.scene.get("object").position_m, before)


def grasped(description: RobotDescription) -> SimPlant:
    plant = lifted_plant(description)
    put_object_under_tip(plant)
    hold(plant, channels(c7=1.9e5), 0.05, gripper=True)
    assert plant.scene.held == "object"
    return plant


def test_opening_drops_the_object_onto_the_table(description: RobotDescription) -> None:
    """Opened away from the tape rolls, the object stands on the table top."""
    plant = grasped(description)
    hold(plant, channels(c7=1.9e5), 0.05, gripper=False)
    obj = plant.scene.get("object")
    assert plant.scene.held is None
    assert obj.position_m[2] == plant.scene.table_z_m
    hold(plant, channels(c7=1.9e5), 0.2, gripper=False)  # and it stays there
    assert obj.position_m[2] == plant.scene.table_z_m


def test_opening_over_a_tape_roll_drops_the_object_into_its_hole(
    description: RobotDescription,
) -> None:
    """Opened with the object's centre within a roll's inner radius: it stands inside the roll."""
    plant = grasped(description)
    obj, roll = plant.scene.get("object"), plant.scene.get("tape_roll_1")
    roll.position_m = np.array([obj.position_m[0] + 0.01, obj.position_m[1], plant.scene.table_z_m])
    hold(plant, channels(c7=1.9e5), 0.05, gripper=False)
    assert plant.scene.inside("object", "tape_roll_1")
    assert not plant.scene.inside("object", "tape_roll_2")
    assert obj.position_m[2] == plant.scene.table_z_m


def test_opening_over_a_tape_roll_rim_leaves_the_object_on_the_rim(
    description: RobotDescription,
) -> None:
    """Opened over the roll's rim (between inner and outer radius): it rests on the rim."""
    plant = grasped(description)
    obj, roll = plant.scene.get("object"), plant.scene.get("tape_roll_2")
    roll.position_m = np.array(
        [obj.position_m[0] + 0.035, obj.position_m[1], plant.scene.table_z_m]
    )
    hold(plant, channels(c7=1.9e5), 0.05, gripper=False)
    assert obj.position_m[2] == pytest.approx(roll.position_m[2] + roll.size_m[2])
    assert not plant.scene.inside("object", "tape_roll_2")


def test_a_held_object_pushed_into_the_table_stays_above_it(description: RobotDescription) -> None:
    """Held object pressed down by the piston: no object's bottom ever goes below the table."""
    plant = grasped(description)
    plant.command(channels(c6=1e5), True)
    for _ in range(1000):
        plant.step()
        assert_above_table(plant.scene)
    assert plant.scene.held == "object"


def test_default_scene_objects_rest_on_the_table() -> None:
    """In the default scene every object and tape roll stands on the table top."""
    scene = default_scene()
    for obj in scene.objects:
        if obj.kind != "table":
            assert obj.position_m[2] == scene.table_z_m
    assert {o.name for o in scene.objects} == {"table", "object", "tape_roll_1", "tape_roll_2"}


# --- table contact ----------------------------------------------------------------------------


def test_lowered_stage_does_not_push_the_tip_far_into_the_table(
    description: RobotDescription,
) -> None:
    """PAM vented, piston at 1 bar: the straight arm's tip stays within 5 mm of the table top
    (a table 1 cm above the fully extended tip; the default one is out of its reach)."""
    plant = SimPlant(description, PlantConfig(), Scene(table_z_m=-0.36))
    plant.command(channels(c6=1e5), False)
    depth = []
    for _ in range(2000):
        plant.step()
        depth.append(plant.scene.table_z_m - plant.tip_position_m()[2])
    peak, final = max(depth), depth[-1]
    assert final > 0.0, "the tip should rest on the table (the stroke reaches below it)"
    assert peak < 0.005, f"tip {peak * 1e3:.1f} mm below the table (at rest {final * 1e3:.1f} mm)"


def test_compiled_plant_terms_equal_the_numpy_expressions() -> None:
    """The valve step (first order, slew, limits), τ = A p − K q − D q̇ − h and the Euler
    update, compiled, give what their numpy expressions give, NaN included."""
    rng = np.random.default_rng(7)
    for _ in range(50):
        setpoint = rng.uniform(-5e4, 4e5, 8)
        pressure = rng.uniform(-1e4, 3.5e5, 8)
        limits = rng.uniform(1e5, 3e5, 8)
        if rng.random() < 0.2:
            setpoint[rng.integers(8)] = math.nan
        gain, max_dp = 0.2, rng.uniform(10.0, 5e4)
        dp = np.minimum(np.maximum((setpoint - pressure) * gain, -max_dp), max_dp)
        want = np.minimum(np.maximum(pressure + dp, 0.0), limits)
        np.testing.assert_array_equal(_valve_step(setpoint, pressure, limits, gain, max_dp), want)
        A = rng.normal(size=(5, 8))
        K, D, q, q_dot, h = (rng.normal(size=5) for _ in range(5))
        p = rng.uniform(0, 3e5, 8)
        np.testing.assert_allclose(
            _joint_forces(A, p, K, D, q, q_dot, h),
            A @ p - K * q - D * q_dot - h,
            rtol=1e-12,
            atol=1e-9,
        )
        q_ddot, dt = rng.normal(size=5), 1e-3
        new_q, new_v = _euler(q, q_dot, q_ddot, dt)
        np.testing.assert_array_equal(new_v, q_dot + dt * q_ddot)
        np.testing.assert_array_equal(new_q, q + dt * (q_dot + dt * q_ddot))
