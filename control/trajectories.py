"""Reference trajectories for the tip: the paper's helix, inclined circle and vertical line,
and a smooth point-to-point move for tasks. All give position, velocity and acceleration
(feedforward for the controller).

Each path P(u), u ∈ [0, 1], is timed by the minimum-jerk phase u(t) = 10s³ − 15s⁴ + 6s⁵,
s = t/T, so every trajectory starts and ends at rest: v = P′u̇, a = P″u̇² + P′ü.
Default geometry (chosen; the paper gives shapes, not sizes): each spans 4.5–5.5 cm of height
between z = −0.285 m and −0.34 m — below the straight arm's tip at full contraction
(z = −0.29 m), so the prismatic joint is needed — and stays 3.5 cm above the default table
(z = −0.375 m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from control.controller import Reference

Array = NDArray[np.float64]


def min_jerk(t_s: float, duration_s: float) -> tuple[float, float, float]:
    """Phase u, u̇ [1/s], ü [1/s²] of the minimum-jerk profile, held outside [0, T]."""
    if t_s <= 0.0:
        return 0.0, 0.0, 0.0
    if t_s >= duration_s:
        return 1.0, 0.0, 0.0
    s = t_s / duration_s
    u = s**3 * (10.0 - 15.0 * s + 6.0 * s * s)
    du = 30.0 * s * s * (1.0 - s) ** 2 / duration_s
    ddu = 60.0 * s * (1.0 - s) * (1.0 - 2.0 * s) / duration_s**2
    return u, du, ddu


class Trajectory(Protocol):
    """A timed tip reference."""

    name: str
    duration_s: float

    def sample(self, t_s: float) -> Reference: ...


@dataclass(frozen=True)
class _Timed:
    """Base: a path P(u) with derivatives, timed by min-jerk over `duration_s`."""

    name: str
    duration_s: float

    def path(self, u: float) -> tuple[Array, Array, Array]:
        raise NotImplementedError

    def sample(self, t_s: float) -> Reference:
        u, du, ddu = min_jerk(t_s, self.duration_s)
        p, dp, ddp = self.path(u)
        return Reference(p, dp * du, ddp * du * du + dp * ddu)

    def positions(self, n: int = 400) -> Array:
        """Points along the path (n, 3), for drawing and reachability checks."""
        return np.array([self.path(u)[0] for u in np.linspace(0.0, 1.0, n)])


@dataclass(frozen=True)
class Helix(_Timed):
    """Helix about a vertical axis, descending from z_start to z_end."""

    name: str = "helix"
    duration_s: float = 20.0
    center_m: tuple[float, float] = (0.0, 0.0)
    radius_m: float = 0.035
    z_start_m: float = -0.285
    z_end_m: float = -0.335
    turns: float = 2.0

    def path(self, u: float) -> tuple[Array, Array, Array]:
        w = 2.0 * math.pi * self.turns
        r, dz = self.radius_m, self.z_end_m - self.z_start_m
        c, s = math.cos(w * u), math.sin(w * u)
        cx, cy = self.center_m
        p = np.array([cx + r * c, cy + r * s, self.z_start_m + dz * u])
        dp = np.array([-r * w * s, r * w * c, dz])
        ddp = np.array([-r * w * w * c, -r * w * w * s, 0.0])
        return p, dp, ddp


@dataclass(frozen=True)
class InclinedCircle(_Timed):
    """Circle tilted by `inclination_rad` about the world x axis."""

    name: str = "circle"
    duration_s: float = 16.0
    center_m: tuple[float, float, float] = (0.0, 0.0, -0.31)
    radius_m: float = 0.045
    inclination_rad: float = math.radians(30.0)
    loops: float = 2.0

    def path(self, u: float) -> tuple[Array, Array, Array]:
        w = 2.0 * math.pi * self.loops
        r, ci, si = self.radius_m, math.cos(self.inclination_rad), math.sin(self.inclination_rad)
        c, s = math.cos(w * u), math.sin(w * u)
        axis = np.array([0.0, ci, si])
        p = np.asarray(self.center_m) + r * (c * np.array([1.0, 0.0, 0.0]) + s * axis)
        dp = r * w * (-s * np.array([1.0, 0.0, 0.0]) + c * axis)
        ddp = -r * w * w * (c * np.array([1.0, 0.0, 0.0]) + s * axis)
        return p, dp, ddp


@dataclass(frozen=True)
class VerticalLine(_Timed):
    """Down and up a vertical line `cycles` times."""

    name: str = "line"
    duration_s: float = 12.0
    xy_m: tuple[float, float] = (0.02, 0.0)
    z_top_m: float = -0.285
    z_bottom_m: float = -0.34
    cycles: float = 2.0

    def path(self, u: float) -> tuple[Array, Array, Array]:
        w = 2.0 * math.pi * self.cycles
        h = self.z_bottom_m - self.z_top_m
        x, y = self.xy_m
        p = np.array([x, y, self.z_top_m + h * 0.5 * (1.0 - math.cos(w * u))])
        dp = np.array([0.0, 0.0, h * 0.5 * w * math.sin(w * u)])
        ddp = np.array([0.0, 0.0, h * 0.5 * w * w * math.cos(w * u)])
        return p, dp, ddp


@dataclass(frozen=True)
class PointToPoint(_Timed):
    """Straight move between two points; by default at most `speed_m_s` on average."""

    name: str = "move"
    duration_s: float = 1.0
    start_m: tuple[float, float, float] = (0.0, 0.0, -0.29)
    end_m: tuple[float, float, float] = (0.0, 0.0, -0.29)

    @staticmethod
    def between(
        start: Array, end: Array, speed_m_s: float = 0.04, min_s: float = 0.5
    ) -> PointToPoint:
        dist = float(np.linalg.norm(np.asarray(end) - np.asarray(start)))
        return PointToPoint(
            duration_s=max(min_s, dist / speed_m_s),
            start_m=tuple(float(v) for v in start),
            end_m=tuple(float(v) for v in end),
        )

    def path(self, u: float) -> tuple[Array, Array, Array]:
        a, b = np.asarray(self.start_m), np.asarray(self.end_m)
        return a + (b - a) * u, b - a, np.zeros(3)


PAPER_SHAPES = {"helix": Helix, "circle": InclinedCircle, "line": VerticalLine}
"""The paper's three tracking trajectories by name (default geometry)."""

PAPER_MEAN_ERROR_M = {"helix": 0.021, "circle": 0.025, "line": 0.016}
"""Mean tip errors the paper reports on hardware [m]."""
