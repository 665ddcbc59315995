"""The workspace hull as a surface: the exposed faces of the closed voxel occupancy, made
manifold and Taubin-smoothed (not a convex hull), so it is watertight and hollows stay hollow."""

from __future__ import annotations

import math

import numpy as np
import trimesh
from numpy.typing import NDArray

from control.workspace.voxels import closed_occupancy, voxel_grid

Array = NDArray[np.float64]


def _make_manifold(solid: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Fill voxels until no two solid (or two empty) voxels meet at an edge or a corner only.

    Those configurations give edges with four faces or pinched vertices; without them the
    exposed faces form a 2-manifold (a "well-composed" set). Filling only adds voxels.
    """
    occ = solid.copy()
    for _ in range(100):
        changed = False
        # Edge contacts: a 2×2 window in any axis plane holding a diagonal pair only.
        for a, b in ((0, 1), (1, 2), (0, 2)):
            for _ in range(2):

                def w(da: int, db: int, a: int = a, b: int = b) -> tuple[slice, ...]:
                    s = [slice(None)] * 3
                    s[a] = slice(da, occ.shape[a] - 1 + da)
                    s[b] = slice(db, occ.shape[b] - 1 + db)
                    return tuple(s)

                v00, v11, v10, v01 = occ[w(0, 0)], occ[w(1, 1)], occ[w(1, 0)], occ[w(0, 1)]
                bad = (v00 & v11 & ~v10 & ~v01) | (v10 & v01 & ~v00 & ~v11)
                if bad.any():
                    changed = True
                    for da, db in ((0, 0), (1, 1), (1, 0), (0, 1)):
                        occ[w(da, db)] |= bad
        # Corner contacts: a 2×2×2 block with two opposite corners solid (or empty) alone.
        corners = [(i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)]

        def c(i: int, j: int, k: int) -> tuple[slice, ...]:
            return tuple(slice(d, n - 1 + d) for d, n in zip((i, j, k), occ.shape, strict=True))

        cells = {ijk: occ[c(*ijk)] for ijk in corners}
        count = sum(v.astype(np.int8) for v in cells.values())
        bad = np.zeros_like(count, dtype=bool)
        for i, j, k in corners[:4]:
            one, other = cells[(i, j, k)], cells[(1 - i, 1 - j, 1 - k)]
            bad |= (count == 2) & one & other
            bad |= (count == 6) & ~one & ~other
        if bad.any():
            changed = True
            for ijk in corners:
                occ[c(*ijk)] |= bad
        if not changed:
            return occ
    raise RuntimeError("could not make the voxel surface manifold")


def _exposed_faces(solid: NDArray[np.bool_]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Corner indices (V, 3) and outward triangles (F, 3) of the solid voxels' exposed faces."""
    quads = []
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        step = np.diff(solid.astype(np.int8), axis=a)  # +1: solid above, −1: solid below
        for sign in (-1, 1):
            idx = np.argwhere(step == sign)  # (M, 3): the voxel below the face along a
            base = idx.copy()
            base[:, a] += 1  # corner coordinate of the face plane
            db = np.zeros(3, dtype=np.int64)
            dc = np.zeros(3, dtype=np.int64)
            db[b], dc[c] = 1, 1
            ring = [base, base + db, base + db + dc, base + dc]  # normal +a (b × c = a)
            if sign == 1:  # solid above: the outward normal is −a
                ring = ring[::-1]
            quads.append(np.stack(ring, axis=1))
    corners = np.concatenate(quads).reshape(-1, 3)
    shape = tuple(s + 1 for s in solid.shape)
    ids, inverse = np.unique(np.ravel_multi_index(tuple(corners.T), shape), return_inverse=True)
    unique = np.stack(np.unravel_index(ids, shape), axis=1)
    q = inverse.reshape(-1, 4)
    faces = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    return unique, faces


def taubin_smooth(
    vertices: Array,
    faces: NDArray[np.int64],
    iterations: int = 10,
    lam: float = 0.5,
    mu: float = -0.53,
) -> Array:
    """Taubin λ|μ smoothing (uniform umbrella weights) of a mesh's vertices (V, 3).

    Moves vertices only, so the mesh's connectivity (and watertightness) is unchanged; the
    μ step undoes the shrinking of plain Laplacian smoothing. (trimesh.smoothing would need
    SciPy.)
    """
    n = vertices.shape[0]
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    keys = np.unique(edges.min(axis=1) * n + edges.max(axis=1))
    # Each undirected edge both ways: vertex `src` gathers its neighbour `dst`.
    src = np.concatenate([keys // n, keys % n])
    dst = np.concatenate([keys % n, keys // n])
    degree = np.maximum(np.bincount(src, minlength=n), 1).astype(float)
    X = np.array(vertices, dtype=float)
    for _ in range(iterations):
        for factor in (lam, mu):
            mean = np.stack(
                [np.bincount(src, weights=X[dst, k], minlength=n) for k in range(3)], axis=1
            )
            X = X + factor * (mean / degree[:, None] - X)
    return X


def surface_mesh(points: Array, voxel_m: float, smooth_iterations: int = 10) -> trimesh.Trimesh:
    """A watertight surface [m] around the set the samples (N, 3) [m] fill (not their hull).

    The closed occupancy of `voxel_m` voxels (as `voxel_volume`), made manifold, its exposed
    voxel faces as triangles with outward normals, then Taubin-smoothed.
    """
    grid = voxel_grid(points, voxel_m)
    solid = _make_manifold(closed_occupancy(grid))
    corners, faces = _exposed_faces(solid)
    vertices = grid.origin_m + corners * grid.voxel_m
    if smooth_iterations > 0:
        vertices = taubin_smooth(vertices, faces, smooth_iterations)
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)


def mesh_contains(mesh: trimesh.Trimesh, points: Array) -> NDArray[np.bool_]:
    """Whether each point (N, 3) [m] is inside a closed mesh, by its generalized winding
    number (solid angles, Van Oosterom–Strackee); `trimesh.Trimesh.contains` needs rtree."""
    P = np.atleast_2d(np.asarray(points, dtype=float))
    tri = np.asarray(mesh.triangles, dtype=float)
    winding = np.zeros(P.shape[0])
    chunk = max(1, 2_000_000 // max(1, tri.shape[0]))
    for start in range(0, P.shape[0], chunk):
        rel = tri[None, :, :, :] - P[start : start + chunk, None, None, :]  # (n, F, 3, 3)
        a, b, c = rel[:, :, 0], rel[:, :, 1], rel[:, :, 2]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        det = np.einsum("nfi,nfi->nf", a, np.cross(b, c))
        dot = lambda x, y: np.einsum("nfi,nfi->nf", x, y)  # noqa: E731
        den = la * lb * lc + dot(a, b) * lc + dot(a, c) * lb + dot(b, c) * la
        winding[start : start + chunk] = np.arctan2(det, den).sum(axis=1) / (2.0 * math.pi)
    return winding > 0.5
