"""Workspace of the arm: Monte Carlo samples of feasible tip positions, volumes, a hull mesh.

Sampling (the set). A configuration belongs to the workspace when the arm can *hold* it:
the static pressures of K q + g(q) + e = A p (paper eq. 4 at rest, allocated as
`control.allocation.Allocator` does) fit within every channel's limits. That is the set of
static equilibria reachable with admissible pressures. On this arm gravity dominates the
segments' stiffness (the base segment carries ~0.3 kg on a 0.126 N·m/rad bend stiffness), so
the bends that can be held are far smaller than the no-gravity equilibria K⁻¹A p, and they
depend on the whole arm's shape. Each segment's bending vector is therefore drawn uniformly
over a disc (uniform in bending-vector space, so the set's boundary is sampled as densely as
its middle; uniform chamber pressures would thin out toward the extreme bends) and the
sample is kept when the gravity check passes (rejection sampling). The disc radii come from
a pilot run over the whole `bend_limit_rad` disc and are re-checked on the final samples
(none may come near a disc's rim unless the rim is the bend limit itself); the extension
q_p is uniform over [0, stroke] (or 0 without the prismatic joint). The check is vectorized:
g(q) = ∂V/∂q by central differences of the potential energy of the augmented rigid
chain's lumped masses (section masses at the section chord's midpoint, connector masses at
the connector's middle, as `control.urdf` places them), which a test holds against
Pinocchio's g. Assumption: holding the static equilibrium is what counts; its stability,
friction and the PAM's hysteresis band are ignored (the PAM feedforward p_s(q_p) is always
within its limit by the description's checks, so q_p never restricts the set).

Volumes. `voxel_volume` (the primary figure): occupancy of a voxel grid, closed once with
a 3×3×3 element so sampling gaps inside do not count as holes, with the digitization bias
removed (see its docstring). `shell_fit_volume`: the paper's method, a hemispherical shell
about a centre on the arm's axis fitted to the samples, generalized to a polar cap
(the paper's hemisphere is the cap of 90°) and to the sweep by the prismatic stroke.

Mesh. `surface_mesh`: the exposed faces of the closed occupancy (not a convex hull),
made manifold, then Taubin-smoothed, so it is watertight and hollows stay hollow.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np
import trimesh
from numpy.typing import NDArray

from control.description import SegmentDescription
from control.model import Robot

Array = NDArray[np.float64]

DEFAULT_BEND_LIMIT_RAD = 1.6
"""Largest total bend θ = |(θx, θy)| of a segment considered [rad] (as `control.reach`)."""

_FD_STEP_RAD = 1e-5
# Relative margin on the pressure limits: the vectorized check agrees with the model's g to
# ~1e-10, so a sample kept here is within limits for `control.reach.static_pressures` too.
_LIMIT_MARGIN = 1e-7


# --- statics, vectorized -------------------------------------------------------------------
# Rotations and vectors are tuples of (N,) component arrays (structure of arrays): numpy's
# batched 3×3 products are several times slower than the same products written out, and
# only the world z row of each frame is ever needed.

Vec = tuple[Array | float, Array | float, Array | float]
Rot = tuple[Array, ...]
"""Row-major components (r00, r01, r02, r10, …, r22), each (N,)."""


_SMALL_U = 1e-2  # below this θ², the PCC scalars come from their series (no cancellation)


def _sin_ratios(u: Array) -> tuple[Array, Array, Array]:
    """s = sin ρ/ρ, f = (1 − cos ρ)/ρ² and k = cos ρ for u = ρ² (N,), series below 1e-2."""
    small = u < _SMALL_U
    safe = np.where(small, 1.0, u)
    rho = np.sqrt(safe)
    s = np.sin(rho) / rho
    f = (1.0 - np.cos(rho)) / safe
    if small.any():
        x = u[small]
        s[small] = 1.0 + x * (-1.0 / 6.0 + x * (1.0 / 120.0 - x / 5040.0))
        f[small] = 0.5 + x * (-1.0 / 24.0 + x * (1.0 / 720.0 - x / 40320.0))
    return s, f, 1.0 - f * u


def _pcc(theta_x: Array, theta_y: Array, length_m: float) -> tuple[Rot, Vec]:
    """PCC end rotation and position in the segment's base frame (`control.pcc`'s closed
    form), as components; series near θ = 0 (`_sin_ratios`)."""
    u = theta_x * theta_x + theta_y * theta_y
    s, f, k = _sin_ratios(u)
    fxy = -f * theta_x * theta_y
    sx, sy = s * theta_x, s * theta_y
    R = (
        1.0 - f * theta_x * theta_x,
        fxy,
        -sx,
        fxy,
        1.0 - f * theta_y * theta_y,
        -sy,
        sx,
        sy,
        k,
    )
    return R, (length_m * f * theta_x, length_m * f * theta_y, -length_m * s)


def _dot(a: Vec, b: Vec) -> Array:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]  # type: ignore[return-value]


def _row_times(r: Vec, R: Rot) -> Vec:
    """Row vector r times R: r·R."""
    return (
        r[0] * R[0] + r[1] * R[3] + r[2] * R[6],
        r[0] * R[1] + r[1] * R[4] + r[2] * R[7],
        r[0] * R[2] + r[1] * R[5] + r[2] * R[8],
    )


def _times(R: Rot, v: Vec) -> Vec:
    """R·v."""
    return (
        R[0] * v[0] + R[1] * v[1] + R[2] * v[2],
        R[3] * v[0] + R[4] * v[1] + R[5] * v[2],
        R[6] * v[0] + R[7] * v[1] + R[8] * v[2],
    )


def _compose(A: Rot, B: Rot) -> Rot:
    """A·B."""
    return tuple(
        A[3 * i] * B[j] + A[3 * i + 1] * B[3 + j] + A[3 * i + 2] * B[6 + j]
        for i in range(3)
        for j in range(3)
    )


def _segment_end(seg: SegmentDescription, theta_x: Array, theta_y: Array) -> tuple[Rot, Vec, Vec]:
    """One segment in its base frame: end rotation E, end position p and the mass moment
    W = Σ m_section·(section chord midpoint) of its own sections (as `control.urdf`)."""
    k = seg.sections
    m = seg.mass_kg / k
    R_s, p_s = _pcc(theta_x / k, theta_y / k, seg.length_m / k)
    E, p = R_s, p_s
    W: Vec = (0.5 * m * p_s[0], 0.5 * m * p_s[1], 0.5 * m * p_s[2])
    for _ in range(1, k):
        step = _times(E, p_s)
        W = tuple(w + m * (a + 0.5 * b) for w, a, b in zip(W, p, step, strict=True))  # type: ignore[assignment]
        p = tuple(a + b for a, b in zip(p, step, strict=True))  # type: ignore[assignment]
        E = _compose(E, R_s)
    return E, p, W


def _segment_height_moment(
    seg: SegmentDescription, theta_x: Array, theta_y: Array, r: Vec, M: float, Y: Vec
) -> Array:
    """r·(W + M·p + E·Y) (N,) [kg·m]: Σ m·height, relative to the segment's base, of its own
    sections and of the mass M beyond its end (mass moment Y in the end frame), with r the
    world z axis in the base frame. Only its derivative in (θx, θy) is used."""
    k = seg.sections
    m = seg.mass_kg / k
    R_s, p_s = _pcc(theta_x / k, theta_y / k, seg.length_m / k)
    row, z = r, 0.0
    acc: Array | float = 0.0
    for _ in range(k):
        dz = _dot(row, p_s)
        acc = acc + m * (z + 0.5 * dz)
        z = z + dz
        row = _row_times(row, R_s)
    return acc + M * z + _dot(row, Y)  # type: ignore[return-value]


class _Statics(NamedTuple):
    """What each segment's gravity load needs, for a batch of configurations."""

    r: list[Vec]
    """World z axis in each segment's base frame (the third row of R_world_base)."""
    M_after: list[float]
    """Mass beyond each segment's end: its connector and every later body [kg]."""
    Y_after: list[Vec]
    """Mass moment of those bodies in the segment's end frame [kg·m]."""
    moment_z: Array
    """Σ m·z over all lumped masses (N,) [kg·m] (z from the mount)."""


