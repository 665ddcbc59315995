"""Voxel occupancy of a point set and its volume, closed once and with the digitization
bias removed."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


_PAD = 2  # empty voxels around the samples, so closing and faces never touch the border


class VoxelGrid(NamedTuple):
    """Sample counts on a regular grid; voxel (i, j, k) spans origin + [i, i+1)·voxel_m …"""

    counts: NDArray[np.int64]
    """Samples per voxel (nx, ny, nz)."""
    origin_m: Array
    """World position of the grid's lowest corner (3,) [m]."""
    voxel_m: float
    """Edge length of a voxel [m]."""


def _points(points: Array) -> Array:
    P = np.asarray(points, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3 or P.shape[0] == 0:
        raise ValueError(f"points must have shape (N, 3) with N >= 1, got {P.shape}")
    if not np.isfinite(P).all():
        raise ValueError("points must be finite")
    return P


def voxel_grid(points: Array, voxel_m: float) -> VoxelGrid:
    """Count the samples (N, 3) [m] per voxel of edge `voxel_m` [m]."""
    P = _points(points)
    if not voxel_m > 0:
        raise ValueError(f"voxel_m must be > 0, got {voxel_m}")
    origin = P.min(axis=0) - _PAD * voxel_m
    idx = np.floor((P - origin) / voxel_m).astype(np.int64)
    shape = tuple(int(s) for s in idx.max(axis=0) + _PAD + 1)
    if math.prod(shape) > 200_000_000:
        raise ValueError(f"voxel_m = {voxel_m} m gives a grid of {shape} voxels: too fine")
    flat = np.ravel_multi_index(tuple(idx.T), shape)
    counts = np.bincount(flat, minlength=math.prod(shape)).reshape(shape)
    return VoxelGrid(counts, origin, float(voxel_m))


def _shift_combine(occ: NDArray[np.bool_], grow: bool) -> NDArray[np.bool_]:
    """Dilation (grow) or erosion by the 3×3×3 cube, separably; outside the grid is empty."""
    out = occ.copy()
    for axis in range(3):
        src = out.copy()
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis], hi[axis] = slice(None, -1), slice(1, None)
        if grow:
            out[tuple(hi)] |= src[tuple(lo)]
            out[tuple(lo)] |= src[tuple(hi)]
        else:
            out[tuple(hi)] &= src[tuple(lo)]
            out[tuple(lo)] &= src[tuple(hi)]
            first, last = [slice(None)] * 3, [slice(None)] * 3
            first[axis], last[axis] = 0, -1
            out[tuple(first)] = False
            out[tuple(last)] = False
    return out


def closed_occupancy(grid: VoxelGrid) -> NDArray[np.bool_]:
    """Occupied voxels (count ≥ 1) closed once by the 3×3×3 cube: gaps between samples of
    one voxel fill, hollows and concavities wider than that stay."""
    return _shift_combine(_shift_combine(grid.counts > 0, grow=True), grow=False)


def _interior(solid: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Solid voxels whose six face neighbours are solid too."""
    out = solid.copy()
    for axis in range(3):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis], hi[axis] = slice(None, -1), slice(1, None)
        out[tuple(hi)] &= solid[tuple(lo)]
        out[tuple(lo)] &= solid[tuple(hi)]
    return out


def _box_sum(a: Array, r: int) -> Array:
    """Sum of `a` over the (2r+1)³ neighbourhood of each voxel (zero outside), same shape."""
    n = 2 * r + 1
    c = np.pad(a, ((r + 1, r), (r + 1, r), (r + 1, r))).cumsum(0).cumsum(1).cumsum(2)
    X, Y, Z = a.shape

    def C(i: int, j: int, k: int) -> Array:
        return c[i : i + X, j : j + Y, k : k + Z]

    return (
        C(n, n, n)
        - C(0, n, n)
        - C(n, 0, n)
        - C(n, n, 0)
        + C(0, 0, n)
        + C(0, n, 0)
        + C(n, 0, 0)
        - C(0, 0, 0)
    )


_DENSITY_RADIUS = 2  # voxels: the 5×5×5 neighbourhood a boundary voxel takes its density from


def voxel_volume(points: Array, voxel_m: float) -> float:
    """Volume [m³] of the set the samples (N, 3) [m] fill, on voxels of edge `voxel_m` [m].

    Occupied voxels, closed once (`closed_occupancy`). Voxels inside that set count whole;
    a boundary voxel (a face neighbour outside) is cut by the set's surface, so it counts
    the fraction its sample count makes of the mean count of the interior voxels around it
    (5×5×5; the whole interior's mean where there is none). A plain count of boundary voxels
    would add about half a voxel layer over the whole surface; this partial-volume weight is
    unbiased for uniform samples at any density. Samples are assumed locally uniform.
    """
    grid = voxel_grid(points, voxel_m)
    solid = closed_occupancy(grid)
    interior = _interior(solid)
    boundary = solid & ~interior
    counts = grid.counts.astype(float)
    if not interior.any():
        # Thinner than three voxels everywhere: nothing to take a density from.
        return float(np.count_nonzero(solid)) * voxel_m**3
    inner_counts = np.where(interior, counts, 0.0)
    total = _box_sum(inner_counts, _DENSITY_RADIUS)
    number = _box_sum(interior.astype(float), _DENSITY_RADIUS)
    mean_all = float(inner_counts.sum()) / float(np.count_nonzero(interior))
    ok = (number > 0) & (total > 0)
    local = np.where(ok, total / np.where(ok, number, 1.0), mean_all)
    fraction = counts[boundary] / local[boundary]
    return float(np.count_nonzero(interior) + fraction.sum()) * voxel_m**3


def default_voxel_m(points: Array, samples_per_voxel: float = 4.0) -> float:
    """A voxel edge [m] at which the set's voxels hold `samples_per_voxel` samples on average.

    Two passes: a coarse grid (about 20 samples per voxel of the bounding box) estimates the
    set's volume, which sets the edge.
    """
    P = _points(points)
    extent = np.maximum(P.max(axis=0) - P.min(axis=0), 1e-9)
    coarse = float((np.prod(extent) * 20.0 / P.shape[0]) ** (1.0 / 3.0))
    coarse = max(coarse, float(extent.max()) / 400.0)
    volume = float(np.count_nonzero(closed_occupancy(voxel_grid(P, coarse)))) * coarse**3
    return float((volume * samples_per_voxel / P.shape[0]) ** (1.0 / 3.0))
