"""The paper's volume estimator: a hemispherical shell about a centre on the arm's axis fitted
to the samples, generalized to a polar cap and to the sweep by the prismatic stroke."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from control.workspace.voxels import _points

Array = NDArray[np.float64]


_SHELL_QUANTILE = 0.01
_CENTRE_SAMPLES = 100_000


class ShellFit(NamedTuple):
    """A spherical shell sector about a centre on the arm's axis (z), opening downward."""

    centre_z_m: float
    """Height of the centre on the axis [m]."""
    r_inner_m: float
    r_outer_m: float
    cap_angle_rad: float
    """Polar half-angle from −z the shell spans: π/2 is the paper's hemisphere, π a sphere."""
    volume_m3: float
    """(2π/3)(r_o³ − r_i³)(1 − cos cap) [m³]."""
    hemisphere_volume_m3: float
    """The paper's model: the same radii over a full hemisphere, (2π/3)(r_o³ − r_i³) [m³]."""


def _distance_spread(P: Array, z: float) -> float:
    d = np.sqrt(P[:, 0] ** 2 + P[:, 1] ** 2 + (P[:, 2] - z) ** 2)
    return float(d.var())


def _uniform_range(x: Array, q: float) -> tuple[float, float]:
    """Ends [a, b] of a uniform distribution from its q and 1−q quantiles (outliers cut)."""
    lo, hi = np.quantile(x, [q, 1.0 - q])
    width = (hi - lo) / (1.0 - 2.0 * q)
    return float(lo - q * width), float(hi + q * width)


def fit_shell(points: Array) -> ShellFit:
    """Fit a spherical shell sector to samples (N, 3) [m] (the paper's hemispherical shells).

    Centre: the point on the z axis from which the samples' distances vary least (the
    geometric least-squares sphere, by golden-section search). Radii: for a uniformly
    filled shell d³ is uniform on [r_i³, r_o³], so the radii come from the 1 % and 99 %
    quantiles of d³ with that distribution's end correction (unbiased for a uniform shell,
    insensitive to a few stray samples). Cap: cos of the polar angle from −z is uniform on
    [cos cap, 1] for a uniform sector; its 1 % quantile, corrected alike, gives the cap.
    """
    P_all = _points(points)
    if P_all.shape[0] < 10:
        raise ValueError("fit_shell needs at least 10 samples")
    # The centre from an evenly strided subset (its spread is a mean: 1e5 samples pin it).
    P = P_all[:: max(1, P_all.shape[0] // _CENTRE_SAMPLES)]
    z_lo, z_hi = float(P[:, 2].min()), float(P[:, 2].max())
    reach = float(np.hypot(P[:, 0], P[:, 1]).max()) + (z_hi - z_lo)
    # Coarse scan (the spread need not be unimodal far off), then golden-section refinement.
    zs = np.linspace(z_lo, z_hi + 2.0 * reach, 121)
    spreads = [_distance_spread(P, z) for z in zs]
    k = int(np.argmin(spreads))
    a, b = float(zs[max(k - 1, 0)]), float(zs[min(k + 1, len(zs) - 1)])
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - ratio * (b - a), a + ratio * (b - a)
    fc, fd = _distance_spread(P, c), _distance_spread(P, d)
    for _ in range(60):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - ratio * (b - a)
            fc = _distance_spread(P, c)
        else:
            a, c, fc = c, d, fd
            d = a + ratio * (b - a)
            fd = _distance_spread(P, d)
    z = 0.5 * (a + b)
    rel = P_all - np.array([0.0, 0.0, z])
    dist = np.linalg.norm(rel, axis=1)
    cube_lo, cube_hi = _uniform_range(dist**3, _SHELL_QUANTILE)
    cube_lo = max(cube_lo, 0.0)
    cos_polar = -rel[:, 2] / np.maximum(dist, 1e-300)
    cos_cap = _uniform_range(cos_polar, _SHELL_QUANTILE)[0]
    cos_cap = min(max(cos_cap, -1.0), 1.0)
    hemisphere = 2.0 * math.pi / 3.0 * (cube_hi - cube_lo)
    return ShellFit(
        centre_z_m=z,
        r_inner_m=cube_lo ** (1.0 / 3.0),
        r_outer_m=cube_hi ** (1.0 / 3.0),
        cap_angle_rad=math.acos(cos_cap),
        volume_m3=hemisphere * (1.0 - cos_cap),
        hemisphere_volume_m3=hemisphere,
    )


def swept_shell_volume(shell: ShellFit, sweep_m: float) -> float:
    """Volume [m³] of `shell` swept down the axis by `sweep_m` [m] (the prismatic stroke).

    Every vertical line meets a shell sector of cap ≤ 90° in one interval, which the sweep
    lengthens by `sweep_m`: V = V_shell + sweep·π(r_o sin cap)². (A wider cap is counted
    with its equator's footprint, an approximation.)
    """
    if sweep_m < 0:
        raise ValueError(f"sweep_m must be >= 0, got {sweep_m}")
    footprint = math.pi * (shell.r_outer_m * math.sin(min(shell.cap_angle_rad, math.pi / 2))) ** 2
    return shell.volume_m3 + sweep_m * footprint


def shell_fit_volume(points: Array, sweep_m: float = 0.0) -> float:
    """Workspace volume [m³] by the paper's method: a shell fitted to samples (N, 3) [m].

    `sweep_m` > 0: the samples are the workspace without the prismatic joint (or with each
    sample lifted back by its extension) and the volume is that shell swept by `sweep_m`.
    """
    return swept_shell_volume(fit_shell(points), sweep_m)
