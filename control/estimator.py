"""State estimation from motion capture: bodies → q, q̇.

q_p is the stage's drop below the mount along the mount's −z; each segment's bending vector
comes from the relative rotation of the frames before and after it (the stage for segment 1,
then the end of the previous connector; connectors are straight, so the frame after a
segment is the `seg<i>` / `tip` body): R_prev⁻¹R_next = exp([ω]×) with ω = (θy, −θx, 0), so
(θx, θy) = (−ω_y, ω_x) from the SO(3) logarithm, smooth at θ = 0. The small twist ω_z that
noise adds is ignored.

q is the measured one (no lag); q̇ comes from an alpha-beta filter per coordinate (a
steady-state Kalman filter of a constant-velocity model): it predicts with the last
velocity over the capture-time step and corrects with gains α, β. It trades noise against
lag with one number; the gains used here give a velocity bandwidth of about `bandwidth_hz`,
enough for the arm's ~2 Hz motions while averaging the rotation noise of single frames.
Frames are time-stamped at capture (`t_ns`), so transport jitter does not
distort velocities.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

from control.description import RobotDescription

Array = NDArray[np.float64]


class BodyPose(Protocol):
    """What the estimator reads of a mocap body: `Body`, or a wire message's body as it came."""

    @property
    def position_m(self) -> Sequence[float]: ...
    @property
    def wxyz(self) -> Sequence[float]: ...
    @property
    def valid(self) -> bool: ...


class Body(NamedTuple):
    """One mocap body as the estimator needs it (sequences of floats)."""

    position_m: Sequence[float]
    wxyz: Sequence[float]
    valid: bool


class Estimate(NamedTuple):
    """The newest state estimate."""

    q: Array
    q_dot: Array
    t_ns: int
    """Capture time of the frame it comes from [ns]."""
    seq: int
    p_world_tip: Array
    """Measured tip position [m]."""


class EstimatorError(ValueError):
    """A frame cannot be used (missing or invalid body, non-finite numbers, bad quaternion)."""


def _relative_rotation_vector(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float]:
    """(ω_x, ω_y) of the rotation from unit quaternion a to b, a⁻¹b = exp(ω/2) (wxyz).

    ω = 2·atan2(|v|, w)·v/|v| for q = (w, v), w ≥ 0; the factor → 2 + (2/3)|v|² … as v → 0,
    so this is smooth at the identity.
    """
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    # conj(a) ⊗ b
    w = aw * bw + ax * bx + ay * by + az * bz
    x = aw * bx - ax * bw - ay * bz + az * by
    y = aw * by + ax * bz - ay * bw - az * bx
    z = aw * bz - ax * by + ay * bx - az * bw
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    factor = 2.0 * math.atan2(n, w) / n if n > 1e-12 else 2.0 / w
    return factor * x, factor * y


def configuration_from_bodies(
    description: RobotDescription, bodies: Mapping[str, BodyPose]
) -> Array:
    """q from one frame's bodies (mount, stage, seg1 … seg(n−1), tip); raises EstimatorError."""
    return np.array(_configuration(description, bodies))


def _configuration(description: RobotDescription, bodies: Mapping[str, BodyPose]) -> list[float]:
    """`configuration_from_bodies` as Python floats."""
    names = ["mount", "stage", *[f"seg{i}" for i in range(1, description.n_segments)], "tip"]
    quats: list[tuple[float, ...]] = []
    positions: list[tuple[float, ...]] = []
    for name in names:
        body = bodies.get(name)
        if body is None:
            raise EstimatorError(f"body {name!r} missing from the frame")
        if not body.valid:
            raise EstimatorError(f"body {name!r} is not valid (occluded)")
        # Unpacked and summed, not checked value by value: this runs for every body of
        # every frame on the control thread.
        try:
            px, py, pz = map(float, body.position_m)
            qw, qx, qy, qz = map(float, body.wxyz)
        except (TypeError, ValueError):
            raise EstimatorError(f"body {name!r} has a malformed or non-finite pose") from None
        # NaN and ±inf propagate; a sum that overflows is refused too (no body is 1e308 m off).
        if not math.isfinite(px + py + pz + qw + qx + qy + qz):
            raise EstimatorError(f"body {name!r} has a malformed or non-finite pose")
        norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if not 0.9 < norm < 1.1:
            raise EstimatorError(f"body {name!r} quaternion norm {norm:.3f} is not 1")
        quats.append((qw / norm, qx / norm, qy / norm, qz / norm))
        positions.append((px, py, pz))
    q = [0.0] * description.nq
    # Extension along the mount's −z axis (the world's −z when the mount is level).
    mw, mx, my, mz = quats[0]
    z_axis = (2 * (mx * mz + mw * my), 2 * (my * mz - mw * mx), 1 - 2 * (mx * mx + my * my))
    d = [positions[1][k] - positions[0][k] for k in range(3)]
    q[0] = -(z_axis[0] * d[0] + z_axis[1] * d[1] + z_axis[2] * d[2])
    for i in range(description.n_segments):
        wx, wy = _relative_rotation_vector(quats[1 + i], quats[2 + i])
        q[1 + 2 * i] = -wy  # ω = (θy, −θx, ω_z)
        q[2 + 2 * i] = wx
    return q


