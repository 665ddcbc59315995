"""Control step and control loop figures for `sopra bench`.

`control_step_us`: estimator update + model + controller + allocation for one frame, in
process. `loop`: the real `ControlLoop` on asyncio against a `sopra bridge sim` process over
Zenoh, holding the tip, for a given time and rate; misses and timing as the loop counts them.
Beside it, in the same minute, the machine's own floor: a bare process that only sleeps to
the same ticks at the same priority and counts misses by the same rule (`bare_ticks`). On
these VMs even a lone SCHED_FIFO sleeper sometimes wakes 2–15 ms late.
"""

from __future__ import annotations

import asyncio
import bisect
import multiprocessing as mp
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from control.controller import Controller, Reference
from control.estimator import Estimator
from control.model import Robot
from hw.frames import frame_bodies
from hw.keys import Keys
from hw.link import Link
from hw.session import ZenohSettings
from hw.sim.config import PlantConfig
from hw.sim.mocap import MocapSynth
from hw.sim.plant import SimPlant
from webapp.bench.baseline import percentiles_us, pinocchio_update_calls
from webapp.core.bridges import free_port
from webapp.core.control_loop import ControlLoop, next_tick_after
from webapp.core.loop_stats import LoopStats
from webapp.core.scheduling import (
    CONTROL_PRIORITY,
    NOT_ASKED,
    raise_thread_priority,
    spawning_at,
)

FLOOR_START_S = 30.0
"""The bare ticking process must start (and, after its run, report) within this [s]."""
COINCIDENCE_NS = 10_000_000
"""A loop miss this close to a miss of the bare ticking process counts as the machine's [ns]."""


def bench_control_step(
    robot: Robot,
    steps: int = 3000,
    period_s: float | None = None,
    realtime: bool = False,
    with_baseline: bool = False,
    busy_wait: bool = False,
) -> dict[str, float]:
    """Per-step time of estimate + model + control + allocation [µs], on plant frames.

    period_s: None steps back to back (warm caches: the step's own cost); else one step per
    period on an absolute schedule, sleeping between, as the control loop runs (on these VMs
    a step after a 5 ms sleep takes 2–4× as long: cold caches, as cold after 5 ms of
    `busy_wait`; docs/architecture.md, "Control loop").
    realtime: run under the loop's SCHED_FIFO priority, if permitted (in a thread of its own).
    with_baseline: after each step, time the bare Pinocchio calls of its model update on the
    same state (`bare_pinocchio_p50`, `bare_pinocchio_p99`).
    busy_wait: with `period_s`, spin on the clock between steps instead of sleeping, so the
    CPU never idles: what a step costs a period after the last one without any wake-up.
    Not with `realtime` (the spin would hold a core at the loop's priority).
    """
    if busy_wait and (period_s is None or realtime):
        raise ValueError("busy_wait needs a period_s, and normal scheduling (realtime=False)")
    if realtime:
        out: list[dict[str, float] | BaseException] = []

        def work() -> None:
            try:
                out.append(_paced_steps_at_loop_priority(robot, steps, period_s, with_baseline))
            except BaseException as exc:  # raised again on the calling thread
                out.append(exc)

        worker = threading.Thread(target=work)
        worker.start()
        worker.join()
        if isinstance(out[0], BaseException):
            raise out[0]
        return out[0]
    return _control_steps(robot, steps, period_s, with_baseline, busy_wait)


def _paced_steps_at_loop_priority(
    robot: Robot, steps: int, period_s: float | None, with_baseline: bool
) -> dict[str, float]:
    _label, restore = raise_thread_priority(CONTROL_PRIORITY)
    try:  # never a busy wait (refused with realtime)
        return _control_steps(robot, steps, period_s, with_baseline, busy_wait=False)
    finally:
        restore()