def _statics(robot: Robot, Q: Array) -> _Statics:
    desc = robot.description
    segs = desc.segments
    ends = [_segment_end(seg, Q[:, 1 + 2 * i], Q[:, 2 + 2 * i]) for i, seg in enumerate(segs)]
    r: list[Vec] = [(0.0, 0.0, 1.0)]
    for E, _, _ in ends[:-1]:
        r.append(_row_times(r[-1], E))
    # Backward: connector i at (0, 0, −l_c/2) of end frame i; segment i+1's base frame at
    # (0, 0, −l_c), aligned with it (connectors are straight).
    n = len(segs)
    M_after: list[float] = [0.0] * n
    Y_after: list[Vec] = [(0.0, 0.0, 0.0)] * n
    mass_beyond, moment_beyond = 0.0, (0.0, 0.0, 0.0)  # beyond segment i+1's base, its frame
    for i in reversed(range(n)):
        seg = segs[i]
        M_after[i] = seg.connector_mass_kg + mass_beyond
        Y_after[i] = (
            moment_beyond[0],
            moment_beyond[1],
            moment_beyond[2]
            - 0.5 * seg.connector_mass_kg * seg.connector_length_m
            - mass_beyond * seg.connector_length_m,
        )
        E, p, W = ends[i]
        EY = _times(E, Y_after[i])
        moment_beyond = tuple(w + M_after[i] * a + b for w, a, b in zip(W, p, EY, strict=True))  # type: ignore[assignment]
        mass_beyond = seg.mass_kg + M_after[i]
    moment_z = np.broadcast_to(moment_beyond[2], (Q.shape[0],)) - desc.moving_mass_kg * Q[:, 0]
    return _Statics(r, M_after, Y_after, np.asarray(moment_z, dtype=float))


