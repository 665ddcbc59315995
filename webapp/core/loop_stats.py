"""Timing statistics of the control loop: per-step compute, start lateness and mocap → command
latency over a window, and the counters (steps, misses, errors, holds) the API and
`sopra bench` report."""

from __future__ import annotations

import itertools
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from webapp.core.scheduling import NOT_ASKED


@dataclass
class LoopStats:
    """Step timing kept for the API and `sopra bench` (last `window` steps + counters)."""

    window: int = 20000

    def __post_init__(self) -> None:
        self.scheduling = "not running"
        """How the loop's thread is scheduled (set by `ControlLoop.run`)."""
        self.link_scheduling = NOT_ASKED
        """How the link's Zenoh threads were started (set by whoever opened the link)."""
        self.reset()

    def reset(self) -> None:
        """Forget the timings and counters (measure from now)."""
        self.compute_us: deque[float] = deque(maxlen=self.window)
        self.step_us: deque[float] = deque(maxlen=self.window)
        """Per step run, the part of `compute_us` that `sopra bench` times as the isolated
        control step, estimate + controller step [µs]; NaN for a step that did not take a
        fresh frame and run the controller. The rest of a tick is the wire in and out,
        faults and telemetry."""
        self.lateness_us: deque[float] = deque(maxlen=self.window)
        self.latency_us: deque[float] = deque(maxlen=self.window)
        self.steps = 0
        self.misses = 0
        self.step_errors = 0
        """Steps that raised (`ControlLoop.guarded_step`): each one vented and latched."""
        self.stale_holds = 0
        """Times the loop began holding the last pressures for want of fresh mocap."""
        self.miss_events: deque[tuple[int, int]] = deque(maxlen=self.window)
        """(clock_ns at the late step's end, ticks missed there) of recent misses."""

    def count(self, end_ns: int, missed: int) -> None:
        """One step that ended at `end_ns` with `missed` ticks (`next_tick_after`): skipped
        ticks count as steps and as misses."""
        self.steps += max(1, missed)
        if missed:
            self.misses += missed
            self.miss_events.append((end_ns, missed))

    def copy(self) -> LoopStats:
        """A detached copy (the windows copied), to summarize off the loop's thread."""
        out = LoopStats(self.window)
        out.scheduling, out.link_scheduling = self.scheduling, self.link_scheduling
        out.steps, out.misses, out.step_errors = self.steps, self.misses, self.step_errors
        out.stale_holds = self.stale_holds
        for name in ("compute_us", "step_us", "lateness_us", "latency_us", "miss_events"):
            getattr(out, name).extend(getattr(self, name))
        return out

    def timing(self, last: int) -> dict[str, Any]:
        """Compute and start-lateness percentiles [µs] of the last `last` steps run (fewer
        while the window holds fewer): a phase's own figures, where `summary` gives the
        whole window's. Each step run has one sample of each (mocap → command has one only
        per fresh frame, so it is not here); `step_us` has the steps among them that took a
        fresh frame and ran the controller."""
        if last < 1:
            raise ValueError(f"last must be at least 1 step, got {last}")
        last = min(last, self.window)  # any int may come from a query string
        compute = _newest(self.compute_us, last)
        lateness = _newest(self.lateness_us, last)
        step = _newest(self.step_us, last)
        return {
            "steps_run": len(compute),
            "compute_us": _percentiles(compute),
            "step_us": _percentiles(step),
            "lateness_us": _percentiles(lateness),
        }

    def summary(self) -> dict[str, Any]:
        return {
            "scheduling": self.scheduling,
            "link_scheduling": self.link_scheduling,
            "steps": self.steps,
            "misses": self.misses,
            "step_errors": self.step_errors,
            "stale_holds": self.stale_holds,
            "deadline_miss_fraction": self.misses / self.steps if self.steps else 0.0,
            "compute_us": _percentiles(self.compute_us),
            "step_us": _percentiles(self.step_us),
            "lateness_us": _percentiles(self.lateness_us),
            "mocap_to_command_us": _percentiles(self.latency_us),
        }


def _newest(window: deque[float], last: int) -> list[float]:
    """The newest `last` samples of a window the loop's thread appends to meanwhile.

    Read from the end, they cost what they hold (~2 µs for 200 of 20 000). But the reversed
    iterator is made in one call and read in the next, and an append in between (the GIL
    passes to the loop's thread) makes the read raise. Then read again; after a few such
    misses, read the whole window in one C call, which no append can enter (0.1–0.15 ms with
    the GIL held, for 20 000)."""
    for _attempt in range(NEWEST_ATTEMPTS):
        try:
            return list(itertools.islice(reversed(window), last))
        except RuntimeError:  # deque mutated during iteration
            continue
    return list(reversed(deque(window, maxlen=last)))  # a copy of its own: newest first too


NEWEST_ATTEMPTS = 3
"""Cheap reads of a window's end before one whole read (`_newest`)."""


def _percentiles(values: Iterable[float]) -> dict[str, float | None]:
    """p50, p99 and max of the finite `values` (None each when there are none)."""
    arr = np.fromiter(values, float)
    arr = arr[np.isfinite(arr)]
    if not arr.size:
        return {"p50": None, "p99": None, "max": None}
    return {
        "p50": float(np.percentile(arr, 50)),
        "p99": float(np.percentile(arr, 99)),
        "max": float(arr.max()),
    }
