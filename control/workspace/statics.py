"""Vectorized statics of many configurations: potential energy, gravity g(q) = ∂V/∂q, the
pressures that hold them and whether those fit the channels' limits."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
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