def potential_energies(robot: Robot, Q: Array) -> Array:
    """Gravitational potential energy V(q) [J] of configurations Q (N, nq), shape (N,).

    Zero at the mount's height; the lumped masses sit where the generated URDF puts them.
    """
    Q = np.asarray(Q, dtype=float)
    return robot.description.gravity_m_s2 * _statics(robot, Q).moment_z


def _take(v: Vec, rows: NDArray[np.int64]) -> Vec:
    return tuple(x[rows] if isinstance(x, np.ndarray) else x for x in v)  # type: ignore[return-value]


def _pcc_scalars(u: Array) -> tuple[Array, Array, Array, Array]:
    """s, f (`_sin_ratios`) and their derivatives ds/du, df/du for u = ρ² (N,)."""
    s, f, k = _sin_ratios(u)
    small = u < _SMALL_U
    safe = np.where(small, 1.0, u)
    ds = (k - s) / (2.0 * safe)
    df = (0.5 * s - f) / safe
    if small.any():
        x = u[small]
        ds[small] = -1.0 / 6.0 + x * (1.0 / 60.0 - x / 1680.0)
        df[small] = -1.0 / 24.0 + x * (1.0 / 360.0 - x / 13440.0)
    return s, f, ds, df


def _one_section_gravity(
    seg: SegmentDescription, tx: Array, ty: Array, r: Vec, M: float, Y: Vec, g0: float
) -> tuple[Array, Array]:
    """(g_θx, g_θy) of a one-section segment in closed form: with c = r, A = c·(θx, θy, 0),
    B = Y·(θx, θy, 0), a = m/2 + M and l the length, `_segment_height_moment` is
    c·Y + f·(a l A − A B − c_z Y_z u) + s·(−a l c_z − A Y_z + c_z B); this is its gradient."""
    c0, c1, c2 = r
    Y0, Y1, Y2 = Y
    u = tx * tx + ty * ty
    s, f, ds, df = _pcc_scalars(u)
    al = (0.5 * seg.mass_kg + M) * seg.length_m
    A = c0 * tx + c1 * ty
    B = tx * Y0 + ty * Y1
    radial = 2.0 * (df * (al * A - A * B - c2 * Y2 * u) + ds * (-al * c2 - A * Y2 + c2 * B))
    gx = (
        radial * tx + f * (al * c0 - c0 * B - A * Y0 - 2.0 * c2 * Y2 * tx) + s * (c2 * Y0 - c0 * Y2)
    )
    gy = (
        radial * ty + f * (al * c1 - c1 * B - A * Y1 - 2.0 * c2 * Y2 * ty) + s * (c2 * Y1 - c1 * Y2)
    )
    return g0 * gx, g0 * gy


