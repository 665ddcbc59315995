"""Static pressure of the prismatic joint's PAMs, with hysteresis (paper eq. 2).

p_s(q_p) is the PAM pressure that holds the loaded stage still at extension q_p. It is
higher while the PAMs contract (stage moving up, q̇_p < 0) than while they relax, so eq. 2
picks the contraction curve below the contraction threshold velocity, the relaxation curve
above the relaxation threshold, and interpolates in between. The printed middle case,
p_s,m·(1 + q̇/Δq̇_th), does not meet the outer cases at the thresholds; this uses the
clipped linear blend the text describes, which equals p_s,m at the mid velocity and is
continuous.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from control.description import PrismaticDescription
from control.jit import jit

Array = NDArray[np.float64]


@jit("f8(f8[:], f8[:], f8)")
def _interp(xs: Array, ys: Array, x: float) -> float:
    """Piecewise-linear interpolation, held constant outside [xs[0], xs[-1]]."""
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    i = np.searchsorted(xs, x, side="right")
    t = (x - xs[i - 1]) / (xs[i] - xs[i - 1])
    return ys[i - 1] + t * (ys[i] - ys[i - 1])


@jit("f8(f8, f8, f8)")
def _contraction_weight(lo: float, hi: float, v: float) -> float:
    """1 at or below velocity lo, 0 at or above hi, linear between."""
    return min(1.0, max(0.0, (hi - v) / (hi - lo)))


@jit("f8(f8[:], f8[:], f8[:], f8, f8, f8, f8)")
def _static_pressure(
    xs: Array, contraction: Array, relaxation: Array, lo: float, hi: float, x: float, v: float
) -> float:
    """Eq. 2: the curves blended by the contraction weight of velocity v (thresholds lo, hi)."""
    w = _contraction_weight(lo, hi, v)
    return w * _interp(xs, contraction, x) + (1.0 - w) * _interp(xs, relaxation, x)


@dataclass(frozen=True)
class PamModel:
    """PAM static-pressure curves and the force they produce on the stage."""

    prismatic: PrismaticDescription
    nominal_weight_n: float
    """Weight the curves were measured with (stage + arm) [N]."""
    _curves: tuple[Array, Array, Array] = field(init=False, repr=False, compare=False)
    """Positions, contraction and relaxation pressures as arrays (for the compiled code)."""
    _thresholds_m_s: tuple[float, float] = field(init=False, repr=False, compare=False)
    """Contraction and relaxation threshold velocities [m/s]."""
    _weight_pa: float = field(init=False, repr=False, compare=False)
    """`weight_pressure_pa`, computed once: the controller asks for it every step."""

    def __post_init__(self) -> None:
        p = self.prismatic
        curves = (p.pam_curve_position_m, p.pam_contraction_pa, p.pam_relaxation_pa)
        object.__setattr__(self, "_curves", tuple(np.array(c, dtype=float) for c in curves))
        thresholds = (p.pam_contraction_threshold_m_s, p.pam_relaxation_threshold_m_s)
        object.__setattr__(self, "_thresholds_m_s", thresholds)
        object.__setattr__(self, "_weight_pa", self.nominal_weight_n / p.pam_force_per_pa_m2)

    def contraction_pa(self, q_p_m: float) -> float:
        """p_s,c(q_p): static pressure while contracting [Pa]."""
        xs, contraction, _ = self._curves
        return _interp(xs, contraction, q_p_m)

    def relaxation_pa(self, q_p_m: float) -> float:
        """p_s,r(q_p): static pressure while relaxing [Pa]."""
        xs, _, relaxation = self._curves
        return _interp(xs, relaxation, q_p_m)

    def contraction_weight(self, q_p_dot_m_s: float) -> float:
        """Blend weight of the contraction curve in [0, 1] for a stage velocity [m/s]."""
        lo, hi = self._thresholds_m_s
        return _contraction_weight(lo, hi, q_p_dot_m_s)

    def static_pressure_pa(self, q_p_m: float, q_p_dot_m_s: float) -> float:
        """p_s(q_p, q̇_p) of eq. 2 [Pa]."""
        xs, contraction, relaxation = self._curves
        lo, hi = self._thresholds_m_s
        return _static_pressure(xs, contraction, relaxation, lo, hi, q_p_m, q_p_dot_m_s)

    @property
    def weight_pressure_pa(self) -> float:
        """W/α: PAM pressure that carries the nominal weight alone [Pa]."""
        return self._weight_pa

    def zero_force_pressure_pa(self, q_p_m: float, q_p_dot_m_s: float) -> float:
        """p₀ = p_s − W/α: the pressure at which the PAMs exert no net force [Pa].

        With eq. 3 the PAMs pull up with α·(p_M − p₀); at p_M = p_s that is exactly the
        nominal weight, which is what the static curves were measured against.
        """
        return self.static_pressure_pa(q_p_m, q_p_dot_m_s) - self._weight_pa