def _control_steps(
    robot: Robot, steps: int, period_s: float | None, with_baseline: bool, busy_wait: bool
) -> dict[str, float]:
    plant = SimPlant(robot.description, PlantConfig())
    mocap = MocapSynth(plant, plant.config, np.random.default_rng(0))
    frames = []
    p = np.zeros(robot.n_channels)
    p[0], p[-1] = 20000.0, 150000.0
    plant.command(p, False)
    for k in range(steps):
        plant.step(5)
        mocap.capture(k * 5_000_000 + 1)
        frames.extend(mocap.due(k * 5_000_000 + 10_000_000))
    estimator = Estimator(robot.description)
    controller = Controller(robot)
    ref = Reference.hold(np.array([0.0, 0.0, -0.31]))
    samples, bare = [], []
    bare_calls = pinocchio_update_calls(robot)
    clock = time.perf_counter
    next_s = clock()
    for frame in frames:
        if period_s is not None:
            next_s += period_s
            if busy_wait:
                while clock() < next_s:
                    pass
            else:
                time.sleep(max(0.0, next_s - clock()))
        t0 = clock()
        est = estimator.update(frame.seq, frame.t_ns, frame_bodies(frame))
        if est is not None:
            controller.step(est.q, est.q_dot, ref, 0.005, p_world_tip=est.p_world_tip)
        samples.append(clock() - t0)
        if with_baseline and est is not None:
            chain = robot.chain_state(est.q, est.q_dot)
            t1 = clock()
            bare_calls(chain)
            bare.append(clock() - t1)
    out = percentiles_us(samples[100:])
    if with_baseline:
        out["bare_pinocchio_p50"], out["bare_pinocchio_p99"] = percentiles_us(bare[100:]).values()
    return out


def bare_ticks(
    rate_hz: float, seconds: float, realtime: bool, ready: Callable[[], None] = lambda: None
) -> dict[str, Any]:
    """Sleep to each tick of `rate_hz` for `seconds`, doing nothing else; misses counted as
    `ControlLoop` counts them (woke after the next tick was due, skipped ticks included).
    `ready()` is called just before the first tick. `miss_events`: (wake-up time [ns,
    monotonic], ticks missed there) of each late wake-up."""
    scheduling, restore = raise_thread_priority() if realtime else (NOT_ASKED, lambda: None)
    try:
        return _ticks_alone(rate_hz, seconds, scheduling, ready)
    finally:
        # Only the ticks at the loop's priority: the rest (reporting, the interpreter's exit
        # in a floor process) would starve whatever runs below it on that CPU for tens of ms.
        restore()


def _ticks_alone(
    rate_hz: float, seconds: float, scheduling: str, ready: Callable[[], None]
) -> dict[str, Any]:
    ready()
    period = round(1e9 / rate_hz)
    clock = time.monotonic_ns
    next_tick = clock() + period
    end_ns = next_tick + round(seconds * 1e9)
    stats = LoopStats()
    worst_ns = 0
    while next_tick < end_ns:
        remaining = next_tick - clock()
        if remaining > 0:
            time.sleep(remaining * 1e-9)
        woke = clock()
        worst_ns = max(worst_ns, woke - next_tick)
        next_tick, missed = next_tick_after(next_tick, woke, period)  # the loop's own rule
        stats.count(woke, missed)
    steps, misses = stats.steps, stats.misses
    return {
        "scheduling": scheduling,
        "steps": steps,
        "misses": misses,
        "deadline_miss_fraction": misses / steps if steps else 0.0,
        "worst_lateness_us": worst_ns / 1e3,
        "miss_events": list(stats.miss_events),
    }


def misses_beside(events: list[tuple[int, int]], floor_ns: list[int], window_ns: int) -> int:
    """Ticks missed in `events` (time, ticks) within `window_ns` of a miss in `floor_ns`."""
    floor = sorted(floor_ns)
    total = 0
    for at_ns, ticks in events:
        i = bisect.bisect_left(floor, at_ns - window_ns)
        if i < len(floor) and floor[i] <= at_ns + window_ns:
            total += ticks
    return total


def _bare_ticks_child(rate_hz: float, seconds: float, realtime: bool, out: Any) -> None:
    out.send(bare_ticks(rate_hz, seconds, realtime, ready=lambda: out.send("ready")))


class FloorProcess:
    """`bare_ticks` in its own (spawned) process: `await start()` returns once it ticks,
    `await result()` when its `seconds` are over; `close()` always (kills a stuck one)."""

    def __init__(self, rate_hz: float, seconds: float, realtime: bool) -> None:
        self.seconds = seconds
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_bare_ticks_child, args=(rate_hz, seconds, realtime, child))
        self._proc.start()
        child.close()  # the child's end lives in the child: its death is EOF here

    async def start(self) -> None:
        await self._receive(FLOOR_START_S)  # "ready"

    async def result(self) -> dict[str, Any]:
        result: dict[str, Any] = await self._receive(self.seconds + FLOOR_START_S)
        return result

    async def _receive(self, timeout_s: float) -> Any:
        def get() -> Any:
            if not self._conn.poll(timeout_s):
                raise RuntimeError(f"the bare ticking process sent nothing in {timeout_s:g} s")
            try:
                return self._conn.recv()
            except EOFError:
                raise RuntimeError("the bare ticking process died") from None

        return await asyncio.to_thread(get)

    def close(self) -> None:
        self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
        self._conn.close()


