"""Bounded pressure allocation (control/allocation.py): hardware limits always hold, feasible
demands are met exactly with the least pressure, infeasible ones are cut keeping the bending
direction, and the PAMs carry the static pressure as feedforward."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control.allocation import Allocation, Allocator
from control.model import Robot

CHAMBERS = (slice(0, 3), slice(3, 6))
ROWS = (slice(1, 3), slice(3, 5))
PISTON, PAM = 6, 7

unit = st.floats(0.0, 1.0)
p0_pa = st.floats(-5e4, 1.5e5)
"""PAM zero-force pressures: the default arm's p₀ = p_s − W/α lies in about [2e4, 1.3e5] Pa."""


@pytest.fixture(scope="module")
def allocator(robot: Robot) -> Allocator:
    return Allocator(robot.A, robot.pressure_limits_pa)


def row_scale(robot: Robot) -> np.ndarray:
    """Largest generalized force each row of A can produce at the channel limits (nq,)."""
    return np.abs(robot.A) @ robot.pressure_limits_pa


def e_of(robot: Robot, p0: float) -> np.ndarray:
    """The PAMs' elastic force e (nq,) for a zero-force pressure p₀."""
    e = np.zeros(robot.nq)
    e[0] = robot.A[0, PAM] * p0
    return e


def check_hardware_limits(robot: Robot, a: Allocation, slack_pa: float = 1e-6) -> None:
    """Pressures within [0, limit] (to `slack_pa`), never piston and PAM together."""
    p = a.pressure_pa
    assert np.all(np.isfinite(p))
    assert np.all(p >= -slack_pa), f"negative pressure {p}"
    over = p - robot.pressure_limits_pa
    assert np.all(over <= slack_pa), f"over the limit by {over}"
    assert not (p[PISTON] > slack_pa and p[PAM] > slack_pa), "piston and PAM both driving"


demand = st.lists(st.floats(-3.0, 3.0), min_size=5, max_size=5)
"""Generalized forces as fractions of each row's range (up to 3× what the hardware can do)."""


@settings(max_examples=500, deadline=None)
@given(tau_frac=demand, p0=p0_pa)
def test_pressures_are_exactly_within_the_hardware_range(
    robot: Robot, allocator: Allocator, tau_frac: list[float], p0: float
) -> None:
    """No pressure below 0 Pa or above its limit, not even by rounding (a valve driver may
    refuse −1e-12 Pa), and never piston and PAM both above 0."""
    a = allocator.allocate(np.array(tau_frac) * row_scale(robot), p0)
    p = a.pressure_pa
    assert np.all(p >= 0.0), f"negative pressure {p[p < 0]}"
    assert np.all(p <= robot.pressure_limits_pa), f"over by {(p - robot.pressure_limits_pa).max()}"
    assert not (p[PISTON] > 0.0 and p[PAM] > 0.0)


@settings(max_examples=500, deadline=None)
@given(tau_frac=demand, p0=p0_pa)
def test_limits_hold_for_any_demand(
    robot: Robot, allocator: Allocator, tau_frac: list[float], p0: float
) -> None:
    """Whatever the demand: pressures within [0, limit] (to 1e-6 Pa), never piston and PAM
    together, delivered = A p − e, unmet = τ − delivered, saturated iff something was cut."""
    tau = np.array(tau_frac) * row_scale(robot)
    a = allocator.allocate(tau, p0)
    check_hardware_limits(robot, a)
    np.testing.assert_allclose(a.delivered, robot.A @ a.pressure_pa - e_of(robot, p0), atol=1e-12)
    np.testing.assert_allclose(a.unmet, tau - a.delivered, atol=1e-12)
    assert 0.0 <= a.cut_fraction <= 1.0
    assert a.saturated == (a.cut_fraction > 0.0)


