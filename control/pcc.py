"""Piecewise-constant-curvature kinematics in bending-vector coordinates.

A segment of length L with bending vector (θx, θy) = θ·(cos φ, sin φ), expressed in its
base frame, extends along body −z and bends twist-free toward body +(cos φ, sin φ). Its end
frame is a rotation by the rotation vector ω = (θy, −θx, 0) and the arc's chord:

    R = exp([ω]×) = I + s(u)[ω]× + f(u)[ω]×²,      p = L·(f(u)·θx, f(u)·θy, −s(u)),

with u = θ², s(u) = sin θ/θ, f(u) = (1 − cos θ)/θ². Both s and f (and g below) are
entire functions of u, so everything here is smooth at θ = 0; near 0 they are evaluated
from their Taylor series instead of the cancelling closed forms.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from control.jit import jit

# Below this u = θ² the closed forms lose digits to cancellation; the series (7 terms)
# are exact to double precision there.
_SERIES_U = 0.1
_N_TERMS = 7


def _coefficients(first_factorial: int, derivative: int) -> tuple[float, ...]:
    """Taylor coefficients of d^k/du^k Σ_n (−u)^n / (2n + first_factorial)!, lowest first."""
    out = []
    for n in range(derivative, derivative + _N_TERMS):
        coeff = (-1.0) ** n / math.factorial(2 * n + first_factorial)
        for k in range(derivative):
            coeff *= n - k
        out.append(coeff)
    return tuple(out)


_S0, _S1, _S2 = (_coefficients(1, d) for d in (0, 1, 2))
_F0, _F1 = (_coefficients(2, d) for d in (0, 1))
_G0, _G1 = (_coefficients(3, d) for d in (0, 1))


def _horner(c: tuple[float, ...], u: float) -> float:
    """c₀ + c₁u + … + c₆u⁶, unrolled (this runs several times per model update)."""
    return c[0] + u * (c[1] + u * (c[2] + u * (c[3] + u * (c[4] + u * (c[5] + u * c[6])))))


# Compiled code calls the compiled twin; Python callers keep the plain function (a compiled
# function called from Python costs more than this arithmetic).
_compiled_horner = jit("f8(UniTuple(f8, 7), f8)")(_horner)


def sinc_terms(u: float) -> tuple[float, float, float, float]:
    """(s, s', s'', k) at u = θ²: s = sin θ/θ, its u-derivatives, and k = cos θ."""
    if u < _SERIES_U:
        return _horner(_S0, u), _horner(_S1, u), _horner(_S2, u), math.cos(math.sqrt(u))
    rho = math.sqrt(u)
    s = math.sin(rho) / rho
    k = math.cos(rho)
    s1 = (k - s) / (2.0 * u)
    s2 = (-0.5 * s - 3.0 * s1) / (2.0 * u)
    return s, s1, s2, k


def versine_terms(u: float) -> tuple[float, float, float, float]:
    """(f, f', g, g') at u = θ²: f = (1 − cos θ)/θ², g = (θ − sin θ)/θ³ and u-derivatives."""
    if u < _SERIES_U:
        return _horner(_F0, u), _horner(_F1, u), _horner(_G0, u), _horner(_G1, u)
    s, s1, _, k = sinc_terms(u)
    f = (1.0 - k) / u
    g = (1.0 - s) / u
    return f, (0.5 * s - f) / u, g, (-s1 - g) / u


@jit("UniTuple(f8, 8)(f8)")
def rotation_terms(u: float) -> tuple[float, float, float, float, float, float, float, float]:
    """(s, s', s'', k, f, f', g, g') at u = θ² in one call (the chain map needs all)."""
    if u < _SERIES_U:
        return (
            _compiled_horner(_S0, u),
            _compiled_horner(_S1, u),
            _compiled_horner(_S2, u),
            math.cos(math.sqrt(u)),
            _compiled_horner(_F0, u),
            _compiled_horner(_F1, u),
            _compiled_horner(_G0, u),
            _compiled_horner(_G1, u),
        )
    rho = math.sqrt(u)
    s = math.sin(rho) / rho
    k = math.cos(rho)
    s1 = (k - s) / (2.0 * u)
    f = (1.0 - k) / u
    g = (1.0 - s) / u
    return s, s1, (-0.5 * s - 3.0 * s1) / (2.0 * u), k, f, (0.5 * s - f) / u, g, (-s1 - g) / u


def pcc_transform(theta_x: float, theta_y: float, length_m: float) -> NDArray[np.float64]:
    """Homogeneous transform T_base_end (4, 4) of one PCC segment."""
    u = theta_x * theta_x + theta_y * theta_y
    s, _, _, k = sinc_terms(u)
    f = versine_terms(u)[0]
    wx, wy = theta_y, -theta_x
    T = np.eye(4)
    # Rodrigues' formula written out for ω = (wx, wy, 0); [ω]×² = ωωᵀ − u·I.
    T[0, 0] = 1.0 - f * wy * wy
    T[0, 1] = f * wx * wy
    T[0, 2] = s * wy
    T[1, 0] = f * wx * wy
    T[1, 1] = 1.0 - f * wx * wx
    T[1, 2] = -s * wx
    T[2, 0] = -s * wy
    T[2, 1] = s * wx
    T[2, 2] = k
    T[0, 3] = length_m * f * theta_x
    T[1, 3] = length_m * f * theta_y
    T[2, 3] = -length_m * s
    return T


def _series_array(u: NDArray[np.float64], first_factorial: int) -> NDArray[np.float64]:
    total = np.zeros_like(u)
    for n in reversed(range(_N_TERMS)):
        total = total * -u + 1.0 / math.factorial(2 * n + first_factorial)
    return total


def pcc_transforms(
    theta_x: NDArray[np.float64], theta_y: NDArray[np.float64], length_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Vectorized PCC end frames: rotations (N, 3, 3) and positions (N, 3)."""
    u = theta_x * theta_x + theta_y * theta_y
    rho = np.sqrt(u)
    small = u < _SERIES_U
    safe_rho = np.where(small, 1.0, rho)
    k = np.cos(rho)
    s = np.where(small, _series_array(u, 1), np.sin(safe_rho) / safe_rho)
    f = np.where(small, _series_array(u, 2), (1.0 - k) / np.where(small, 1.0, u))
    wx, wy = theta_y, -theta_x
    R = np.empty((u.shape[0], 3, 3))
    R[:, 0, 0] = 1.0 - f * wy * wy
    R[:, 0, 1] = f * wx * wy
    R[:, 0, 2] = s * wy
    R[:, 1, 0] = R[:, 0, 1]
    R[:, 1, 1] = 1.0 - f * wx * wx
    R[:, 1, 2] = -s * wx
    R[:, 2, 0] = -s * wy
    R[:, 2, 1] = s * wx
    R[:, 2, 2] = k
    p = np.empty((u.shape[0], 3))
    p[:, 0] = length_m * f * theta_x
    p[:, 1] = length_m * f * theta_y
    p[:, 2] = -length_m * s
    return R, p
