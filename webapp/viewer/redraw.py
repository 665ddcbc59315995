"""When the viewer redraws: its rate bounds, and which configuration changes of the arm are
worth a redraw (no viser here, so the CLI can check `--viewer-rate` without importing it).

The arm is redrawn only when it moved visibly since the last drawn configuration. What is
visible is measured where a person sees it, on the drawn arm: `displacement_bound_m` bounds
how far any point of it moved. The estimate itself is raw mocap (no lag in `state.q`), whose
noise (0.5 mm per position, 3 mrad per body orientation; a bend comes from two bodies, so
about 4 mrad per bend coordinate) jitters the drawn arm by 1–2 mm at rest: a dead band of
what is just visible (0.5 mm of extension, 2 mrad of bend) on the raw estimate would be
crossed by noise alone on every frame, and one wide enough for the noise (~15 mrad) would
turn slow motion into jumps. Redraws are therefore decided on, and drawn from, a one-euro
filtered configuration (`OneEuroFilter`): heavily smoothed while the arm rests, nearly
unfiltered while it moves.

The figures below were chosen by replaying recorded telemetry of `sopra bridge sim` (at
rest, a 2 cm target circle at 0.5 Hz, the helix, 2 cm target steps) through this gate at
30 Hz: at rest ~4 redraws/s; circling ~23/s; the drawn arm within 1.4 mm of the smoothed
estimate at rest and 3.7 mm in the fastest steps (95th percentiles).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from control.description import RobotDescription

Array = NDArray[np.float64]

RATE_HZ_MIN, RATE_HZ_MAX = 1.0, 240.0
DEFAULT_RATE_HZ = 30.0
"""Most redraws per second: smooth to the eye, and half the CPU of 60 Hz."""

VISIBLE_M = 2e-3
"""Smallest displacement bound that is redrawn [m]. The bound is first order and
conservative (the largest vertex displacement is 0.5× the bound on the median, 0.9× at
most: `tests/webapp/viewer/test_viewer_redraw.py`), so this is ~1 mm of real motion,
1.8 mm at most: 1.5–2.5 px at the default camera (0.65 m away, 55° vertical field of
view: 0.68 m of scene over a canvas of ~900 px, 0.75 mm/px), and no more than the raw
estimate's own jitter."""

FILTER_MIN_CUTOFF_HZ = 0.5
"""One-euro cutoff at rest [Hz]: ~0.3 s of smoothing, so noise alone rarely crosses
`VISIBLE_M` (about 4 redraws/s at rest on the simulated plant, against 30 unfiltered)."""
FILTER_BETA_PER_M = 100.0
"""Cutoff increase with speed [Hz per m/s]: 6 cm/s of tip motion lifts it to ~6 Hz (about
25 ms of lag), so a moving arm is redrawn at 75–95 % of a 30 Hz rate."""
FILTER_DERIVATIVE_CUTOFF_HZ = 1.0
"""Cutoff of the speed estimate that sets the cutoff [Hz]."""
FILTER_MIN_DT_S = 0.02
"""Shortest step the filter takes between two samples [s] (the telemetry period): on a busy
machine telemetry arrives bunched, and a sample a millisecond after the last would turn the
noise into a large speed estimate, which opens the filter and lets the noise through."""
FILTER_RESET_S = 0.5
"""A gap in telemetry longer than this restarts the filter at the new configuration [s]."""


def check_rate_hz(rate_hz: float) -> float:
    """`rate_hz` if the viewer can redraw at it, else ValueError naming the bounds."""
    if not RATE_HZ_MIN <= rate_hz <= RATE_HZ_MAX:
        raise ValueError(
            f"viewer rate must be in [{RATE_HZ_MIN:g}, {RATE_HZ_MAX:g}] Hz, got {rate_hz:g}"
        )
    return rate_hz


def lever_weights(description: RobotDescription) -> Array:
    """Per coordinate of q, the largest distance [m] a unit change of it moves a drawn point,
    to first order: 1 for the prismatic extension (everything moves with it), and for each
    bend the arm's length from that segment's base to the tip (a bend turns everything below
    it; on a curved arm the distance is shorter than the length, so this bounds it). The
    tubes' radii (≤ 1 cm against levers of 15–30 cm) are left out."""
    lengths = [s.length_m + s.connector_length_m for s in description.segments]
    weights = [1.0]
    for i in range(len(lengths)):
        lever = float(sum(lengths[i:]))
        weights += [lever, lever]
    return np.array(weights)