@st.composite
def feasible(draw: st.DrawFn, robot: Robot) -> tuple[np.ndarray, np.ndarray, float]:
    """(p_true, τ = A p_true − e, p₀): chambers in [0, limit/2], one of piston or PAM."""
    lim = robot.pressure_limits_pa
    p = np.array([draw(unit) * 0.5 * lim[k] for k in range(6)] + [0.0, 0.0])
    p[draw(st.sampled_from([PISTON, PAM]))] = draw(unit) * 0.5 * lim[PAM]
    p[PISTON] = min(p[PISTON], 0.5 * lim[PISTON])
    p0 = draw(p0_pa)
    return p, robot.A @ p - e_of(robot, p0), p0


@settings(max_examples=500, deadline=None)
@given(data=st.data())
def test_feasible_demands_are_met_exactly(
    robot: Robot, allocator: Allocator, data: st.DataObject
) -> None:
    """τ = A p − e with p within limits (one of piston/PAM) is delivered exactly (1e-9 of
    each row's range), unsaturated, with no more pressure per segment than p itself."""
    p_true, tau, p0 = data.draw(feasible(robot))
    a = allocator.allocate(tau, p0)
    check_hardware_limits(robot, a)
    np.testing.assert_allclose(a.unmet, 0.0, atol=1e-9 * row_scale(robot).max())
    assert np.all(np.abs(a.unmet) <= 1e-9 * row_scale(robot))
    assert not a.saturated and a.cut_fraction == 0.0
    for chambers in CHAMBERS:
        # The minimum-pressure solution: at least one chamber vented, none above p_true.
        seg = a.pressure_pa[chambers]
        assert seg.min() <= 1e-9 * robot.pressure_limits_pa[chambers].max()
        assert np.all(seg <= p_true[chambers] + 1e-6)
    np.testing.assert_allclose(a.pressure_pa[6:], p_true[6:], rtol=1e-9, atol=1e-6)


@st.composite
def overloaded_segment(draw: st.DrawFn, robot: Robot) -> tuple[int, np.ndarray, float]:
    """(segment, τ, factor): one segment's minimum-pressure solution is `factor` × its limit."""
    seg = draw(st.sampled_from([0, 1]))
    lim = robot.pressure_limits_pa[CHAMBERS[seg]]
    u = np.array([draw(unit) for _ in range(3)])
    vented = draw(st.sampled_from([0, 1, 2]))
    u[vented] = 0.0  # the minimum-pressure form: one chamber vented …
    u[(vented + draw(st.sampled_from([1, 2]))) % 3] = 1.0  # … and one at the largest share
    factor = draw(st.floats(1.01, 20.0))
    p = np.zeros(8)
    p[CHAMBERS[seg]] = factor * u * lim
    # The other segment and the prismatic row stay feasible.
    other = CHAMBERS[1 - seg]
    p[other] = [draw(unit) * 0.5 * v for v in robot.pressure_limits_pa[other]]
    p[PAM] = draw(unit) * 0.5 * robot.pressure_limits_pa[PAM]
    return seg, robot.A @ p - e_of(robot, 5e4), factor


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_infeasible_segment_is_cut_along_its_direction(
    robot: Robot, allocator: Allocator, data: st.DataObject
) -> None:
    """A segment demand beyond its chambers is scaled down: saturated, cut_fraction in (0, 1],
    delivered bending moment parallel to (same direction as) the demanded one."""
    seg, tau, factor = data.draw(overloaded_segment(robot))
    a = allocator.allocate(tau, 5e4)
    check_hardware_limits(robot, a)
    assert a.saturated
    assert 0.0 < a.cut_fraction <= 1.0
    assert a.cut_fraction == pytest.approx(1.0 - 1.0 / factor, rel=1e-9)
    want, got = tau[ROWS[seg]], a.delivered[ROWS[seg]]
    cross = want[0] * got[1] - want[1] * got[0]
    assert abs(cross) <= 1e-9 * np.linalg.norm(want) * np.linalg.norm(got)
    assert want @ got > 0
    np.testing.assert_allclose(np.linalg.norm(got), np.linalg.norm(want) / factor, rtol=1e-9)
    # The chamber that limits sits exactly at its limit.
    lim = robot.pressure_limits_pa[CHAMBERS[seg]]
    assert a.pressure_pa[CHAMBERS[seg]].max() == pytest.approx(lim.max(), rel=1e-12)
    # The feasible rest is still met exactly.
    other = ROWS[1 - seg]
    np.testing.assert_allclose(a.unmet[other], 0.0, atol=1e-9 * row_scale(robot).max())
    assert abs(a.unmet[0]) <= 1e-9 * row_scale(robot)[0]


