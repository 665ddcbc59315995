"""Capture times on the host's clock from QTM's own frame timestamps.

A frame's `t_ns` should say when it was captured: the estimator takes velocities over the
capture-time steps, and transport jitter (the bridge's asyncio loop, TCP, a busy machine)
must not enter them. QTM stamps each frame on its own clock [µs]; the host sees it later by
the transport delay d ≥ d_min. Over a sliding window, the smallest arrival − stamp is
d_min + the clock offset, so stamp + that minimum is the capture time shifted by d_min only
(constant), and never later than the arrival.
"""

from __future__ import annotations

from collections import deque

WINDOW = 400
"""Frames over which the smallest delay is taken (2 s at 200 Hz), so it follows a drifting
clock."""


class CaptureClock:
    """`host_ns(stamp_us, arrival_ns)`: the capture time of a frame on the host's clock [ns]."""

    def __init__(self, window: int = WINDOW) -> None:
        self.window = window
        self._delays: deque[tuple[int, int]] = deque()
        """(frame index, arrival − stamp [ns]), increasing in delay: the sliding minimum."""
        self._index = 0
        self._last_stamp_us: int | None = None

    def reset(self) -> None:
        """Forget the offset (a new connection, a new measurement)."""
        self._delays.clear()
        self._last_stamp_us = None

    def host_ns(self, stamp_us: int, arrival_ns: int) -> int:
        """Capture time [ns, host clock] of a frame QTM stamped `stamp_us` that arrived at
        `arrival_ns`; a stamp that goes backwards (QTM restarted its clock) resets."""
        if self._last_stamp_us is not None and stamp_us < self._last_stamp_us:
            self.reset()
        self._last_stamp_us = stamp_us
        delay = arrival_ns - stamp_us * 1000
        delays = self._delays
        while delays and delays[-1][1] >= delay:
            delays.pop()
        delays.append((self._index, delay))
        if delays[0][0] <= self._index - self.window:
            delays.popleft()
        self._index += 1
        return stamp_us * 1000 + delays[0][1]
