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

from control.pcc import rotation_terms

SECTION_JOINTS = ("rx1", "ry1", "rz1", "pz1", "pz2", "rx2", "ry2", "rz2")
# Which of the block values (a, b, c, h) drives each joint of a section.
_SECTION_ROWS = (0, 1, 2, 3, 3, 0, 1, 2)


class ChainState(NamedTuple):
    """ξ, ξ̇ and the map's Jacobians at one (q, q̇)."""

    xi: NDArray[np.float64]
    """Chain joint positions, shape (n_xi,) [rad or m]."""
    xi_dot: NDArray[np.float64]
    """Chain joint velocities, shape (n_xi,)."""
    Jm: NDArray[np.float64]
    """∂m/∂q, shape (n_xi, nq)."""
    Jm_dot: NDArray[np.float64]
    """dJm/dt, shape (n_xi, nq)."""


def _ball_block(
    tx: float, ty: float, txd: float, tyd: float, n_sections: int, length_m: float
) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
    """Values (a, b, c, h) of one segment's sections, their q-gradients and time derivatives.

    Gradients come flattened as (a_θx, a_θy, b_θx, b_θy, c_θx, c_θy, h_θx, h_θy).
    """
    scale = 0.5 / n_sections
    half_length_m = 0.5 * length_m / n_sections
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
    d01 = d10 = gd * x * y + cross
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
    m = -scale
    return (
        (a, b, c, half_length_m * s),
        (m * ay, scale * ax, m * by, scale * bx, m * cy, scale * cx, m * hy, scale * hx),
        (m * day, scale * dax, m * dby, scale * dbx, m * dcy, scale * dcx, m * dhy, scale * dhx),
    )


class ChainMap:
    """ξ = m(q) for an arm of PCC segments, each split into `sections[i]` equal parts."""

    def __init__(self, lengths_m: tuple[float, ...], sections: tuple[int, ...]) -> None:
        self.lengths_m = lengths_m
        self.sections = sections
        self.nq = 1 + 2 * len(lengths_m)
        self.n_xi = 1 + len(SECTION_JOINTS) * sum(sections)
        # Scatter plan over one flat list [q_p, values…, gradients…, their time derivatives…]:
        # block value (i, r) feeds the ξ rows it drives; gradient entry 8i + 2r + j feeds
        # Jm[row, 1 + 2i + j] (and J̇m likewise, one matrix further on) for each such row.
        n_seg = len(lengths_m)
        xi_src, src, dst = [0], [], []
        row = 1
        for i, n in enumerate(sections):
            for _ in range(n):
                for r in _SECTION_ROWS:
                    xi_src.append(1 + 4 * i + r)
                    for j in (0, 1):
                        for which in (0, 1):  # 0: Jm, 1: J̇m
                            src.append(1 + 4 * n_seg + 8 * n_seg * which + 8 * i + 2 * r + j)
                            dst.append(which * self.n_xi * self.nq + row * self.nq + 1 + 2 * i + j)
                    row += 1
        self._xi_src = np.array(xi_src)
        self._src = np.array(src)
        self._dst = np.array(dst)

    def evaluate(self, q: NDArray[np.float64], q_dot: NDArray[np.float64]) -> ChainState:
        """ξ, ξ̇, Jm and J̇m at (q, q̇)."""
        ql = q.tolist()
        qdl = q_dot.tolist()
        values = [ql[0]]
        grads: list[float] = []
        dgrads: list[float] = []
        for i, (length, n) in enumerate(zip(self.lengths_m, self.sections, strict=True)):
            vals, grad, dgrad = _ball_block(
                ql[1 + 2 * i], ql[2 + 2 * i], qdl[1 + 2 * i], qdl[2 + 2 * i], n, length
            )
            values += vals
            grads += grad
            dgrads += dgrad
        flat = np.array(values + grads + dgrads)
        both = np.zeros((2, self.n_xi, self.nq))
        both.reshape(-1)[self._dst] = flat[self._src]
        both[0, 0, 0] = 1.0
        Jm = both[0]
        return ChainState(flat[self._xi_src], Jm @ q_dot, Jm, both[1])