def _segment_gravity(
    robot: Robot, st: _Statics, Q: Array, i: int, rows: NDArray[np.int64]
) -> Array:
    """(g_θx, g_θy) of segment i for the configurations Q[rows], shape (len(rows), 2).

    Segment i's bend moves its own sections and, rigidly, everything after its end, so
    ∂V/∂θ = g₀·∂/∂θ [r·(W + M·p + E·Y)] (`_segment_height_moment`): in closed form for one
    section, else by central differences of 1e-5 rad (error ~1e-10 N·m).
    """
    seg = robot.description.segments[i]
    g0 = robot.description.gravity_m_s2
    r, M, Y = _take(st.r[i], rows), st.M_after[i], _take(st.Y_after[i], rows)
    tx, ty = Q[rows, 1 + 2 * i], Q[rows, 2 + 2 * i]
    out = np.empty((rows.shape[0], 2))
    if seg.sections == 1:
        out[:, 0], out[:, 1] = _one_section_gravity(seg, tx, ty, r, M, Y, g0)
        return out
    h = _FD_STEP_RAD
    scale = g0 / (2.0 * h)
    out[:, 0] = scale * (
        _segment_height_moment(seg, tx + h, ty, r, M, Y)
        - _segment_height_moment(seg, tx - h, ty, r, M, Y)
    )
    out[:, 1] = scale * (
        _segment_height_moment(seg, tx, ty + h, r, M, Y)
        - _segment_height_moment(seg, tx, ty - h, r, M, Y)
    )
    return out


def gravity_forces(robot: Robot, Q: Array) -> Array:
    """g(q) = ∂V/∂q (N, nq) for configurations Q (N, nq), vectorized.

    Bending rows as `_segment_gravity`; the prismatic row is −g₀·(moving mass).
    """
    Q = np.asarray(Q, dtype=float)
    desc = robot.description
    st = _statics(robot, Q)
    G = np.empty_like(Q)
    G[:, 0] = -desc.gravity_m_s2 * desc.moving_mass_kg
    rows = np.arange(Q.shape[0])
    for i in range(desc.n_segments):
        G[:, 1 + 2 * i : 3 + 2 * i] = _segment_gravity(robot, st, Q, i, rows)
    return G


def _segment_allocation(robot: Robot) -> list[tuple[Array, Array, Array]]:
    """Per segment: A_seg⁺ (3, 2), the positive nullspace direction n (3,) summing to 1, and
    the chamber limits (3,) — the same closed form as `Allocator`."""
    out = []
    limits = robot.pressure_limits_pa
    for i in range(robot.description.n_segments):
        block = robot.A[1 + 2 * i : 3 + 2 * i, 3 * i : 3 * i + 3]
        null = np.linalg.svd(block)[2][-1]
        out.append((np.linalg.pinv(block), null / null.sum(), limits[3 * i : 3 * i + 3]))
    return out


def _chamber_load(alloc: tuple[Array, Array, Array], tau_seg: Array) -> Array:
    """Largest chamber pressure / limit (N,) for segment demands τ_seg (N, 2)."""
    pinv, null, limits = alloc
    tx, ty = tau_seg[:, 0], tau_seg[:, 1]
    raw = [pinv[j, 0] * tx + pinv[j, 1] * ty for j in range(3)]  # minimum-norm, some < 0
    lift = np.maximum(np.maximum(-raw[0] / null[0], -raw[1] / null[1]), -raw[2] / null[2])
    loads = [(raw[j] + lift * null[j]) / limits[j] for j in range(3)]  # lowest chamber at 0
    return np.maximum(np.maximum(loads[0], loads[1]), loads[2])


