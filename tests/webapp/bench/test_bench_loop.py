"""The loop bench's machine floor: the bare ticking process and the coincidence count; the
control step paced by a sleep or by a busy wait."""

from __future__ import annotations

import os
import threading
import time

import pytest

from control.model import load_robot
from webapp.bench.loop import bare_ticks, bench_control_step, covered_fraction, misses_beside


def test_misses_beside_counts_ticks_of_events_near_a_floor_miss() -> None:
    ms = 1_000_000
    events = [(100 * ms, 3), (200 * ms, 1), (305 * ms, 2)]
    floor = [98 * ms, 312 * ms, 500 * ms]
    # 100 ms is 2 ms from a floor miss, 305 ms is 7 ms from one, 200 ms is far from all.
    assert misses_beside(events, floor, 10 * ms) == 3 + 2
    assert misses_beside(events, floor, 5 * ms) == 3
    assert misses_beside(events, [], 10 * ms) == 0
    assert misses_beside([], floor, 10 * ms) == 0


def test_bare_ticks_ticks_at_the_rate_and_reports_its_misses() -> None:
    calls: list[str] = []
    result = bare_ticks(200.0, 0.5, realtime=False, ready=lambda: calls.append("ready"))
    assert calls == ["ready"]
    # 0.5 s at 200 Hz = 100 ticks; a late last wake-up may add the ticks it skipped.
    assert 100 <= result["steps"] <= 100 + result["misses"]
    events = result["miss_events"]
    assert sum(ticks for _, ticks in events) == result["misses"] <= result["steps"]
    assert all(ticks >= 1 for _, ticks in events)
    assert result["scheduling"].startswith("SCHED_OTHER")
    assert result["worst_lateness_us"] >= 0.0


def test_bare_ticks_at_the_loop_s_priority_only_while_ticking() -> None:
    """Real-time, the floor ticks under SCHED_FIFO (when permitted) and is back to normal
    scheduling when it returns: a floor process that ended at the loop's priority starved
    what ran below it on its CPU for tens of ms (it held the arm once per bench phase)."""
    seen: list[int] = []

    def body() -> dict[str, object]:
        ready = lambda: seen.append(os.sched_getscheduler(0))  # noqa: E731
        result = bare_ticks(200.0, 0.1, realtime=True, ready=ready)
        seen.append(os.sched_getscheduler(0))
        return result

    out: list[dict[str, object]] = []
    worker = threading.Thread(target=lambda: out.append(body()))
    worker.start()
    worker.join(10)
    (result,) = out
    ticking, after = seen
    if str(result["scheduling"]).startswith("SCHED_FIFO"):
        assert ticking & ~os.SCHED_RESET_ON_FORK == os.SCHED_FIFO
    assert after == os.SCHED_OTHER


def test_covered_fraction_merges_overlapping_windows() -> None:
    ms = 1_000_000
    # Windows ±10 ms around 100, 105 (overlapping: 90–115) and 500 ms (490–510) of 1 s.
    assert covered_fraction([105 * ms, 100 * ms, 500 * ms], 10 * ms, 1000 * ms) == (
        pytest.approx((25 + 20) / 1000)
    )
    assert covered_fraction([], 10 * ms, 1000 * ms) == 0.0
    assert covered_fraction([t * ms for t in range(0, 1000, 5)], 10 * ms, 1000 * ms) == 1.0


def test_a_paced_step_sleeps_or_spins_between_steps() -> None:
    """One step per period either way; the busy wait keeps the thread on the CPU in between,
    the sleep leaves it idle. Both make the same frames and run the same steps, so the
    busy wait's extra CPU time is its spinning: a good part of the paced time even when
    other processes take shares of the CPU (normal scheduling)."""
    robot = load_robot()
    steps, period_s = 200, 0.004
    cpu_s = {}
    for busy_wait in (False, True):
        cpu0 = time.process_time()
        bench_control_step(robot, steps, period_s, busy_wait=busy_wait)
        cpu_s[busy_wait] = time.process_time() - cpu0
    assert cpu_s[True] - cpu_s[False] > 0.1 * steps * period_s


def test_a_busy_wait_needs_a_period_and_normal_scheduling() -> None:
    robot = load_robot()
    with pytest.raises(ValueError, match="busy_wait"):
        bench_control_step(robot, 10, None, busy_wait=True)
    with pytest.raises(ValueError, match="busy_wait"):
        bench_control_step(robot, 10, 0.004, realtime=True, busy_wait=True)