def displacement_bound_m(scaled_dq: Array) -> float:
    """First-order bound [m] on how far any point of the drawn arm moves for a change of the
    lever-scaled configuration (q ⊙ `lever_weights`): the extension's change plus, per
    segment, the norm of its scaled bending-vector change."""
    d = np.asarray(scaled_dq, dtype=float)
    bends = d[1:].reshape(-1, 2)
    return float(abs(d[0]) + np.hypot(bends[:, 0], bends[:, 1]).sum())


class OneEuroFilter:
    """The one-euro filter (Casiez, Roussel and Vogel, CHI 2012) per coordinate: a first-order
    low-pass whose cutoff grows with the filtered speed, `f_min + beta·|ẋ|`. It trades
    jitter at rest against lag in motion, as an interactive display needs."""

    def __init__(
        self,
        min_cutoff_hz: float = FILTER_MIN_CUTOFF_HZ,
        beta: float = FILTER_BETA_PER_M,
        derivative_cutoff_hz: float = FILTER_DERIVATIVE_CUTOFF_HZ,
    ) -> None:
        self.min_cutoff_hz = min_cutoff_hz
        self.beta = beta
        self.derivative_cutoff_hz = derivative_cutoff_hz
        self.x: Array | None = None
        self._dx: Array | None = None

    @staticmethod
    def _smoothing(cutoff_hz: Array | float, dt_s: float) -> Array | float:
        return 1.0 / (1.0 + 1.0 / (2.0 * math.pi * cutoff_hz * dt_s))

    def reset(self) -> None:
        self.x = self._dx = None

    def __call__(self, z: Array, dt_s: float) -> Array:
        """The filtered value after sample `z`, `dt_s` [s] after the previous one."""
        z = np.asarray(z, dtype=float)
        if self.x is None or self._dx is None or not dt_s > 0.0:
            self.x, self._dx = z.copy(), np.zeros_like(z)
            return self.x.copy()
        a_d = self._smoothing(self.derivative_cutoff_hz, dt_s)
        self._dx = self._dx + a_d * ((z - self.x) / dt_s - self._dx)
        a = self._smoothing(self.min_cutoff_hz + self.beta * np.abs(self._dx), dt_s)
        self.x = self.x + a * (z - self.x)
        return self.x.copy()


class ArmRedrawGate:
    """Decides, per new telemetry configuration, whether the arm is redrawn, and at which q.

    Args:
        description: The robot (for the levers).
        visible_m: Smallest displacement bound that is redrawn [m].
        smoothing: Filter the configuration first (see the module docstring).
    """

    def __init__(
        self,
        description: RobotDescription,
        visible_m: float = VISIBLE_M,
        smoothing: bool = True,
    ) -> None:
        self.weights = lever_weights(description)
        self.visible_m = visible_m
        self.filter = OneEuroFilter() if smoothing else None
        self._drawn: Array | None = None
        self._last_t_s: float | None = None
        self.restarts = 0
        """Times the filter started over (a telemetry gap, the clock stepping back)."""

    def reset(self) -> None:
        """Forget the filter and the drawn configuration: the next offer is drawn."""
        self._drawn = None
        self._last_t_s = None
        if self.filter is not None:
            self.filter.reset()

    def offer(self, q: Array, t_s: float) -> Array | None:
        """The configuration to draw for telemetry `q` stamped `t_s` [s], or None when it
        is not visibly different from the one drawn last (or is the same sample again). A
        stamp older than the last one means the wall clock stepped back: drawn, unfiltered."""
        z = np.asarray(q, dtype=float) * self.weights
        dt = None if self._last_t_s is None else t_s - self._last_t_s
        if dt == 0.0:
            return None  # the same sample again
        if dt is not None and dt < 0.0:  # the wall clock stepped back: start over
            self.reset()
            self.restarts += 1
            dt = None
        self._last_t_s = t_s
        if self.filter is not None:
            if dt is None or dt > FILTER_RESET_S:
                self.restarts += dt is not None
                self.filter.reset()
            z = self.filter(z, max(dt, FILTER_MIN_DT_S) if dt is not None else 0.0)
        if self._drawn is None or displacement_bound_m(z - self._drawn) >= self.visible_m:
            self._drawn = z
            return z / self.weights
        return None
