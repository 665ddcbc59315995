"""The control loop (webapp/core/control_loop.py) on asyncio against a real Zenoh `Link` on loopback
(peer, multicast scouting off) and a real `sopra bridge sim` subprocess: the command stream,
the loop's timing statistics, its modes, and what it does when the bridge dies.

The test's process is the server (its Link listens on a free port; the bridge connects). A
third Zenoh session, the observer, connects to the server's endpoint and subscribes to
valves/cmd: a session connected directly to the publisher receives its samples. Figures
are printed (`pytest -s`)."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import os
import selectors
import signal
import socket
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh
from sopra_test_support import BridgeProcess, WakeCountingLoop

from control.controller import Controller
from control.description import RobotDescription, load_description
from control.estimator import Estimator
from control.model import Robot
from hw.keys import Keys
from hw.link import Link
from hw.messages import (
    ValveCommand,
    decode_valve_command,
)
from hw.session import ZenohSettings, open_session
from hw.sim.bridge import WATCHDOG_FAULT
from webapp.core.control_loop import (
    STEP_FAILED,
    VALVE_BRIDGE_SAYS,
    VALVE_BRIDGE_SILENT,
    VALVE_STATE_SILENT_S,
    ControlLoop,
)

KEYS = Keys()
N = 8
RATE_HZ = 200.0
PERIOD_S = 1.0 / RATE_HZ


# --- fixtures (as in tests/hw/sim/conftest.py) ------------------------------------------------


@pytest.fixture
def endpoint() -> str:
    """A loopback TCP endpoint on a port that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


@pytest.fixture
def spawn_bridge(tmp_path: Path) -> Iterator[Callable[..., BridgeProcess]]:
    """Start `sopra bridge sim ARGS…`; every bridge started is stopped after the test."""
    procs: list[BridgeProcess] = []

    def spawn(*args: str) -> BridgeProcess:
        procs.append(BridgeProcess(list(args), tmp_path / f"bridge{len(procs)}.stderr"))
        return procs[-1]

    try:
        yield spawn
    finally:
        for proc in reversed(procs):
            proc.stop()


@pytest.fixture(scope="module")
def description() -> RobotDescription:
    return load_description()


# --- the harness --------------------------------------------------------------------------------


