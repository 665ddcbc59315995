"""Map ξ = m(q) from bending-vector coordinates to the augmented rigid chain's joints.

Each PCC section (a segment split into `sections` equal parts) is matched by an 8-joint
rigid chain whose end frame equals the section's PCC end frame exactly:

    Rx(a) Ry(b) Rz(c) · Pz(h) · [lumped mass] · Pz(h) · Rx(a) Ry(b) Rz(c)

(prismatic joints along body −z). The ball (a, b, c) is the XYZ Euler decomposition of
the half rotation R(r), r = ω/(2n) with ω = (θy, −θx, 0) the segment's rotation vector;
two equal half rotations about one axis compose to the section's rotation, and between
them the chord of length 2h = (L/n)·sinc(|r|) points along the bisector, so position and
orientation match the arc (Katzschmann et al. 2019, augmented rigid body; chord split as in
the lab's code). With x = r₀, y = r₁ and u = x² + y²:

    b = asin(s·y),  a = atan2(s·x, cos √u),  c = atan2(−f·x·y, 1 − f·y²),  h = (L/2n)·s

Jm follows from the body angular velocity of R(r): ω_b = J_r(r)·ṙ (SO(3) right Jacobian)
and the XYZ Euler rates ξ̇ = E⁻¹(b, c)·ω_b; J̇m differentiates that product in time.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from control.jit import jit
from control.pcc import rotation_terms

SECTION_JOINTS = ("rx1", "ry1", "rz1", "pz1", "pz2", "rx2", "ry2", "rz2")
# Which of the block values (a, b, c, h) drives each joint of a section.
_SECTION_ROWS = (0, 1, 2, 3, 3, 0, 1, 2)


class ChainState(NamedTuple):
    """ξ, ξ̇, the map's Jacobians and J̇m·q̇ at one (q, q̇)."""

    xi: NDArray[np.float64]
    """Chain joint positions, shape (n_xi,) [rad or m]."""
    xi_dot: NDArray[np.float64]
    """Chain joint velocities, shape (n_xi,)."""
    Jm: NDArray[np.float64]
    """∂m/∂q, shape (n_xi, nq)."""
    Jm_dot: NDArray[np.float64]
    """dJm/dt, shape (n_xi, nq)."""
    xi_ddot_bias: NDArray[np.float64]
    """J̇m·q̇, shape (n_xi,): the chain's acceleration when q̈ = 0."""


