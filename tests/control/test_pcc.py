"""Closed-form PCC kinematics of one segment (control/pcc.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from control import pcc
from control.pcc import pcc_transform, pcc_transforms

L = 0.125
SWITCH_U = pcc._SERIES_U  # where pcc.py switches from the Taylor series to the closed forms

bend = st.floats(min_value=-2.0, max_value=2.0, allow_nan=False)


def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _fd_derivatives(tx: float, ty: float, h: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Central differences of T_base_end (4, 4) with respect to θx and θy."""
    d_x = (pcc_transform(tx + h, ty, L) - pcc_transform(tx - h, ty, L)) / (2 * h)
    d_y = (pcc_transform(tx, ty + h, L) - pcc_transform(tx, ty - h, L)) / (2 * h)
    return d_x, d_y


def test_straight_segment() -> None:
    """At θ = 0 the segment is straight: end at (0, 0, −L) with the base's orientation."""
    T = pcc_transform(0.0, 0.0, L)
    np.testing.assert_array_equal(T[:3, :3], np.eye(3))
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, -L], atol=1e-16)
    np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])
    R, p = pcc_transforms(np.zeros(1), np.zeros(1), L)
    np.testing.assert_array_equal(R[0], np.eye(3))
    np.testing.assert_allclose(p[0], [0.0, 0.0, -L], atol=1e-16)


@pytest.mark.parametrize("theta", [1e-3, 0.05, 0.1, 0.3, 1.0, 1.5, 2.0, 3.0, -0.7, -2.5])
def test_planar_bend_about_x(theta: float) -> None:
    """θx = θ alone: end at L((1−cosθ)/θ, 0, −sinθ/θ), rotated by −θ about body y."""
    T = pcc_transform(theta, 0.0, L)
    c, s = math.cos(theta), math.sin(theta)
    versine = 2.0 * math.sin(theta / 2) ** 2  # 1 − cos θ without cancellation
    np.testing.assert_allclose(
        T[:3, 3], [L * versine / theta, 0.0, -L * s / theta], rtol=1e-13, atol=1e-16
    )
    R_expected = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
    np.testing.assert_allclose(T[:3, :3], R_expected, atol=1e-15)


@pytest.mark.parametrize("theta", [1e-3, 0.1, 1.0, 2.0, -1.3])
def test_planar_bend_about_y(theta: float) -> None:
    """θy = θ alone: end at L(0, (1−cosθ)/θ, −sinθ/θ), rotated by +θ about body x."""
    T = pcc_transform(0.0, theta, L)
    c, s = math.cos(theta), math.sin(theta)
    versine = 2.0 * math.sin(theta / 2) ** 2
    np.testing.assert_allclose(
        T[:3, 3], [0.0, L * versine / theta, -L * s / theta], rtol=1e-13, atol=1e-16
    )
    R_expected = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    np.testing.assert_allclose(T[:3, :3], R_expected, atol=1e-15)


@pytest.mark.parametrize("theta", [1e-9, 1e-3, 0.5, 1.5])
def test_bend_directions(theta: float) -> None:
    """A positive θx moves the end (and its tangent) toward +x, a positive θy toward +y."""
    Tx = pcc_transform(theta, 0.0, L)
    assert Tx[0, 3] > 0 and abs(Tx[1, 3]) < 1e-18
    assert -Tx[0, 2] > 0  # end tangent −z_end has a +x component
    Ty = pcc_transform(0.0, theta, L)
    assert Ty[1, 3] > 0 and abs(Ty[0, 3]) < 1e-18
    assert -Ty[1, 2] > 0


@settings(max_examples=200, deadline=None)
@given(bend, bend)
def test_rotation_is_proper_and_twist_free(tx: float, ty: float) -> None:
    """R is orthonormal with det 1 and its rotation axis lies in the body xy-plane."""
    R = pcc_transform(tx, ty, L)[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    assert abs(np.linalg.det(R) - 1.0) < 1e-14
    # Twist-free: the skew part has no z component (rotation vector (θy, −θx, 0)).
    assert abs(R[1, 0] - R[0, 1]) < 1e-15
    # The rotation angle equals the total bend |θ|.
    angle = math.acos(max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0)))
    assert abs(angle - math.hypot(tx, ty)) < 1e-7