class Observer:
    """A bare Zenoh session connected to the server, recording every valves/cmd it sees."""

    def __init__(self, endpoint: str) -> None:
        self.commands: list[tuple[ValveCommand, int]] = []
        self._lock = threading.Lock()
        self.session = open_session(ZenohSettings(connect=(endpoint,)))
        self.sub = self.session.declare_subscriber(KEYS.valves_cmd, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        cmd = decode_valve_command(sample.payload.to_bytes(), N)
        with self._lock:
            self.commands.append((cmd, time.monotonic_ns()))

    def snapshot(self) -> list[tuple[ValveCommand, int]]:
        with self._lock:
            return list(self.commands)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


@dataclass
class Step:
    t_ns: int
    mode: str
    seq: int
    faults: list[str]
    heard_ns: int | None = None
    """The later of the newest valve state's arrival and the valve token's appearance, as
    the step saw them [ns]."""


class RecordingLoop(ControlLoop):
    """The real loop; each step's start time, resulting mode and seq are kept for the test.

    `slow_at_step`: that step (by count) sleeps 3 periods after its work, once.
    `fail_at_step`: that step raises after its work, once (a bug in a step)."""

    steps_seen: list[Step]
    slow_at_step: int | None = None
    fail_at_step: int | None = None
    failed_after_seq = 0
    """The seq of the command the failing step had sent before it raised."""
    misses_before_slow: int | None = None

    misses_after_slow: int | None = None
    slow_s = 0.0
    """How long the slow step's sleep took [s]."""

    def step(self, now_ns: int) -> None:
        if self.misses_before_slow is not None and self.misses_after_slow is None:
            self.misses_after_slow = self.stats.misses  # the slow step's misses, booked
        super().step(now_ns)
        heard = [self.link.valves_alive_since_ns]
        if self.link.latest_valve_state is not None:
            heard.append(self.link.latest_valve_state[1])
        known = [t for t in heard if t is not None]
        self.steps_seen.append(
            Step(now_ns, self.mode, self.seq, list(self.faults), max(known) if known else None)
        )
        if self.slow_at_step is not None and self.stats.steps == self.slow_at_step:
            self.misses_before_slow = self.stats.misses
            t0 = time.monotonic()
            time.sleep(3 * self.period_ns * 1e-9)
            self.slow_s = time.monotonic() - t0
        if self.fail_at_step is not None and self.stats.steps >= self.fail_at_step:
            self.fail_at_step = None
            self.failed_after_seq = self.seq
            raise RuntimeError("injected: a bug in the step")


@dataclass
class Harness:
    link: Link
    loop: RecordingLoop
    observer: Observer
    bridges: list[BridgeProcess] = field(default_factory=list)

    def modes(self) -> list[str]:
        """Distinct consecutive modes the loop went through."""
        return [m for m, _ in itertools.groupby(s.mode for s in self.loop.steps_seen)]


async def wait_until(pred: Callable[[], bool], what: str, timeout_s: float) -> float:
    """Poll `pred` every 2 ms; return time.monotonic() when it first held."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.002)
    return time.monotonic()


@contextlib.asynccontextmanager
async def running_loop(
    endpoint: str, description: RobotDescription, slow_at_step: int | None = None
) -> AsyncIterator[Harness]:
    """Server Link listening on `endpoint`, observer connected to it, the loop running."""
    link = Link(ZenohSettings(listen=(endpoint,)), KEYS, N, asyncio.get_running_loop())
    link.start()
    observer = Observer(endpoint)
    robot = Robot(description)
    loop = RecordingLoop(
        Controller(robot), Estimator(description, rate_hz=RATE_HZ), link, rate_hz=RATE_HZ
    )
    loop.steps_seen = []
    loop.slow_at_step = slow_at_step
    loop.fail_at_step = None
    task = asyncio.create_task(loop.run())
    try:
        yield Harness(link, loop, observer)
    finally:
        loop.stop()
        await asyncio.wait_for(task, 2.0)
        observer.close()
        link.close()


async def start_bridge(h: Harness, spawn: Callable[..., BridgeProcess], endpoint: str) -> None:
    proc = spawn("--zenoh-connect", endpoint)
    h.bridges.append(proc)
    try:
        await wait_until(lambda: h.loop.mode == "holding", "the loop to hold", 15.0)
    except AssertionError:
        raise AssertionError(f"loop never held; bridge stderr:\n{proc.stderr()}") from None


# --- tests -------------------------------------------------------------------------------


def test_commands_have_consecutive_seq_and_stats_are_real(
    endpoint: str, spawn_bridge: Callable[..., BridgeProcess], description: RobotDescription
) -> None:
    """At 200 Hz for 2 s: the loop sends valves/cmd with seq +1 each and the observer gets
    them in order, all but 1 % at most of those 2 s (the command publisher drops rather than
    blocks the loop when Zenoh's queue is full: CongestionControl.DROP, seen in stalls of a
    loaded machine while the bridge process started, before the 2 s: 18 beside two CPU
    hogs, printed, not asserted); steps = rate × time (±10 %), compute time p50 > 0; the
    loop is 'safe' (vented) before frames, then 'holding'. Frames and valve states reach the
    loop at its ticks (`Link.poll`): they do not wake its thread."""

    async def main() -> None:
        async with running_loop(endpoint, description) as h:
            await wait_until(lambda: h.observer.snapshot(), "the first command", 5.0)
            await start_bridge(h, spawn_bridge, endpoint)
            await asyncio.sleep(0.2)
            n0, steps0, t0 = len(h.observer.snapshot()), h.loop.stats.steps, time.monotonic()
            loop = asyncio.get_running_loop()
            assert isinstance(loop, WakeCountingLoop)
            wakes0, received0 = len(loop.wakes), h.link.stats.received
            await asyncio.sleep(2.0)
            steps1, t1 = h.loop.stats.steps, time.monotonic()
            wakes, arrived = len(loop.wakes) - wakes0, h.link.stats.received - received0
            received = h.observer.snapshot()
            summary = h.loop.stats.summary()
            policy_running = os.sched_getscheduler(0)  # the loop runs on this thread
            modes = h.modes()
            safe_cmds = [s for s in h.loop.steps_seen if s.mode == "safe"]
            sent_seqs = [s.seq for s in h.loop.steps_seen]

        rate = (steps1 - steps0) / (t1 - t0)
        window = received[n0:]
        seqs = [c.seq for c, _ in received]
        gaps = [b - a for a, b in itertools.pairwise(seqs)]
        # the 2 s, from the last command before them
        window_seqs = seqs[max(0, n0 - 1) :]
        window_lost = sum(b - a - 1 for a, b in itertools.pairwise(window_seqs))
        print(
            f"\nloop {rate:.1f} Hz ({steps1 - steps0} steps in {t1 - t0:.2f} s), observer "
            f"{len(window)} commands; misses {summary['misses']} of {summary['steps']}; "
            f"compute p50 {summary['compute_us']['p50']:.0f} µs p99 "
            f"{summary['compute_us']['p99']:.0f} µs; lateness p99 "
            f"{summary['lateness_us']['p99']:.0f} µs; mocap→command p50 "
            f"{summary['mocap_to_command_us']['p50']:.0f} µs; lost on the wire before the 2 s "
            f"{sum(g - 1 for g in gaps) - window_lost}"
        )
        assert abs(rate / RATE_HZ - 1.0) <= 0.10
        assert sent_seqs == list(range(sent_seqs[0], sent_seqs[0] + len(sent_seqs)))
        assert min(gaps) == 1, f"out of order or repeated: {sorted(set(gaps))}"
        assert window_lost <= max(2, 0.01 * len(window)), f"{window_lost} lost on the wire in 2 s"
        # Every executed step published one command; skipped ticks count as misses instead.
        assert len(window) >= (steps1 - steps0) - summary["misses"] - 2
        assert summary["compute_us"]["p50"] > 0
        assert summary["mocap_to_command_us"]["p50"] > 0
        # ~600 messages in 2 s, each waking the loop unless it polls; a tick more than two
        # periods late (a stall on a loaded machine) lets the messages of the stall wake it
        assert arrived >= 300 and wakes < arrived // 2, (wakes, arrived)
        # The loop's thread runs under SCHED_FIFO while it ticks (or says why not), and gets
        # its normal policy back when the loop ends.
        if summary["scheduling"].startswith("SCHED_FIFO"):
            assert policy_running & ~os.SCHED_RESET_ON_FORK == os.SCHED_FIFO
        else:
            assert summary["scheduling"].startswith("SCHED_OTHER (SCHED_FIFO refused")
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
        assert modes == ["safe", "holding"], modes
        # Before the first estimate: safe, saying why (and which bridge has not appeared yet,
        # or that the bridge that has is vented until its first command, as it starts).
        assert safe_cmds and all(s.faults[0] == "no mocap estimate" for s in safe_cmds)
        allowed = {
            "valve bridge not connected",
            "mocap bridge not connected",
            VALVE_BRIDGE_SAYS + WATCHDOG_FAULT,
        }
        extra = [s.faults[1:] for s in safe_cmds if not set(s.faults[1:]) <= allowed]
        assert not extra, extra
        first_safe_seqs = {s.seq for s in safe_cmds}
        vented = [c for c, _ in received if c.seq in first_safe_seqs]
        assert vented and all(p == 0.0 for c in vented for p in c.pressure_pa)
        holding = [c for c, _ in window]
        assert all(c.pressure_pa[7] > 0.0 for c in holding)  # the PAMs carry the arm

    with asyncio.Runner(loop_factory=WakeCountingLoop) as runner:
        runner.run(main())


def test_a_slow_step_is_counted_in_misses(endpoint: str, description: RobotDescription) -> None:
    """A step that overruns by 3 periods adds 3 misses (itself and the 2 ticks it skipped;
    up to 2 more for a late start and its own work, and one per period the sleep overshot on
    a loaded machine); skipped ticks count as steps, so steps stay ≈ rate × time while the
    loop does not run them late to catch up."""

    async def main() -> None:
        async with running_loop(endpoint, description, slow_at_step=50) as h:
            t0 = time.monotonic()
            await wait_until(lambda: h.loop.stats.steps >= 200, "200 steps", 5.0)
            misses_after = h.loop.misses_after_slow
            slow_s = h.loop.slow_s
            elapsed = time.monotonic() - t0
            stats = h.loop.stats
            executed = len(h.loop.steps_seen)
            before = h.loop.misses_before_slow

        assert before is not None and misses_after is not None, "the slow step never ran"
        print(
            f"\nslow step: misses {before} → {misses_after}; total {stats.misses} in "
            f"{stats.steps} steps ({executed} executed) over {elapsed:.2f} s"
        )
        overshoot = max(0, math.ceil(slow_s / PERIOD_S) - 3)
        assert 3 <= misses_after - before <= 5 + overshoot
        assert stats.summary()["deadline_miss_fraction"] > 0
        assert abs(stats.steps / (elapsed * RATE_HZ) - 1.0) <= 0.10
        assert executed <= stats.steps - 2

    asyncio.run(main())


def test_killed_bridge_makes_the_loop_safe_and_vent(
    endpoint: str, spawn_bridge: Callable[..., BridgeProcess], description: RobotDescription
) -> None:
    """SIGKILL the bridge: within 0.6 s mocap is stale, the loop's mode is 'safe' with a
    'mocap stale' fault, and every command from then on has all pressures at 0 Pa."""

    async def main() -> None:
        async with running_loop(endpoint, description) as h:
            await start_bridge(h, spawn_bridge, endpoint)
            await asyncio.sleep(0.3)
            assert any(p > 0 for p in h.loop.last_command.pressure_pa)
            t_kill_ns = time.monotonic_ns()
            os.kill(h.bridges[0].proc.pid, signal.SIGKILL)
            await wait_until(lambda: h.loop.mode == "safe", "safe mode", 3.0)
            await asyncio.sleep(0.2)
            steps = list(h.loop.steps_seen)
            received = h.observer.snapshot()
            last = h.loop.last_command
            age = h.link.mocap_age_s()

        first_safe = next(s for s in steps if s.t_ns > t_kill_ns and s.mode == "safe")
        delay_s = (first_safe.t_ns - t_kill_ns) * 1e-9
        print(f"\nsafe {delay_s * 1e3:.0f} ms after SIGKILL; fault {first_safe.faults}")
        assert 0.4 <= delay_s <= 0.6
        assert first_safe.faults and first_safe.faults[0].startswith("mocap stale")
        later = [s for s in steps if s.t_ns >= first_safe.t_ns]
        assert all(s.mode == "safe" for s in later)
        safe_seqs = {s.seq for s in later}
        vented = [c for c, _ in received if c.seq in safe_seqs]
        assert len(vented) >= 0.8 * len(safe_seqs)  # the observer saw them
        assert all(p == 0.0 for c in vented for p in c.pressure_pa)
        assert all(p == 0.0 for p in last.pressure_pa)
        assert age is not None and age > 0.5

    asyncio.run(main())


def _silent(faults: list[str]) -> bool:
    return any(f.startswith(VALVE_BRIDGE_SILENT) for f in faults)


def test_a_stopped_bridge_is_shown_silent_until_it_runs_again(
    endpoint: str, spawn_bridge: Callable[..., BridgeProcess], description: RobotDescription
) -> None:
    """SIGSTOP the bridge (a hung process: its token stays up, nothing comes): every step
    from then until the fault clears names the silence exactly when more than
    VALVE_STATE_SILENT_S passed since the newest valve state it saw (so the first such step
    does, the one before does not); SIGCONT, and the fault goes once states come again."""

    async def main() -> None:
        async with running_loop(endpoint, description) as h:
            await start_bridge(h, spawn_bridge, endpoint)
            await asyncio.sleep(0.3)
            pid = h.bridges[0].proc.pid
            t_stop_ns = time.monotonic_ns()
            os.kill(pid, signal.SIGSTOP)
            try:
                await wait_until(lambda: _silent(h.loop.faults), "the silence fault", 5.0)
                alive_while_silent = h.link.valves_alive
            finally:
                os.kill(pid, signal.SIGCONT)
            await wait_until(lambda: not _silent(h.loop.faults), "the silence to end", 5.0)
            steps = list(h.loop.steps_seen)

        assert alive_while_silent  # the token was still up: silent, not gone
        after = [s for s in steps if s.t_ns > t_stop_ns]
        i = next(k for k, s in enumerate(after) if _silent(s.faults))
        assert i > 0  # the steps right after SIGSTOP were not silent yet
        end = next(k for k in range(i, len(after)) if not _silent(after[k].faults))
        first = after[i]
        assert first.heard_ns is not None
        print(
            f"\nsilence shown {(first.t_ns - first.heard_ns) * 1e-6:.0f} ms after the newest "
            f"valve state ({(first.t_ns - t_stop_ns) * 1e-6:.0f} ms after SIGSTOP), "
            f"{end - i} steps: {first.faults}"
        )
        for s in after[: end + 1]:
            assert s.heard_ns is not None
            silence_s = (s.t_ns - s.heard_ns) * 1e-9
            assert _silent(s.faults) == (silence_s > VALVE_STATE_SILENT_S), (silence_s, s)

    asyncio.run(main())


def test_a_step_that_raises_vents_and_the_loop_ticks_on(
    endpoint: str, spawn_bridge: Callable[..., BridgeProcess], description: RobotDescription
) -> None:
    """A step that raises (a bug) does not end `run()`: the command it leaves on the wire
    vents every channel, the fault is latched, and the loop keeps its rate until re-armed."""

    async def main() -> None:
        async with running_loop(endpoint, description) as h:
            await start_bridge(h, spawn_bridge, endpoint)
            sent: list[ValveCommand] = []
            h.loop.on_command = sent.append
            h.loop.fail_at_step = h.loop.stats.steps + 20
            await wait_until(lambda: h.loop.stats.step_errors == 1, "the failing step", 3.0)
            failed_seq = h.loop.failed_after_seq
            steps0 = h.loop.stats.steps
            await asyncio.sleep(0.5)
            steps1 = h.loop.stats.steps
            received = h.observer.snapshot()
            faults, mode = list(h.loop.faults), h.loop.mode
            h.loop.clear_latched()
            await wait_until(lambda: h.loop.mode == "holding", "holding after re-arm", 3.0)

        # The failing step's own command held the arm; the next one, sent by the guard, vents.
        # (Sent, as the loop published them: the wire may drop one of two commands sent back
        # to back, `CongestionControl.DROP`; every later one vents too.)
        held = next(c for c in sent if c.seq == failed_seq)
        assert any(p > 0 for p in held.pressure_pa)
        vent = next(c for c in sent if c.seq == failed_seq + 1)
        assert vent.pressure_pa == [0.0] * N
        after = [c for c, _ in received if c.seq > failed_seq]
        assert len(after) > 50 and all(p == 0.0 for c in after for p in c.pressure_pa)
        assert (steps1 - steps0) / (0.5 * RATE_HZ) > 0.8
        assert mode == "safe" and faults == [STEP_FAILED]

    asyncio.run(main())


class NotingSelector(selectors.EpollSelector):
    """A real selector that notes the timeout of each wait [s]."""

    def __init__(self) -> None:
        super().__init__()
        self.timeouts: list[float | None] = []  # list.append is atomic across threads

    def select(self, timeout: float | None = None) -> list:  # type: ignore[override]
        self.timeouts.append(timeout)
        return super().select(timeout)


def test_a_blocking_wait_sleeps_the_thread_and_runs_other_callbacks_every_tick(
    endpoint: str, description: RobotDescription
) -> None:
    """With `blocking_wait`, as `sopra serve` runs it on a thread of its own, the loop waits
    for its ticks in `time.sleep`, not in asyncio's selector: while it ticks, each selector
    call polls (timeout 0), one per tick. It still ticks at the rate, a callback posted from
    another thread runs after the next step (within three periods plus the longest lateness
    and step the loop measured in the same run), and `stop()` from another thread ends it."""
    selector = NotingSelector()
    started: dict[str, object] = {}
    ready = threading.Event()

    async def thread_main() -> None:
        link = Link(ZenohSettings(listen=(endpoint,)), KEYS, N, asyncio.get_running_loop())
        link.start()
        robot = Robot(description)
        control = ControlLoop(
            Controller(robot),
            Estimator(description, rate_hz=RATE_HZ),
            link,
            rate_hz=RATE_HZ,
            blocking_wait=True,
        )
        started.update(control=control, loop=asyncio.get_running_loop())
        ready.set()
        try:
            await control.run()
        finally:
            link.close()

    def run_thread() -> None:
        with asyncio.Runner(loop_factory=lambda: asyncio.SelectorEventLoop(selector)) as r:
            r.run(thread_main())

    thread = threading.Thread(target=run_thread, name="control", daemon=True)
    thread.start()
    assert ready.wait(10.0), "the loop's thread did not start"
    control = started["control"]
    loop = started["loop"]
    assert isinstance(control, ControlLoop) and isinstance(loop, asyncio.AbstractEventLoop)
    try:
        wait_for_steps = time.monotonic() + 10.0
        while control.stats.steps < 40:
            assert time.monotonic() < wait_for_steps, "the loop did not tick"
            time.sleep(0.01)
        # steps run (`stats.steps` also counts the ticks a late step skipped)
        ran0, selects0, t0 = len(control.stats.compute_us), len(selector.timeouts), time.monotonic()
        delays_s: list[float] = []
        for _ in range(50):
            posted = time.monotonic()
            loop.call_soon_threadsafe(lambda p=posted: delays_s.append(time.monotonic() - p))
            time.sleep(0.0137)  # not a multiple of the period: callbacks land all over a tick
        time.sleep(0.05)
        ran1, t1 = len(control.stats.compute_us), time.monotonic()
        window = selector.timeouts[selects0 : len(selector.timeouts)]
        summary = control.stats.summary()
    finally:
        control.stop()
        thread.join(5.0)
    assert not thread.is_alive(), "stop() did not end the loop"

    ran = ran1 - ran0
    rate = ran / (t1 - t0)
    bound_s = 3 * PERIOD_S + (summary["lateness_us"]["max"] + summary["compute_us"]["max"]) * 1e-6
    print(
        f"\nblocking wait: {rate:.1f} steps/s; {len(window)} selector calls for {ran} steps, "
        f"longest timeout {max(t or 0.0 for t in window) * 1e3:.2f} ms; callbacks "
        f"{len(delays_s)} of 50, delay p50 {sorted(delays_s)[len(delays_s) // 2] * 1e3:.2f} ms "
        f"max {max(delays_s) * 1e3:.2f} ms (bound {bound_s * 1e3:.1f} ms)"
    )
    assert abs(rate / RATE_HZ - 1.0) <= 0.10
    assert window and all(t == 0 for t in window), sorted(set(window), key=str)[-5:]
    assert ran - 2 <= len(window) <= ran + 2  # one poll after each step
    assert len(delays_s) == 50
    assert max(delays_s) <= bound_s