def floor_misses(events: list[tuple[int, int]], start_ns: int, end_ns: int) -> int:
    """Ticks missed by the floor process between two monotonic times [ns]."""
    return sum(ticks for at_ns, ticks in events if start_ns <= at_ns <= end_ns)


def covered_fraction(floor_ns: list[int], window_ns: int, span_ns: int) -> float:
    """Share of a run of `span_ns` within `window_ns` of some time in `floor_ns`: how many
    of the loop's misses `misses_beside` would count if they fell at random times."""
    covered, end = 0, None
    for t in sorted(floor_ns):
        lo, hi = t - window_ns, t + window_ns
        if end is not None and lo < end:
            lo = end  # overlaps the previous window: count only the new part
        covered += max(0, hi - lo)
        end = hi if end is None else max(end, hi)
    return min(1.0, covered / span_ns) if span_ns > 0 else 0.0


async def _run_loop(robot: Robot, rate_hz: float, seconds: float, realtime: bool) -> dict[str, Any]:
    loop = asyncio.get_running_loop()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys("benchloop")
    link = Link(ZenohSettings(listen=(endpoint,)), keys, robot.n_channels, loop)
    with spawning_at(enabled=realtime) as link_scheduling:  # as `sopra serve` opens it
        link.start()
    bridge = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "webapp.cli",
            "bridge",
            "sim",
            "--robot",
            keys.robot,
            "--zenoh-connect",
            endpoint,
        ],
        stderr=subprocess.DEVNULL,
    )
    floor: FloorProcess | None = None
    try:
        control = ControlLoop(
            Controller(robot),
            Estimator(robot.description),
            link,
            rate_hz=rate_hz,
            realtime=realtime,
            blocking_wait=True,  # as in `sopra serve`; this thread's other tasks only wait
        )
        task = asyncio.create_task(control.run())
        deadline = time.monotonic() + 20
        while control.estimator.estimate is None:
            if time.monotonic() > deadline or bridge.poll() is not None:
                raise RuntimeError("the simulated bridge sent no mocap frames")
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.5)
        floor = FloorProcess(rate_hz, seconds, realtime)
        await floor.start()
        control.stats.link_scheduling = link_scheduling
        control.stats.reset()  # measure from here: connected and holding
        t0 = time.monotonic()
        await asyncio.sleep(seconds)
        window_s = time.monotonic() - t0  # more than `seconds` when this thread woke late
        control.stop()
        await task
        summary = control.stats.summary()
        summary["window_s"] = window_s
        events = list(control.stats.miss_events)
        bare = await floor.result()
        # A stall of the machine delays both processes' wake-ups by the same amount, so their
        # misses land within a few ms of each other; the rest is the loop's own.
        floor_ns = [at_ns for at_ns, _ in bare.pop("miss_events")]
        shared = misses_beside(events, floor_ns, COINCIDENCE_NS)
        summary["misses_with_floor"] = shared
        chance = covered_fraction(floor_ns, COINCIDENCE_NS, round(seconds * 1e9))
        summary["misses_with_floor_by_chance"] = summary["misses"] * chance
        summary["own_miss_fraction"] = (summary["misses"] - shared) / max(summary["steps"], 1)
    finally:
        if floor is not None:
            floor.close()
        bridge.terminate()
        try:
            bridge.wait(5)
        except subprocess.TimeoutExpired:
            bridge.kill()
        link.close()
    return {"rate_hz": rate_hz, "seconds": seconds, **summary, "bare_ticks": bare}


def bench_loop(
    robot: Robot, rate_hz: float, seconds: float, realtime: bool = True
) -> dict[str, Any]:
    """Run the served control loop for `seconds` at `rate_hz` and return its statistics
    (`realtime`: the loop's thread asks for SCHED_FIFO, as in `sopra serve`)."""
    return asyncio.run(_run_loop(robot, rate_hz, seconds, realtime))
