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

import bisect
from dataclasses import dataclass

from control.description import PrismaticDescription


def _interp(xs: tuple[float, ...], ys: tuple[float, ...], x: float) -> float:
    """Piecewise-linear interpolation, held constant outside [xs[0], xs[-1]]."""
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    i = bisect.bisect_right(xs, x)
    t = (x - xs[i - 1]) / (xs[i] - xs[i - 1])
    return ys[i - 1] + t * (ys[i] - ys[i - 1])


@dataclass(frozen=True)
class PamModel:
    """PAM static-pressure curves and the force they produce on the stage."""

    prismatic: PrismaticDescription
    nominal_weight_n: float
    """Weight the curves were measured with (stage + arm) [N]."""

    def contraction_pa(self, q_p_m: float) -> float:
        """p_s,c(q_p): static pressure while contracting [Pa]."""
        p = self.prismatic
        return _interp(p.pam_curve_position_m, p.pam_contraction_pa, q_p_m)

    def relaxation_pa(self, q_p_m: float) -> float:
        """p_s,r(q_p): static pressure while relaxing [Pa]."""
        p = self.prismatic
        return _interp(p.pam_curve_position_m, p.pam_relaxation_pa, q_p_m)

    def contraction_weight(self, q_p_dot_m_s: float) -> float:
        """Blend weight of the contraction curve in [0, 1] for a stage velocity [m/s]."""
        p = self.prismatic
        lo, hi = p.pam_contraction_threshold_m_s, p.pam_relaxation_threshold_m_s
        return min(1.0, max(0.0, (hi - q_p_dot_m_s) / (hi - lo)))

    def static_pressure_pa(self, q_p_m: float, q_p_dot_m_s: float) -> float:
        """p_s(q_p, q̇_p) of eq. 2 [Pa]."""
        w = self.contraction_weight(q_p_dot_m_s)
        return w * self.contraction_pa(q_p_m) + (1.0 - w) * self.relaxation_pa(q_p_m)

    @property
    def weight_pressure_pa(self) -> float:
        """W/α: PAM pressure that carries the nominal weight alone [Pa]."""
        return self.nominal_weight_n / self.prismatic.pam_force_per_pa_m2

    def zero_force_pressure_pa(self, q_p_m: float, q_p_dot_m_s: float) -> float:
        """p₀ = p_s − W/α: the pressure at which the PAMs exert no net force [Pa].

        With eq. 3 the PAMs pull up with α·(p_M − p₀); at p_M = p_s that is exactly the
        nominal weight, which is what the static curves were measured against.
        """
        return self.static_pressure_pa(q_p_m, q_p_dot_m_s) - self.weight_pressure_pa