def _prismatic_load(robot: Robot, q_p: Array) -> Array:
    """PAM (or piston) pressure / limit (N,) holding the stage at extensions q_p (N,).

    p₀(q_p) at rest as `PamModel.zero_force_pressure_pa(q_p, 0)`, vectorized (np.interp holds
    the end values outside the curve's range, as the model's interpolation does).
    """
    desc = robot.description
    pr = desc.prismatic
    pam = robot.pam
    tau_p = -desc.gravity_m_s2 * desc.moving_mass_kg  # K = 0 on this row: τ_p = g_p
    w = pam.contraction_weight(0.0)
    xs = np.asarray(pr.pam_curve_position_m, dtype=float)
    p_s = w * np.interp(q_p, xs, pr.pam_contraction_pa) + (1.0 - w) * np.interp(
        q_p, xs, pr.pam_relaxation_pa
    )
    p0 = p_s - pam.weight_pressure_pa
    a_piston, a_pam = float(robot.A[0, -2]), float(robot.A[0, -1])
    lim_piston, lim_pam = robot.pressure_limits_pa[-2:]
    p_pam = p0 + tau_p / a_pam
    p_piston = (tau_p + a_pam * p0) / a_piston
    return np.where(p_pam >= 0.0, p_pam / lim_pam, p_piston / lim_piston)


def pressure_load(robot: Robot, Q: Array) -> Array:
    """Largest channel pressure / limit (N,) needed to hold each configuration of Q (N, nq).

    Static allocation as `Allocator.allocate(K q + g(q), p₀(q_p))` (least non-negative
    chamber pressures per segment; PAM or piston for the prismatic row); ≤ 1 is feasible.
    """
    Q = np.asarray(Q, dtype=float)
    tau = Q @ robot.K.T + gravity_forces(robot, Q)
    load = _prismatic_load(robot, Q[:, 0])
    for i, alloc in enumerate(_segment_allocation(robot)):
        load = np.maximum(load, _chamber_load(alloc, tau[:, 1 + 2 * i : 3 + 2 * i]))
    return load


def feasible(robot: Robot, Q: Array) -> NDArray[np.bool_]:
    """Whether each configuration of Q (N, nq) can be held within the pressure limits (N,).

    Same test as `pressure_load(robot, Q) <= 1` with a 1e-7 relative margin, evaluated
    segment by segment so that most infeasible samples cost one segment's gravity only.
    """
    Q = np.asarray(Q, dtype=float)
    threshold = 1.0 - _LIMIT_MARGIN
    alive = np.flatnonzero(_prismatic_load(robot, Q[:, 0]) <= threshold)
    st = _statics(robot, Q)
    allocs = _segment_allocation(robot)
    # Tip segment first: on the default arm it rejects the most samples.
    for i in reversed(range(len(allocs))):
        alloc = allocs[i]
        k = robot.K[1 + 2 * i, 1 + 2 * i]
        tau = k * Q[alive, 1 + 2 * i : 3 + 2 * i] + _segment_gravity(robot, st, Q, i, alive)
        alive = alive[_chamber_load(alloc, tau) <= threshold]
    out = np.zeros(Q.shape[0], dtype=bool)
    out[alive] = True
    return out


# --- sampling ------------------------------------------------------------------------------


def _propose(
    robot: Robot, n: int, radii: Array, prismatic: bool, rng: np.random.Generator, area: bool
) -> Array:
    """n configurations: bends in discs of `radii` (uniform in area, or in radius), q_p."""
    n_seg = robot.description.n_segments
    Q = np.zeros((n, robot.nq))
    if prismatic:
        Q[:, 0] = rng.uniform(0.0, robot.description.prismatic.stroke_m, n)
    u = rng.uniform(0.0, 1.0, (n, n_seg))
    theta = radii * (np.sqrt(u) if area else u)
    phi = rng.uniform(-math.pi, math.pi, (n, n_seg))
    Q[:, 1::2] = theta * np.cos(phi)
    Q[:, 2::2] = theta * np.sin(phi)
    return Q


