"""Bounded pressure allocation: generalized forces → channel pressures the hardware can make.

Chambers (per segment): A_seg p = τ_seg has a one-dimensional nullspace n (for chambers at
0°, 120°, 240°, n = (1, 1, 1): equal pressure in all three bends nothing). The minimum-norm
solution A_seg⁺τ has negative entries; adding the multiple of n that lifts the lowest chamber
to 0 gives the non-negative solution with the least pressure (at most two chambers work).
If a chamber would exceed its limit, the whole segment demand is scaled down so the bending
direction is kept, and the cut is reported. Feasible demands are met exactly.

Prismatic row (paper's rule): the PAMs pull up, the piston pushes down, never both. With the
PAM alone, a_pam (p_M − p₀(q_p, q̇_p)) = τ_p gives p_M = p₀ + τ_p / a_pam, which equals
p_s(q, q̇) − τ'/α with τ' the demand beyond gravity: the static pressure is the PAM's
feedforward. When that would need a negative PAM pressure, the PAMs vent and the piston
takes over: p_pist = (τ_p + a_pam p₀)/a_pist.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from control.jit import jit

Array = NDArray[np.float64]


class Allocation(NamedTuple):
    """Channel pressures and how far they fall short of the demand."""

    pressure_pa: Array
    """Per channel, within [0, limit] [Pa]."""
    delivered: Array
    """Generalized force the pressures produce, A p − e (nq,)."""
    unmet: Array
    """Demand − delivered (nq,); zero when the demand was feasible."""
    saturated: bool
    """Some channel hit its limit (or a negative pressure would have been needed)."""
    cut_fraction: float
    """Largest fraction of a segment's or the prismatic joint's demand that was cut, [0, 1]."""


class Allocator:
    """Allocation for one actuation matrix A (nq × n_channels) in the channel order of
    docs/architecture.md, "Conventions"."""

    def __init__(self, A: Array, limits_pa: Array) -> None:
        self.A = np.asarray(A, dtype=float)
        self.limits_pa = np.asarray(limits_pa, dtype=float)
        self.n_segments = (self.A.shape[0] - 1) // 2
        self._pinv = np.zeros((self.n_segments, 3, 2))
        self._null = np.zeros((self.n_segments, 3))
        for i in range(self.n_segments):
            block = self.A[1 + 2 * i : 3 + 2 * i, 3 * i : 3 * i + 3]
            _, _, vt = np.linalg.svd(block)
            n = vt[-1]
            if not (np.all(n > 1e-9) or np.all(n < -1e-9)):
                raise ValueError(
                    f"segment {i + 1}: chambers cannot bend every way with pressure alone"
                )
            self._pinv[i] = np.linalg.pinv(block)
            self._null[i] = n / n.sum()
        self.a_piston = float(self.A[0, -2])
        self.a_pam = float(self.A[0, -1])
        if not (self.a_piston > 0 > self.a_pam):
            raise ValueError("the piston must push down (A > 0) and the PAMs pull up (A < 0)")

    def allocate(self, tau: Array, pam_zero_force_pa: float) -> Allocation:
        """Pressures for the demand τ (nq,) given the PAMs' zero-force pressure p₀ [Pa]."""
        tau = np.asarray(tau, dtype=float)
        nq, n = self.A.shape
        if tau.shape != (nq,):  # the compiled code does not check its indices
            raise ValueError(f"need a demand of {nq} generalized forces, got shape {tau.shape}")
        # Fresh arrays each call (they leave in the Allocation), made in one numpy call: on
        # the control thread each call into numpy costs more than these few numbers.
        out = np.zeros(n + 2 * nq)
        cut, saturated = _allocate(
            tau,
            float(pam_zero_force_pa),
            self._pinv,
            self._null,
            self.limits_pa,
            self.a_piston,
            self.a_pam,
            self.A,
            out,
        )
        return Allocation(out[:n], out[n : n + nq], out[n + nq :], saturated, cut)


@jit("f8(f8, f8)")
def _fraction(unmet: float, demand: float) -> float:
    """|unmet| / |demand| in [0, 1]; 1 when the demand is (near) zero but still cut (the PAMs'
    offset p₀ alone above their limit) or the delivered force overshoots past zero."""
    if abs(unmet) >= abs(demand):
        return 1.0
    return abs(unmet) / abs(demand)


@jit("Tuple((f8, b1))(f8[:], f8, f8[:, :, :], f8[:, :], f8[:], f8, f8, f8[:, :], f8[:])")
def _allocate(
    tau: Array,
    pam_zero_force_pa: float,
    pinv: Array,
    null: Array,
    limits: Array,
    a_piston: float,
    a_pam: float,
    A: Array,
    out: Array,
) -> tuple[float, bool]:
    """Into the zeroed `out`: the pressures for τ (n_channels), the generalized force they
    deliver, A p − e (nq), and the demand unmet, τ − delivered (nq). Returns (cut fraction,
    saturated)."""
    n_ch = A.shape[1]
    p = out[:n_ch]
    cut = 0.0
    saturated = False
    for i in range(pinv.shape[0]):
        tx, ty = tau[1 + 2 * i], tau[2 + 2 * i]
        raw = pinv[i, :, 0] * tx + pinv[i, :, 1] * ty
        n = null[i]
        # Lift until the lowest chamber is at 0 (n > 0, summing to 1).
        lift = max(-raw[0] / n[0], -raw[1] / n[1], -raw[2] / n[2])
        # max(0, ·): the lifted lowest chamber is 0 only up to rounding.
        p_seg = np.maximum(0.0, raw + lift * n)
        lim = limits[3 * i : 3 * i + 3]
        over = max(p_seg[0] / lim[0], p_seg[1] / lim[1], p_seg[2] / lim[2])
        if over > 1.0:
            # Scaling keeps the lowest chamber at 0 and the bending direction.
            p_seg = np.minimum(p_seg / over, lim)
            cut = max(cut, 1.0 - 1.0 / over)
            saturated = True
        p[3 * i : 3 * i + 3] = p_seg
    tau_p = tau[0]
    p_pam = pam_zero_force_pa + tau_p / a_pam
    if p_pam >= 0.0:
        if p_pam > limits[-1]:
            # The cut is a fraction of the force demand τ_p = a_pam (p_M − p₀), not of
            # the pressure: the PAMs' offset p₀ makes the two differ.
            unmet_p = a_pam * (p_pam - limits[-1])
            cut = max(cut, _fraction(unmet_p, tau_p))
            p_pam = limits[-1]
            saturated = True
        p[-1] = p_pam
    else:
        p_piston = (tau_p + a_pam * pam_zero_force_pa) / a_piston
        if p_piston > limits[-2]:
            unmet_p = a_piston * (p_piston - limits[-2])
            cut = max(cut, _fraction(unmet_p, tau_p))
            p_piston = limits[-2]
            saturated = True
        p[-2] = p_piston
    nq = A.shape[0]
    for r in range(nq):
        f = 0.0
        for c in range(n_ch):
            f += A[r, c] * p[c]
        if r == 0:
            f -= a_pam * pam_zero_force_pa  # minus e, the PAMs' elastic force
        out[n_ch + r] = f
        out[n_ch + nq + r] = tau[r] - f
    return cut, saturated