@settings(max_examples=50, deadline=None)
@given(bend, bend)
def test_end_is_integral_of_constant_curvature_tangent(tx: float, ty: float) -> None:
    """The end position is ∫₀ᴸ R(s/L·θ)(0,0,−1) ds: the arc has constant curvature."""
    n = 400  # Simpson's rule, even number of intervals
    t = np.linspace(0.0, 1.0, n + 1)
    R, _ = pcc_transforms(t * tx, t * ty, L)
    tangent = -R[:, :, 2]
    w = np.ones(n + 1)
    w[1:-1:2], w[2:-1:2] = 4.0, 2.0
    p_integral = L * (w @ tangent) / (3.0 * n)
    np.testing.assert_allclose(pcc_transform(tx, ty, L)[:3, 3], p_integral, atol=1e-12)
    # The end frame's −z axis is the tangent at s = L.
    np.testing.assert_allclose(-pcc_transform(tx, ty, L)[:3, 2], tangent[-1], atol=1e-15)


@pytest.mark.parametrize("phi", [0.0, 0.4, math.pi / 2, 2.0, -2.9])
def test_smooth_at_zero(phi: float) -> None:
    """T and its finite-difference derivatives are finite and continuous at θ = 0, 1e-9, 1e-3."""
    d = np.array([math.cos(phi), math.sin(phi)])
    # Limits at θ = 0: p ≈ (L/2)(θx, θy, 0), R ≈ I + [(θy, −θx, 0)]×.
    dT_x0 = np.zeros((4, 4))
    dT_x0[:3, :3] = _skew(np.array([0.0, -1.0, 0.0]))
    dT_x0[0, 3] = L / 2
    dT_y0 = np.zeros((4, 4))
    dT_y0[:3, :3] = _skew(np.array([1.0, 0.0, 0.0]))
    dT_y0[1, 3] = L / 2
    T0 = pcc_transform(0.0, 0.0, L)
    for theta, tol in ((0.0, 1e-9), (1e-9, 1e-9), (1e-3, 2e-3)):
        tx, ty = theta * d
        T = pcc_transform(tx, ty, L)
        assert np.all(np.isfinite(T))
        np.testing.assert_allclose(T, T0, atol=2 * theta + 1e-300)
        d_x, d_y = _fd_derivatives(tx, ty)
        assert np.all(np.isfinite(d_x)) and np.all(np.isfinite(d_y))
        np.testing.assert_allclose(d_x, dT_x0, atol=tol)
        np.testing.assert_allclose(d_y, dT_y0, atol=tol)
        R, p = pcc_transforms(np.array([tx]), np.array([ty]), L)
        assert np.all(np.isfinite(R)) and np.all(np.isfinite(p))
    # Second derivative along the bend direction is continuous too (no kink at 0).
    h = 1e-4
    second = [
        (
            pcc_transform(*((theta + h) * d), L)
            - 2 * pcc_transform(*(theta * d), L)
            + pcc_transform(*((theta - h) * d), L)
        )
        / h**2
        for theta in (0.0, 1e-9, 1e-3)
    ]
    np.testing.assert_allclose(second[1], second[0], atol=1e-6)
    np.testing.assert_allclose(second[2], second[0], atol=1e-2)


@settings(max_examples=100, deadline=None)
@given(
    arrays(np.float64, st.integers(1, 30), elements=bend),
    arrays(np.float64, 30, elements=bend),
)
def test_vectorized_equals_scalar(tx: np.ndarray, ty_all: np.ndarray) -> None:
    """pcc_transforms equals pcc_transform element by element."""
    ty = ty_all[: tx.shape[0]]
    R, p = pcc_transforms(tx, ty, L)
    assert R.shape == (tx.shape[0], 3, 3) and p.shape == (tx.shape[0], 3)
    for i in range(tx.shape[0]):
        T = pcc_transform(float(tx[i]), float(ty[i]), L)
        np.testing.assert_allclose(R[i], T[:3, :3], rtol=0, atol=1e-15)
        np.testing.assert_allclose(p[i], T[:3, 3], rtol=0, atol=1e-16)