@dataclass
class AlphaBetaFilter:
    """Constant-velocity alpha-beta filter per coordinate, tuned by bandwidth and rate."""

    alpha: float
    beta: float
    x: list[float] | None = None
    v: list[float] | None = None

    @staticmethod
    def tuned(bandwidth_hz: float, rate_hz: float) -> AlphaBetaFilter:
        """Gains of a critically damped second-order observer of natural frequency ω = 2πf:
        at step T, α = 1 − e^{−2ωT}, β = (1 − e^{−ωT})² (Benedict–Bordner-like choice)."""
        wt = 2.0 * math.pi * bandwidth_hz / rate_hz
        return AlphaBetaFilter(alpha=1.0 - math.exp(-2.0 * wt), beta=(1.0 - math.exp(-wt)) ** 2)

    def update(self, z: Sequence[float], dt_s: float) -> tuple[list[float], list[float]]:
        """Filtered (x, v) after measurement z, dt_s after the last one [z's unit, per s].

        On Python floats: for the few coordinates of a frame, each numpy operation costs
        more than the arithmetic, most of all on the control thread's first touch after
        its sleep (docs/architecture.md, "Control loop")."""
        if self.x is None or self.v is None:
            self.x, self.v = [float(zi) for zi in z], [0.0] * len(z)
            return self.x, self.v
        alpha, beta_dt = self.alpha, self.beta / dt_s
        x: list[float] = []
        v: list[float] = []
        for zi, xi, vi in zip(z, self.x, self.v, strict=True):
            x_pred = xi + dt_s * vi
            r = zi - x_pred
            x.append(x_pred + alpha * r)
            v.append(vi + beta_dt * r)
        self.x, self.v = x, v
        return x, v


class Estimator:
    """Frames in, (q, q̇) out; frames that are stale, repeated or invalid are refused."""

    def __init__(
        self, description: RobotDescription, rate_hz: float = 200.0, bandwidth_hz: float = 8.0
    ) -> None:
        self.description = description
        self.rate_hz = rate_hz
        self.bandwidth_hz = bandwidth_hz
        self._filter = AlphaBetaFilter.tuned(bandwidth_hz, rate_hz)
        self._last: Estimate | None = None
        self.rejected = 0
        self.last_error: str | None = None

    @property
    def estimate(self) -> Estimate | None:
        return self._last

    def reset(self) -> None:
        """Forget the filter state (e.g. after a long mocap outage)."""
        self._filter = AlphaBetaFilter.tuned(self.bandwidth_hz, self.rate_hz)
        self._last = None

    def update(self, seq: int, t_ns: int, bodies: Mapping[str, BodyPose]) -> Estimate | None:
        """Use one frame; returns the new estimate, or None if the frame was refused."""
        last = self._last
        if last is not None and (seq <= last.seq or t_ns <= last.t_ns):
            self.rejected += 1
            self.last_error = f"frame {seq} is not newer than frame {last.seq}"
            return None
        try:
            z = _configuration(self.description, bodies)
        except EstimatorError as exc:
            self.rejected += 1
            self.last_error = str(exc)
            return None
        dt = (t_ns - last.t_ns) * 1e-9 if last is not None else 1.0 / self.rate_hz
        if last is not None and dt > 0.25:
            self.reset()  # a long gap: velocities from before it mean nothing
        _, q_dot = self._filter.update(z, dt)
        tip = np.array(bodies["tip"].position_m, dtype=float)
        # Positions as measured (unbiased, no lag); velocities from the filter.
        self._last = Estimate(np.array(z), np.array(q_dot), t_ns, seq, tip)
        self.last_error = None
        return self._last