@jit("void(f8[:], f8[:], f8[:], i8[:], f8[:], f8[:], f8[:, :], f8[:, :], f8[:])")
def _evaluate(
    q: NDArray[np.float64],
    q_dot: NDArray[np.float64],
    lengths_m: NDArray[np.float64],
    sections: NDArray[np.int64],
    xi: NDArray[np.float64],
    xi_dot: NDArray[np.float64],
    Jm: NDArray[np.float64],
    Jm_dot: NDArray[np.float64],
    xi_ddot_bias: NDArray[np.float64],
) -> None:
    """Write ξ, ξ̇, Jm (zeroed), J̇m (zeroed) and J̇m·q̇ at (q, q̇), segment by segment.

    Each segment's block values (a, b, c, h), their q-gradients and time derivatives are
    computed once and copied to every section's eight rows (joint order SECTION_JOINTS).
    The outputs come from the caller: numba's own allocation and boxing of arrays costs more
    than the whole map.
    """
    xi[0] = q[0]
    xi_dot[0] = q_dot[0]
    xi_ddot_bias[0] = 0.0
    Jm[0, 0] = 1.0
    row = 1
    for i in range(lengths_m.shape[0]):
        n = sections[i]
        scale = 0.5 / n
        half_length_m = 0.5 * lengths_m[i] / n
        tx, ty, txd, tyd = q[1 + 2 * i], q[2 + 2 * i], q_dot[1 + 2 * i], q_dot[2 + 2 * i]
        x, y, xd, yd = ty * scale, -tx * scale, tyd * scale, -txd * scale
        u = x * x + y * y
        s, s1, s2, k, f, f1, g, g1 = rotation_terms(u)
        b = math.asin(s * y)
        a = math.atan2(s * x, k)
        c = math.atan2(-f * x * y, 1.0 - f * y * y)
        cb, sb, cc, sc = math.cos(b), math.sin(b), math.cos(c), math.sin(c)
        # Right Jacobian of SO(3) restricted to r = (x, y, 0): ω_b = J_r·(ẋ, ẏ), rows ω₁ ω₂ ω₃.
        gxy = g * x * y
        j00, j01, j10, j11, j20, j21 = 1.0 - g * y * y, gxy, gxy, 1.0 - g * x * x, f * y, -f * x
        # XYZ Euler rates from body rates: ȧ = (cc ω₁ − sc ω₂)/cb, ḃ = sc ω₁ + cc ω₂, ċ = ω₃ − sb ȧ.
        ax, ay = (cc * j00 - sc * j10) / cb, (cc * j01 - sc * j11) / cb
        bx, by = sc * j00 + cc * j10, sc * j01 + cc * j11
        cx, cy = j20 - sb * ax, j21 - sb * ay
        hl2 = 2.0 * half_length_m
        hx, hy = hl2 * s1 * x, hl2 * s1 * y
        # Time derivatives: differentiate J_r (through u̇) and E⁻¹ (through ḃ, ċ).
        bd = bx * xd + by * yd
        cd = cx * xd + cy * yd
        ud = 2.0 * (x * xd + y * yd)
        gd, fd = g1 * ud, f1 * ud
        cross = g * (xd * y + x * yd)
        d00 = -gd * y * y - 2.0 * g * y * yd
        d10 = gd * x * y + cross
        d01 = d10
        d11 = -gd * x * x - 2.0 * g * x * xd
        d20, d21 = fd * y + f * yd, -fd * x - f * xd
        tbd = sb / cb * bd
        dax = (cc * d00 - sc * d10 - cd * bx) / cb + tbd * ax
        day = (cc * d01 - sc * d11 - cd * by) / cb + tbd * ay
        dbx = cd * cb * ax + sc * d00 + cc * d10
        dby = cd * cb * ay + sc * d01 + cc * d11
        cbd = cb * bd
        dcx = d20 - cbd * ax - sb * dax
        dcy = d21 - cbd * ay - sb * day
        dhx = hl2 * (s2 * ud * x + s1 * xd)
        dhy = hl2 * (s2 * ud * y + s1 * yd)
        # (x, y) = (θy, −θx)/(2n): ∂/∂θx = −∂/∂y / 2n, ∂/∂θy = ∂/∂x / 2n.
        values = (a, b, c, half_length_m * s)
        grad_x = (-scale * ay, -scale * by, -scale * cy, -scale * hy)
        grad_y = (scale * ax, scale * bx, scale * cx, scale * hx)
        dgrad_x = (-scale * day, -scale * dby, -scale * dcy, -scale * dhy)
        dgrad_y = (scale * dax, scale * dbx, scale * dcx, scale * dhx)
        col = 1 + 2 * i
        for _ in range(n):
            for r in _SECTION_ROWS:
                xi[row] = values[r]
                xi_dot[row] = grad_x[r] * txd + grad_y[r] * tyd
                xi_ddot_bias[row] = dgrad_x[r] * txd + dgrad_y[r] * tyd
                Jm[row, col] = grad_x[r]
                Jm[row, col + 1] = grad_y[r]
                Jm_dot[row, col] = dgrad_x[r]
                Jm_dot[row, col + 1] = dgrad_y[r]
                row += 1


class ChainMap:
    """ξ = m(q) for an arm of PCC segments, each split into `sections[i]` equal parts."""

    def __init__(self, lengths_m: tuple[float, ...], sections: tuple[int, ...]) -> None:
        self.lengths_m = lengths_m
        self.sections = sections
        self.nq = 1 + 2 * len(lengths_m)
        self.n_xi = 1 + len(SECTION_JOINTS) * sum(sections)
        self._lengths_m = np.array(lengths_m, dtype=np.float64)
        self._sections = np.array(sections, dtype=np.int64)

    def evaluate(self, q: NDArray[np.float64], q_dot: NDArray[np.float64]) -> ChainState:
        """ξ, ξ̇, Jm, J̇m and J̇m·q̇ at (q, q̇) (float arrays of length nq)."""
        return self.evaluate_into(q, q_dot, self.zeros())

    def zeros(self) -> ChainState:
        """A zeroed ChainState of this chain's shapes (a buffer for `evaluate_into`)."""
        n_xi, nq = self.n_xi, self.nq
        z = np.zeros
        return ChainState(z(n_xi), z(n_xi), z((n_xi, nq)), z((n_xi, nq)), z(n_xi))

    def evaluate_into(
        self, q: NDArray[np.float64], q_dot: NDArray[np.float64], out: ChainState
    ) -> ChainState:
        """`evaluate` written into `out` (from `zeros()`, reused call after call): the map
        writes every entry that can be nonzero, and the rest of Jm and J̇m stay zero."""
        q, q_dot = np.asarray(q, dtype=float), np.asarray(q_dot, dtype=float)
        _evaluate(q, q_dot, self._lengths_m, self._sections, *out)
        return out