def test_vectorized_equals_scalar_near_zero_and_switch() -> None:
    """pcc_transforms equals pcc_transform at θ = 0, 1e-9, 1e-3 and around the series switch."""
    r = math.sqrt(SWITCH_U)
    thetas = [0.0, 1e-9, 1e-3, r * (1 - 1e-12), r, r * (1 + 1e-12), 0.5]
    tx = np.array([t * math.cos(0.3) for t in thetas] + thetas)
    ty = np.array([t * math.sin(0.3) for t in thetas] + [0.0] * len(thetas))
    R, p = pcc_transforms(tx, ty, L)
    for i in range(tx.shape[0]):
        T = pcc_transform(float(tx[i]), float(ty[i]), L)
        np.testing.assert_allclose(R[i], T[:3, :3], rtol=0, atol=1e-15)
        np.testing.assert_allclose(p[i], T[:3, 3], rtol=0, atol=1e-16)


def test_series_switch_is_continuous() -> None:
    """Every series/closed-form term and T itself jump by < 1e-12 across the switch."""
    below, at, above = np.nextafter(SWITCH_U, 0.0), SWITCH_U, np.nextafter(SWITCH_U, 1.0)
    for terms in (pcc.sinc_terms, pcc.versine_terms, pcc.rotation_terms):
        lo, mid, hi = (np.array(terms(float(u))) for u in (below, at, above))
        np.testing.assert_allclose(lo, mid, rtol=0, atol=1e-12)
        np.testing.assert_allclose(mid, hi, rtol=0, atol=1e-12)
    r = math.sqrt(SWITCH_U)
    for phi in (0.0, 1.0, 2.5):
        d = np.array([math.cos(phi), math.sin(phi)])
        T_lo = pcc_transform(*(r * (1 - 1e-13) * d), L)
        T_hi = pcc_transform(*(r * (1 + 1e-13) * d), L)
        np.testing.assert_allclose(T_lo, T_hi, rtol=0, atol=1e-12)
        R, p = pcc_transforms(
            np.array([r * (1 - 1e-13) * d[0], r * (1 + 1e-13) * d[0]]),
            np.array([r * (1 - 1e-13) * d[1], r * (1 + 1e-13) * d[1]]),
            L,
        )
        np.testing.assert_allclose(R[0], R[1], rtol=0, atol=1e-12)
        np.testing.assert_allclose(p[0], p[1], rtol=0, atol=1e-12)


@pytest.mark.parametrize("u", [0.0, 1e-12, 1e-6, 1e-3, 9.99e-3, 1e-2, 1.001e-2, 0.1, 1.0, 4.0])
def test_series_terms_match_closed_forms_and_derivatives(u: float) -> None:
    """s, f, g equal sinθ/θ, (1−cosθ)/θ², (θ−sinθ)/θ³ and s', s'', f', g' their u-derivatives."""
    s, s1, s2, k, f, f1, g, g1 = pcc.rotation_terms(u)
    assert (s, s1, s2, k) == pcc.sinc_terms(u)
    assert (f, f1, g, g1) == pcc.versine_terms(u)
    rho = math.sqrt(u)
    assert abs(k - math.cos(rho)) < 1e-16
    if u >= 5e-3:  # closed forms are accurate enough to compare against here
        assert abs(s - math.sin(rho) / rho) < 1e-15
        assert abs(f - (1 - math.cos(rho)) / u) < 1e-14
        assert abs(g - (rho - math.sin(rho)) / rho**3) < 1e-13
    else:
        assert abs(s - (1 - u / 6)) <= u * u
        assert abs(f - (0.5 - u / 24)) <= u * u
        assert abs(g - (1 / 6 - u / 120)) <= u * u
    if u > 0:
        h = 1e-5
        lo_terms = np.array(pcc.rotation_terms(u - h)) if u > h else None
        hi_terms, hi2_terms = (
            np.array(pcc.rotation_terms(u + h)),
            np.array(pcc.rotation_terms(u + 2 * h)),
        )
        if lo_terms is not None:
            deriv = (hi_terms - lo_terms) / (2 * h)
        else:  # second-order one-sided difference (the terms are defined for u ≥ 0)
            deriv = (-3 * np.array(pcc.rotation_terms(u)) + 4 * hi_terms - hi2_terms) / (2 * h)
        assert abs(s1 - deriv[0]) < 1e-9
        assert abs(s2 - deriv[1]) < 1e-8
        assert abs(f1 - deriv[4]) < 1e-9
        assert abs(g1 - deriv[6]) < 1e-9
    else:  # limits at u = 0
        assert (s, s1, s2) == pytest.approx((1.0, -1 / 6, 2 / 120), abs=1e-16)
        assert (f, f1, g, g1) == pytest.approx((0.5, -1 / 24, 1 / 6, -1 / 120), abs=1e-16)
