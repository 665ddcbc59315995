"""Map ξ = m(q) to the augmented rigid chain: frames, Jm and J̇m (control/chain_map.py)."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
from hypothesis import given, settings
from hypothesis import strategies as st
from sopra_control_helpers import random_q, small_bend_qs

from control.model import Robot
from control.pcc import pcc_transform

MAX_SEGMENTS = 4

configurations = st.tuples(
    st.floats(0.0, 0.08),
    st.lists(
        st.tuples(st.floats(0.0, 1.5), st.floats(-math.pi, math.pi)),
        min_size=MAX_SEGMENTS,
        max_size=MAX_SEGMENTS,
    ),
)


def _q_from(robot: Robot, sample: tuple[float, list[tuple[float, float]]]) -> np.ndarray:
    q_p, bends = sample
    q = np.zeros(robot.nq)
    q[0] = q_p
    for i in range(robot.description.n_segments):
        theta, phi = bends[i]
        q[1 + 2 * i], q[2 + 2 * i] = theta * math.cos(phi), theta * math.sin(phi)
    return q


def _check_frames(robot: Robot, q: np.ndarray) -> None:
    data = robot.model.createData()
    xi = robot.chain_state(q, np.zeros(robot.nq)).xi
    pin.framesForwardKinematics(robot.model, data, xi)
    closed = robot.body_poses(q)
    names = ["mount", "stage", *[f"seg{i}" for i in range(1, robot.description.n_segments + 1)]]
    for name in [*names, "tip"]:
        T_pin = data.oMf[robot.model.getFrameId(name)].homogeneous
        np.testing.assert_allclose(T_pin, closed[name], rtol=0, atol=1e-9, err_msg=name)
    # Every section's end frame lies on the PCC arc: base · pcc(θ·j/n, L·j/n).
    for i, seg in enumerate(robot.description.segments, start=1):
        T_base = closed["stage"] if i == 1 else closed[f"seg{i - 1}"]
        tx, ty = q[2 * i - 1], q[2 * i]
        n = seg.sections
        for j in range(1, n + 1):
            T_arc = T_base @ pcc_transform(tx * j / n, ty * j / n, seg.length_m * j / n)
            T_pin = data.oMf[robot.model.getFrameId(f"seg{i}_s{j}_end")].homogeneous
            np.testing.assert_allclose(T_pin, T_arc, rtol=0, atol=1e-9, err_msg=f"seg{i}_s{j}")


def _fd_jm(robot: Robot, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    zero = np.zeros(robot.nq)
    cols = []
    for j in range(robot.nq):
        dq = np.zeros(robot.nq)
        dq[j] = h
        hi = robot.chain_state(q + dq, zero).xi
        lo = robot.chain_state(q - dq, zero).xi
        cols.append((hi - lo) / (2 * h))
    return np.stack(cols, axis=1)


def _check_jacobians(robot: Robot, q: np.ndarray, q_dot: np.ndarray) -> None:
    state = robot.chain_state(q, q_dot)
    assert state.xi.shape == (robot.chain.n_xi,)
    assert state.Jm.shape == state.Jm_dot.shape == (robot.chain.n_xi, robot.nq)
    assert np.all(np.isfinite(state.Jm)) and np.all(np.isfinite(state.Jm_dot))
    np.testing.assert_allclose(state.Jm, _fd_jm(robot, q), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(state.xi_dot, state.Jm @ q_dot, rtol=0, atol=1e-14)
    h = 1e-6
    Jm_hi = robot.chain_state(q + h * q_dot, q_dot).Jm
    Jm_lo = robot.chain_state(q - h * q_dot, q_dot).Jm
    np.testing.assert_allclose(state.Jm_dot, (Jm_hi - Jm_lo) / (2 * h), rtol=1e-6, atol=1e-6)


@settings(max_examples=25, deadline=None)
@given(configurations)
def test_chain_frames_equal_closed_form(arm: Robot, sample) -> None:
    """Pinocchio's seg<i>, tip and section-end frames at ξ = m(q) equal the closed-form PCC."""
    _check_frames(arm, _q_from(arm, sample))


