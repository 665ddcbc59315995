"""Capture times from QTM's stamps: transport jitter removed, never after the arrival."""

from __future__ import annotations

import numpy as np

from hw.qualisys.capture_clock import CaptureClock

OFFSET_NS = 1_700_000_000_000_000_000  # QTM's clock starts at 0; the host's is wall time


def test_jitter_of_the_transport_does_not_reach_the_capture_times() -> None:
    """Frames every 5 ms delayed by 1–20 ms at random: mapped times are 5 ms apart within
    the smallest delay's error, and no later than their arrival."""
    rng = np.random.default_rng(0)
    clock = CaptureClock()
    stamps_us = np.arange(2000) * 5000
    delays_ns = rng.uniform(1e6, 20e6, stamps_us.size).astype(np.int64)
    arrivals = OFFSET_NS + stamps_us * 1000 + delays_ns
    mapped = np.array(
        [clock.host_ns(int(s), int(a)) for s, a in zip(stamps_us, arrivals, strict=True)]
    )
    assert np.all(mapped <= arrivals)
    steps = np.diff(mapped[50:])  # once the window holds a short delay
    assert np.all(np.abs(steps - 5_000_000) < 200_000)
    assert np.std(np.diff(arrivals)) > 4e6  # what the arrival stamps would have carried


def test_a_stamp_going_back_resets_the_offset() -> None:
    """QTM restarting its clock (a new measurement) starts over instead of mapping into the past."""
    clock = CaptureClock()
    for i in range(10):
        clock.host_ns(1_000_000 + i * 5000, OFFSET_NS + 1_000_000_000 + i * 5_000_000)
    t = clock.host_ns(0, OFFSET_NS + 2_000_000_000)
    assert t == OFFSET_NS + 2_000_000_000  # the first frame after a reset: its arrival


def test_the_window_follows_a_longer_delay() -> None:
    """Once the short delays leave the window, a uniformly longer delay is the new minimum."""
    clock = CaptureClock(window=10)
    for i in range(10):
        clock.host_ns(i * 5000, OFFSET_NS + i * 5_000_000 + 1_000_000)
    for i in range(10, 30):
        t = clock.host_ns(i * 5000, OFFSET_NS + i * 5_000_000 + 3_000_000)
    assert t == OFFSET_NS + 29 * 5_000_000 + 3_000_000