@pytest.mark.parametrize("channel", [PISTON, PAM], ids=["piston", "pam"])
@pytest.mark.parametrize("factor", [1.5, 4.0])
def test_infeasible_prismatic_demand_saturates_its_actuator(
    robot: Robot, allocator: Allocator, channel: int, factor: float
) -> None:
    """A prismatic demand beyond the piston's (or PAM's) limit puts that actuator at its limit,
    the other at 0, and reports saturation with the cut in the demand's direction."""
    p0 = 5e4
    p = np.zeros(8)
    p[channel] = factor * robot.pressure_limits_pa[channel]
    tau = robot.A @ p - e_of(robot, p0)
    a = allocator.allocate(tau, p0)
    check_hardware_limits(robot, a)
    assert a.saturated and 0.0 < a.cut_fraction <= 1.0
    assert a.pressure_pa[channel] == robot.pressure_limits_pa[channel]
    assert a.pressure_pa[PISTON + PAM - channel] == 0.0
    assert np.sign(a.delivered[0]) == np.sign(tau[0])
    assert abs(a.delivered[0]) < abs(tau[0])


@pytest.mark.parametrize("channel", [PISTON, PAM], ids=["piston", "pam"])
@pytest.mark.parametrize("p0", [5e4])
def test_prismatic_cut_fraction_is_the_fraction_of_the_demand_cut(
    robot: Robot, allocator: Allocator, channel: int, p0: float
) -> None:
    """cut_fraction is, as documented, the fraction of the prismatic joint's demand that was
    cut: |unmet_p| / |τ_p| (the same measure as for a segment)."""
    p = np.zeros(8)
    p[channel] = 2.0 * robot.pressure_limits_pa[channel]
    tau = robot.A @ p - e_of(robot, p0)
    a = allocator.allocate(tau, p0)
    assert a.saturated
    assert a.cut_fraction == pytest.approx(abs(a.unmet[0]) / abs(tau[0]), rel=1e-9)


def test_zero_demand_needs_no_chamber_pressure(robot: Robot, allocator: Allocator) -> None:
    """τ = 0 on the bends needs no chamber pressure (equal pressures would bend nothing)."""
    a = allocator.allocate(np.zeros(5), 4e4)
    np.testing.assert_allclose(a.pressure_pa[:6], 0.0, atol=1e-12)
    assert a.pressure_pa[PAM] == pytest.approx(4e4)  # zero net force: p_M = p₀
    assert a.pressure_pa[PISTON] == 0.0


def _static_tau(robot: Robot, q: np.ndarray) -> np.ndarray:
    dyn = robot.dynamics(q, np.zeros(robot.nq))
    return dyn.K @ q + dyn.g


@pytest.mark.parametrize("q_p", [0.0, 0.013, 0.04, 0.0675, 0.08])
def test_straight_arm_held_still_gets_the_static_pam_pressure(
    robot: Robot, allocator: Allocator, q_p: float
) -> None:
    """Holding the straight arm still (τ = g): the PAM is at p_s(q_p, 0) of eq. 2, the piston
    and the chambers vented."""
    q = np.array([q_p, 0.0, 0.0, 0.0, 0.0])
    tau = _static_tau(robot, q)
    a = allocator.allocate(tau, robot.pam.zero_force_pressure_pa(q_p, 0.0))
    assert a.pressure_pa[PAM] == pytest.approx(robot.pam.static_pressure_pa(q_p, 0.0), rel=1e-9)
    assert a.pressure_pa[PISTON] == 0.0
    np.testing.assert_allclose(a.pressure_pa[:6], 0.0, atol=1e-6)
    assert not a.saturated


