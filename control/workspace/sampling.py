"""Monte Carlo samples of the configurations the arm can hold: rejection sampling over
bending-vector discs whose radii a pilot run finds, and their tip positions."""

from __future__ import annotations

import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from control.model import Robot
from control.workspace.statics import (
    _LIMIT_MARGIN,
    DEFAULT_BEND_LIMIT_RAD,
    Rot,
    Vec,
    _compose,
    _pcc,
    _prismatic_load,
    _times,
    feasible,
)

Array = NDArray[np.float64]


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
    over [0, stroke] [m] when `prismatic`, else 0 (docs/architecture.md, "Workspace"). `workers`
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