def _bends(robot: Robot, Q: Array) -> Array:
    """Total bend |θ_i| per segment (N, n_segments)."""
    return np.hypot(Q[:, 1::2], Q[:, 2::2])


_BATCH = 20000
_PILOT_ACCEPTED = 1000
_RIM = 1.1  # proposal radius / largest bend seen so far


def _pilot_radii(robot: Robot, limit: Array, rng: np.random.Generator) -> Array:
    """How far each segment's feasible bends reach, from a pilot run [rad].

    Bends uniform in radius (denser near straight, where the feasible set lives) over the
    bend-limit discs; once a few samples are in, the discs shrink to 1.5× the bends seen.
    """
    radii = limit.copy()
    seen = np.zeros_like(limit)
    accepted = 0
    for _ in range(200):
        Q = _propose(robot, _BATCH, radii, False, rng, area=False)
        Q = Q[feasible(robot, Q)]
        if Q.shape[0]:
            seen = np.maximum(seen, _bends(robot, Q).max(axis=0))
        accepted += Q.shape[0]
        if accepted >= _PILOT_ACCEPTED:
            return seen
        if accepted >= 50:
            radii = np.minimum(limit, 1.5 * seen)
    if accepted == 0:
        raise RuntimeError("no configuration within the bend limit can be held")
    return seen


class _Checker:
    """`feasible` over batches of proposals, on `workers` threads (numpy's loops release the
    GIL); returns each batch's feasible rows, in order, so results do not depend on it."""

    def __init__(self, robot: Robot, workers: int) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.robot = robot
        self.pool = ThreadPoolExecutor(workers) if workers > 1 else None

    def keep(self, batches: list[Array]) -> list[Array]:
        def one(Q: Array) -> Array:
            return Q[feasible(self.robot, Q)]

        if self.pool is None:
            return [one(Q) for Q in batches]
        return list(self.pool.map(one, batches))

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown()


_ROUND = 4  # batches proposed per round (fixed, so the samples do not depend on `workers`)