@settings(max_examples=100, deadline=None)
@given(
    q=st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4),
    q_p=st.floats(0.0, 0.08),
    q_p_dot=st.floats(-0.02, 0.02),
    extra_n=st.floats(-3.0, 3.0),
)
def test_pam_pressure_is_static_pressure_minus_extra_demand(
    robot: Robot, allocator: Allocator, q: list[float], q_p: float, q_p_dot: float, extra_n: float
) -> None:
    """Docstring arithmetic: with τ_p = g_p + τ' the PAM gets p_s(q_p, q̇_p) − τ'/α (α the
    PAMs' force per Pa) whenever that is ≥ 0, for any bend (g_p = −W does not depend on it)."""
    qv = np.array([q_p, *q])
    tau = _static_tau(robot, qv)
    weight = robot.description.moving_mass_kg * robot.description.gravity_m_s2
    assert tau[0] == pytest.approx(-weight, rel=1e-9)
    tau[0] += extra_n
    alpha = -robot.A[0, PAM]
    expected = robot.pam.static_pressure_pa(q_p, q_p_dot) - extra_n / alpha
    a = allocator.allocate(tau, robot.pam.zero_force_pressure_pa(q_p, q_p_dot))
    if 0.0 <= expected <= robot.pressure_limits_pa[PAM]:
        assert a.pressure_pa[PAM] == pytest.approx(expected, rel=1e-9)
        assert a.pressure_pa[PISTON] == 0.0
    elif expected < 0.0:
        assert a.pressure_pa[PAM] == 0.0
        assert a.pressure_pa[PISTON] > 0.0
    assert abs(a.unmet[0]) <= 1e-9 * row_scale(robot)[0] or a.saturated


def test_piston_takes_over_when_the_pam_would_need_vacuum(
    robot: Robot, allocator: Allocator
) -> None:
    """A downward demand beyond what venting the PAMs gives is met by the piston:
    p_piston = (τ_p + a_pam p₀) / a_piston."""
    p0 = 6e4
    tau = np.zeros(5)
    tau[0] = -robot.A[0, PAM] * p0 + 2.0  # 2 N more than the vented PAMs' elastic push
    a = allocator.allocate(tau, p0)
    assert a.pressure_pa[PAM] == 0.0
    assert a.pressure_pa[PISTON] == pytest.approx(2.0 / robot.A[0, PISTON], rel=1e-12)
    assert abs(a.unmet[0]) < 1e-12
    assert not math.isnan(a.cut_fraction)


def test_constructor_rejects_actuators_that_cannot_work(robot: Robot) -> None:
    """Chambers that cannot bend every way, or a piston/PAM with the wrong sign, raise."""
    A = robot.A.copy()
    A[1:3, 0:3] = [[1.0, 1.0, 0.0], [0.0, 1.0, 1.0]]  # nullspace (1, −1, 1): not all positive
    with pytest.raises(ValueError, match="segment 1"):
        Allocator(A, robot.pressure_limits_pa)
    B = robot.A.copy()
    B[0, PAM] = -B[0, PAM]
    with pytest.raises(ValueError, match="piston"):
        Allocator(B, robot.pressure_limits_pa)


def test_a_demand_of_the_wrong_length_is_refused(robot: Robot) -> None:
    """The compiled allocation does not check its indices: a demand that is not (nq,) is
    refused before it runs."""
    alloc = Allocator(robot.A, robot.pressure_limits_pa)
    for tau in (np.zeros(robot.nq - 1), np.zeros(robot.nq + 1), np.zeros((robot.nq, 1))):
        with pytest.raises(ValueError, match="generalized forces"):
            alloc.allocate(tau, 0.0)