def test_chain_frames_equal_closed_form_near_straight(arm: Robot) -> None:
    """The chain's frames equal the closed form at θ = 0, 1e-9 and 1e-3."""
    for q in small_bend_qs(arm):
        _check_frames(arm, q)


def test_jm_and_jm_dot_match_finite_differences(arm: Robot, rng: np.random.Generator) -> None:
    """Jm equals ∂ξ/∂q and J̇m equals dJm/dt along q̇ (central differences) for random q."""
    for q in random_q(arm, rng, 8):
        _check_jacobians(arm, q, rng.normal(0.0, 1.0, arm.nq))


def test_jm_and_jm_dot_near_straight(arm: Robot, rng: np.random.Generator) -> None:
    """Jm and J̇m match finite differences and are finite at θ = 0, 1e-9 and 1e-3."""
    for q in small_bend_qs(arm):
        _check_jacobians(arm, q, rng.normal(0.0, 1.0, arm.nq))


def test_chain_map_is_smooth_through_zero(arm: Robot) -> None:
    """ξ, Jm and J̇m change continuously as a bend passes through θ = 0 (no atan2 jump)."""
    q_dot = np.linspace(0.3, -0.4, arm.nq)
    previous = None
    for t in np.linspace(-2e-3, 2e-3, 41):
        q = np.zeros(arm.nq)
        q[1::2], q[2::2] = t * 0.6, -t * 0.8
        state = arm.chain_state(q, q_dot)
        if previous is not None:
            assert np.max(np.abs(state.xi - previous.xi)) < 1e-3
            assert np.max(np.abs(state.Jm - previous.Jm)) < 1e-3
            assert np.max(np.abs(state.Jm_dot - previous.Jm_dot)) < 1e-3
        previous = state


def test_prismatic_row_is_identity(arm: Robot, rng: np.random.Generator) -> None:
    """ξ₀ = q_p: the chain's prismatic joint copies the stage extension."""
    for q in random_q(arm, rng, 5):
        state = arm.chain_state(q, np.ones(arm.nq))
        assert state.xi[0] == q[0]
        np.testing.assert_array_equal(state.Jm[0], np.eye(arm.nq)[0])
        np.testing.assert_array_equal(state.Jm[1:, 0], 0.0)
        np.testing.assert_array_equal(state.Jm_dot[0], 0.0)


def test_compiled_map_equals_its_python_source(arm: Robot, rng: np.random.Generator) -> None:
    """The chain map runs compiled (control/jit.py); the same function run as Python gives
    the same ξ, ξ̇, Jm, J̇m and J̇m·q̇ (to rounding of the math library), bends small and large."""
    from control.chain_map import _evaluate

    chain = arm.chain
    for q in [*small_bend_qs(arm), *random_q(arm, rng, 20)]:
        q_dot = rng.normal(0.0, 1.0, arm.nq)
        ours = chain.evaluate(q, q_dot)
        theirs = tuple(np.zeros_like(a) for a in ours)
        _evaluate.py_func(q, q_dot, chain._lengths_m, chain._sections, *theirs)
        for a, b in zip(ours, theirs, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(ours.xi_ddot_bias, ours.Jm_dot @ q_dot, rtol=1e-12, atol=1e-15)


def test_a_reused_buffer_gives_what_a_fresh_one_gives(arm: Robot, rng: np.random.Generator) -> None:
    """`evaluate_into` one buffer, state after state (as `Robot.update` does): each result is
    exactly `evaluate`'s on fresh zeros, straight (zero bends) after bent and bent after
    straight, so nothing of an earlier state is left in the buffer."""
    chain = arm.chain
    buffer = chain.zeros()
    qs = [*random_q(arm, rng, 5), *small_bend_qs(arm), np.zeros(arm.nq), *random_q(arm, rng, 3)]
    for q in qs:
        q_dot = rng.normal(0.0, 1.0, arm.nq)
        reused = chain.evaluate_into(q, q_dot, buffer)
        assert reused is buffer
        for a, b in zip(reused, chain.evaluate(q, q_dot), strict=True):
            np.testing.assert_array_equal(a, b)