def sample_configurations(
    robot: Robot,
    n: int,
    prismatic: bool,
    rng: np.random.Generator,
    bend_limit_rad: float = DEFAULT_BEND_LIMIT_RAD,
    workers: int = 1,
    progress: Callable[[int], None] | None = None,
) -> Array:
    """`n` configurations (n, nq) the arm can hold within its pressure limits.

    Bends uniform over the feasible set (within |θ_i| ≤ `bend_limit_rad` [rad]); q_p uniform
    over [0, stroke] [m] when `prismatic`, else 0. See the module docstring. `workers`
    threads check the proposals; `progress(k)` is called with the samples found so far.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if not bend_limit_rad > 0:
        raise ValueError(f"bend_limit_rad must be > 0, got {bend_limit_rad}")
    checker = _Checker(robot, workers)
    try:
        return _sample(robot, n, prismatic, rng, bend_limit_rad, checker, progress)
    finally:
        checker.close()


def _sample(
    robot: Robot,
    n: int,
    prismatic: bool,
    rng: np.random.Generator,
    bend_limit_rad: float,
    checker: _Checker,
    progress: Callable[[int], None] | None,
) -> Array:
    limit = np.full(robot.description.n_segments, float(bend_limit_rad))
    radii = np.minimum(limit, _RIM * _pilot_radii(robot, limit, rng))
    chunks: list[Array] = []
    count = 0
    proposed = 0  # proposals drawn uniformly over the current discs (equivalently)
    while True:
        while count < n:
            batches = [_propose(robot, _BATCH, radii, prismatic, rng, True) for _ in range(_ROUND)]
            proposed += _ROUND * _BATCH
            for Q in checker.keep(batches):
                chunks.append(Q)
                count += Q.shape[0]
            if progress is not None:
                progress(min(count, n))
        Q = np.concatenate(chunks)
        reach = _bends(robot, Q).max(axis=0)
        # A sample near a disc's rim means the feasible set may extend past it: widen the
        # discs and fill only the added shell at the same proposal density, so the kept
        # samples and the new ones together are uniform over the wider discs.
        short = (reach > radii / (0.5 * (1.0 + _RIM))) & (radii < limit)
        if not short.any():
            return Q[rng.permutation(Q.shape[0])[:n]]
        wider = np.where(short, np.minimum(limit, _RIM * reach), radii)
        growth = float(np.prod((wider / radii) ** 2))
        missing = round(proposed * (growth - 1.0))
        proposed = round(proposed * growth)
        while missing > 0:
            Q = _propose(robot, _BATCH, wider, prismatic, rng, area=True)
            Q = Q[(_bends(robot, Q) > radii).any(axis=1)][:missing]
            missing -= Q.shape[0]
            Q = checker.keep([Q])[0]
            chunks.append(Q)
            count += Q.shape[0]
        radii = wider


def tip_positions(robot: Robot, Q: Array) -> Array:
    """Tip positions (N, 3) [m] in the world of configurations Q (N, nq), as
    `Robot.tip_positions` (closed-form PCC frames and straight connectors), faster."""
    Q = np.asarray(Q, dtype=float)
    R: Rot | None = None
    p: Vec = (0.0, 0.0, -Q[:, 0])
    for i, seg in enumerate(robot.description.segments):
        R_seg, p_seg = _pcc(Q[:, 1 + 2 * i], Q[:, 2 + 2 * i], seg.length_m)
        lc = seg.connector_length_m
        local = (p_seg[0] - lc * R_seg[2], p_seg[1] - lc * R_seg[5], p_seg[2] - lc * R_seg[8])
        step = local if R is None else _times(R, local)
        p = (p[0] + step[0], p[1] + step[1], p[2] + step[2])
        R = R_seg if R is None else _compose(R, R_seg)
    out = np.empty((Q.shape[0], 3))
    for k in range(3):
        out[:, k] = p[k]
    return out


def tip_samples(robot: Robot, n: int, prismatic: bool, seed: int, workers: int = 1) -> Array:
    """Tip positions (n, 3) [m] in the world of `n` feasible configurations."""
    Q = sample_configurations(robot, n, prismatic, np.random.default_rng(seed), workers=workers)
    return tip_positions(robot, Q)


class PairedSamples(NamedTuple):
    """The workspace with the prismatic joint locked at 0 and with it, from one sampling."""

    locked_m: Array
    """Tip positions (n, 3) [m] with q_p = 0."""
    prismatic_m: Array
    """Tip positions (n, 3) [m] with q_p uniform over the stroke."""
    q: Array
    """The configurations (n, nq) of `prismatic_m`."""


def paired_tip_samples(
    robot: Robot,
    n: int,
    seed: int,
    workers: int = 1,
    progress: Callable[[int], None] | None = None,
) -> PairedSamples:
    """Both workspaces from one sampling (half the work of two `tip_samples` calls).

    The bends that can be held do not depend on q_p (gravity's moments and K do not change
    when the arm translates), so the feasible set is (feasible bends) × (feasible q_p): the
    samples with the prismatic joint, with q_p set to 0, are samples of the locked set —
    each set uniform over itself, as `tip_samples` gives it, though not independent.
    """
    Q = sample_configurations(
        robot, n, True, np.random.default_rng(seed), workers=workers, progress=progress
    )
    if _prismatic_load(robot, np.zeros(1))[0] > 1.0 - _LIMIT_MARGIN:
        raise ValueError("the stage cannot be held at q_p = 0 within the PAM's pressure limit")
    with_p = tip_positions(robot, Q)
    locked = with_p.copy()
    locked[:, 2] += Q[:, 0]
    return PairedSamples(locked, with_p, Q)


# --- voxel occupancy -----------------------------------------------------------------------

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


# --- shell fit (the paper's estimator) -----------------------------------------------------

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


# --- surface mesh --------------------------------------------------------------------------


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
