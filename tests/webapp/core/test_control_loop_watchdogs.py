"""Control loop watchdogs and step guard, stepped by hand against a fake link: stale and frozen
mocap, the safe latch, re-arm, valve-bridge loss, the tick rule, errors in a step."""

from __future__ import annotations

import math
import sys
import threading
from collections import deque
from collections.abc import Iterator

import numpy as np
import pytest

from control.controller import Controller, Reference
from control.description import RobotDescription, load_description
from control.estimator import Estimator
from control.model import Robot
from hw.keys import Keys
from hw.link import age_s
from hw.messages import (
    MocapBody,
    MocapFrame,
    TelemetryState,
    ValveCommand,
    ValveState,
    validate_telemetry_state,
    validate_valve_command,
)
from hw.sim.config import PlantConfig
from hw.sim.mocap import MocapSynth
from hw.sim.plant import SimPlant
from webapp.core.control_loop import (
    STEP_FAILED,
    VALVE_BRIDGE_SILENT,
    VALVE_STATE_SILENT_S,
    ControlLoop,
    next_tick_after,
)
from webapp.core.fault_episodes import EPISODE_GAP_S
from webapp.core.loop_stats import LoopStats, _newest
from webapp.core.runtime import VALVES_LOST, Runtime, ServeSettings

KEYS = Keys()
N = 8
RATE_HZ = 200.0
PERIOD_S = 1.0 / RATE_HZ


@pytest.fixture(scope="module")
def description() -> RobotDescription:
    return load_description()


# --- watchdogs, stepped by hand against a fake link -------------------------------------------


class FakeLink:
    """The parts of `Link` the loop uses; frames are delivered by the test."""

    def __init__(self) -> None:
        self.latest_mocap: tuple[MocapFrame, int] | None = None
        self.latest_valve_state: tuple[ValveState, int] | None = None
        self.valves_alive = True
        # When the bridge's token appeared: unknown (None) unless a test sets it, so the
        # silence check counts only from valve states here, and tests without them see none.
        self.valves_alive_since_ns: int | None = None
        self.mocap_alive = True
        self.is_open = False  # events are not published
        self.commands: list[ValveCommand] = []
        self.telemetry: list[TelemetryState] = []

    def deliver(self, frame: MocapFrame, arrival_ns: int) -> None:
        self.latest_mocap = (frame, arrival_ns)

    def mocap_age_s(self, now_ns: int | None = None) -> float | None:
        if self.latest_mocap is None or now_ns is None:
            return None
        return (now_ns - self.latest_mocap[1]) * 1e-9

    def publish_valve_command(self, cmd: ValveCommand) -> None:
        validate_valve_command(cmd, N)  # as `Link` does: raises, nothing sent
        self.commands.append(cmd)

    def publish_telemetry(self, state: TelemetryState) -> None:
        validate_telemetry_state(state, N)
        self.telemetry.append(state)


class Stepper:
    """A ControlLoop on a fake clock: `tick()` advances 5 ms, optionally delivering a frame."""

    def __init__(self, description: RobotDescription) -> None:
        plant = SimPlant(description, PlantConfig.exact())
        synth = MocapSynth(plant, plant.config, np.random.default_rng(0))
        synth.capture(0)
        self.bodies = synth.due(0)[0].bodies
        self.now_ns = 10**12
        self.frame_seq = 0
        self.link = FakeLink()
        self.loop = ControlLoop(
            Controller(Robot(description)),
            Estimator(description, rate_hz=RATE_HZ),
            self.link,  # type: ignore[arg-type]
            rate_hz=RATE_HZ,
            clock_ns=lambda: self.now_ns,
        )
        self.refs: list[Reference] = []
        step = self.loop.controller.step

        def spy(q: object, q_dot: object, ref: Reference, *args: object, **kw: object) -> object:
            self.refs.append(ref)
            return step(q, q_dot, ref, *args, **kw)  # type: ignore[arg-type]

        self.loop.controller.step = spy  # type: ignore[method-assign]

    def frame(self, offset_m: float = 0.0, repeat: bool = False) -> None:
        """Deliver a new frame now (or the last one again, same seq, if `repeat`)."""
        if not repeat:
            self.frame_seq += 1
        bodies = [
            MocapBody(
                name=b.name,
                position_m=[b.position_m[0] + offset_m, *b.position_m[1:]],
                wxyz=b.wxyz,
                valid=True,
            )
            for b in self.bodies
        ]
        frame = MocapFrame(seq=self.frame_seq, t_ns=self.frame_seq * 5_000_000, bodies=bodies)
        self.link.deliver(frame, self.now_ns)

    def tick(self, frame: bool = True, n: int = 1, **kw: object) -> None:
        for _ in range(n):
            self.now_ns += 5_000_000
            if frame:
                self.frame(**kw)  # type: ignore[arg-type]
            self.loop.step(self.now_ns)

    def guarded_tick(self) -> None:
        """5 ms on, a new frame, and a step through `guarded_step` (as the loop runs it)."""
        self.now_ns += 5_000_000
        self.frame()
        self.loop.guarded_step(self.now_ns)

    @property
    def pressures(self) -> list[float]:
        return self.link.commands[-1].pressure_pa


def injected_error(*args: object, **kw: object) -> object:
    """Stands in for a controller or estimator method with a bug."""
    raise ValueError("injected")


@pytest.fixture
def stepper(description: RobotDescription) -> Stepper:
    s = Stepper(description)
    s.tick(n=40)  # 200 ms of frames at 200 Hz: estimate, period measured, holding
    assert s.loop.mode == "holding" and s.loop.faults == []
    return s


def test_one_dropped_frame_is_not_stale(stepper: Stepper) -> None:
    """A gap of 2 frame periods (one frame lost) raises no fault; the controller runs on."""
    calls = len(stepper.refs)
    stepper.tick(frame=False)
    stepper.tick(n=3)
    assert stepper.loop.fault_log == deque()
    assert len(stepper.refs) == calls + 4


def test_stale_mocap_holds_the_last_pressures_and_clears(stepper: Stepper) -> None:
    """No fresh frame for > 3 periods: the last commanded pressures are repeated, the
    controller does not run, mode stays 'holding' with a fault; fresh frames clear it."""
    held = stepper.pressures
    calls = len(stepper.refs)
    stepper.tick(frame=False, n=2)  # 10 ms: 2 periods
    assert stepper.loop.faults == []
    stepper.tick(frame=False, n=6)  # 40 ms
    assert len(stepper.refs) == calls + 2
    assert stepper.loop.mode == "holding"
    assert stepper.loop.faults == ["mocap stale 40 ms: holding pressures"]
    assert stepper.pressures == held
    assert [c.pressure_pa for c in stepper.link.commands[-5:]] == [held] * 5
    stepper.tick()
    assert stepper.loop.faults == [] and stepper.loop.mode == "holding"
    assert len(stepper.refs) == calls + 3
    log = [(text, raised) for _, text, raised in stepper.loop.fault_log]
    assert log == [
        ("mocap stale 15 ms: holding pressures", True),
        ("mocap stale 40 ms: holding pressures", False),
    ]


def test_frozen_frames_count_as_stale(stepper: Stepper) -> None:
    """The same frame (same seq) arriving again and again is not fresh: hold, then safe."""
    stepper.tick(n=8, repeat=True)  # 40 ms of repeats
    assert stepper.loop.faults == ["mocap stale 40 ms: holding pressures"]
    stepper.tick(n=100, repeat=True)
    assert stepper.loop.mode == "safe"


def test_stale_over_500_ms_latches_the_safe_state(stepper: Stepper) -> None:
    """> 500 ms without fresh mocap: all channels vented and a latched fault that stays when
    frames come back, until the latch is cleared."""
    stepper.tick(frame=False, n=100)  # 500 ms: holding still
    assert stepper.loop.mode == "holding" and any(p > 0 for p in stepper.pressures)
    stepper.tick(frame=False)
    assert stepper.loop.mode == "safe"
    assert stepper.pressures == [0.0] * 8
    fault = "mocap stale 505 ms: vented, latched until POST /api/reset"
    assert stepper.loop.faults == [fault]
    calls = len(stepper.refs)
    stepper.tick(n=40)  # frames are back: still latched, still vented
    assert stepper.loop.mode == "safe" and stepper.loop.faults == [fault]
    assert stepper.pressures == [0.0] * 8
    assert len(stepper.refs) == calls
    assert stepper.loop.clear_latched() == [fault]
    stepper.tick()
    assert stepper.loop.mode == "holding" and stepper.loop.faults == []


def runtime_of(stepper: Stepper, description: RobotDescription) -> Runtime:
    """A Runtime (not started: no Zenoh) around the stepper's loop."""
    runtime = Runtime(ServeSettings(), description)
    runtime.control = stepper.loop
    runtime.link = stepper.link  # type: ignore[assignment]
    return runtime


def test_rearm_holds_the_measured_pose_not_the_old_target(
    stepper: Stepper, description: RobotDescription
) -> None:
    """After a latched fault, reset's first command is the controller holding the pose
    measured now (the arm sagged 3 cm meanwhile), not a move toward the old target."""
    runtime = runtime_of(stepper, description)
    old_target = stepper.loop.estimator.estimate.p_world_tip + np.array([0.0, 0.0, 0.03])
    stepper.loop.set_target(old_target)
    stepper.tick(frame=False, n=110)
    assert stepper.loop.mode == "safe" and stepper.loop.latched
    stepper.tick(n=20, offset_m=0.03)  # frames back, the arm elsewhere: still vented
    assert stepper.pressures == [0.0] * 8
    calls = len(stepper.refs)
    assert runtime.reset()
    assert stepper.loop.latched == [] and not stepper.loop.estop
    tip = stepper.loop.estimator.estimate.p_world_tip
    stepper.loop.step(stepper.now_ns + 1_000_000)  # the next step, before any new frame
    assert len(stepper.refs) == calls + 1
    first = stepper.refs[-1]
    np.testing.assert_array_equal(first.position_m, tip)
    assert np.allclose(first.velocity_m_s, 0.0) and np.allclose(first.acceleration_m_s2, 0.0)
    np.testing.assert_array_equal(stepper.loop.target_m, tip)
    assert np.linalg.norm(tip - old_target) > 0.03
    assert stepper.loop.mode == "holding" and any(p > 0 for p in stepper.pressures)
    assert any("re-armed" in ev.detail for ev in runtime.events)


def test_reset_is_refused_without_fresh_mocap(
    stepper: Stepper, description: RobotDescription
) -> None:
    """Re-arm needs live frames: with no estimate yet, mocap stale or the valve bridge gone
    reset refuses, says why, and leaves the latch in place."""
    fresh = Stepper(description)  # no frame yet: no estimate
    assert not runtime_of(fresh, description).reset()
    assert runtime_of(fresh, description).rearm_blocker() == (
        "cannot re-arm: no mocap estimate of the arm yet (is the mocap bridge running? see "
        "GET /api/health)"
    )
    runtime = runtime_of(stepper, description)
    stepper.tick(frame=False, n=110)
    assert not runtime.reset()
    assert (runtime.rearm_blocker() or "").startswith("cannot re-arm: mocap is stale (newest")
    assert stepper.loop.latched and stepper.loop.mode == "safe"
    stepper.tick(n=5, repeat=True)  # frozen frames are not live either
    assert not runtime.reset()
    stepper.tick(n=5)
    stepper.link.valves_alive = False
    assert not runtime.reset()
    assert runtime.rearm_blocker() == (
        "cannot re-arm: the valve bridge is not connected (see GET /api/health)"
    )
    stepper.link.valves_alive = True
    # Fresh means taken within the hold time plus one period (a frame that arrived since the
    # last tick is not taken yet).
    limit_ns = round(stepper.loop.hold_after_s() * 1e9) + stepper.loop.period_ns
    stepper.now_ns += limit_ns + 1_000_000
    assert (runtime.rearm_blocker() or "").startswith("cannot re-arm: mocap is stale")
    stepper.now_ns -= 2_000_000
    assert runtime.rearm_blocker() is None
    assert runtime.reset()


def test_valve_bridge_loss_latches_the_safe_state(
    stepper: Stepper, description: RobotDescription
) -> None:
    """Valve bridge liveliness lost: safe state with a latched 'valve bridge lost' fault,
    kept when the bridge reappears, until reset."""
    runtime = runtime_of(stepper, description)
    runtime._on_alive("valves", False)
    stepper.tick()
    assert stepper.loop.mode == "safe" and stepper.pressures == [0.0] * 8
    assert stepper.loop.faults == [VALVES_LOST]
    assert VALVES_LOST.startswith("valve bridge lost")
    runtime._on_alive("valves", True)
    stepper.tick(n=5)
    assert stepper.loop.faults == [VALVES_LOST]
    assert runtime.reset()
    stepper.tick()
    assert stepper.loop.mode == "holding" and stepper.loop.faults == []


def test_mocap_to_command_latency_counts_each_fresh_frame_once(stepper: Stepper) -> None:
    """The latency is taken on the step that computed from a new frame; steps that reuse
    it (loop faster than mocap) or see it repeated (same seq) add no sample."""
    latency = stepper.loop.stats.latency_us
    n = len(latency)
    stepper.tick(frame=False)  # no new frame: the controller runs on the last one
    assert len(latency) == n
    stepper.tick(repeat=True)  # the same seq again
    assert len(latency) == n
    stepper.now_ns += 5_000_000
    stepper.frame()
    stepper.now_ns += 1_200_000  # the step runs 1.2 ms after the frame arrived
    stepper.loop.step(stepper.now_ns)
    assert len(latency) == n + 1
    assert latency[-1] == pytest.approx(1200.0)


def test_the_step_time_covers_estimate_and_controller_of_fresh_frames_only(
    stepper: Stepper,
) -> None:
    """`step_us`, one sample per step: the time from the step's start to the controller's
    end on a fresh frame (what `sopra bench` times as the isolated step), NaN where no fresh
    frame was taken or the controller did not run; the percentiles leave the NaNs out."""
    spy = stepper.loop.controller.step

    def slow_controller(*args: object, **kw: object) -> object:
        stepper.now_ns += 70_000  # the controller "takes" 70 µs of the fake clock
        return spy(*args, **kw)  # type: ignore[operator]

    stepper.loop.controller.step = slow_controller  # type: ignore[method-assign]
    step_us = stepper.loop.stats.step_us
    n = len(step_us)
    stepper.tick()  # fresh
    stepper.tick(frame=False)  # the controller runs on the last frame: not the isolated step
    stepper.tick(repeat=True)  # the same seq again: not fresh either
    assert list(step_us)[n:][0] == pytest.approx(70.0)
    assert [math.isnan(v) for v in list(step_us)[n:]] == [False, True, True]
    stepper.tick(frame=False, n=4)  # stale: the pressures held, no controller
    assert stepper.loop.faults[0].endswith("holding pressures")
    assert all(math.isnan(v) for v in list(step_us)[-4:])
    assert stepper.loop.stats.timing(7)["step_us"]["p50"] == pytest.approx(70.0)


def test_next_tick_after_counts_the_late_step_and_each_tick_it_ran_over() -> None:
    period = 2_000_000
    assert next_tick_after(0, 1_999_999, period) == (2_000_000, 0)
    assert next_tick_after(0, 2_000_000, period) == (2_000_000, 0)  # ends as the tick is due
    assert next_tick_after(0, 2_000_001, period) == (2_000_000, 1)
    assert next_tick_after(0, 6_500_000, period) == (6_000_000, 3)  # ran over ticks 2 and 4 ms


def test_loop_stats_count_and_copy() -> None:
    stats = LoopStats()
    stats.count(10, 0)
    stats.count(20, 3)
    stats.compute_us.append(5.0)
    assert (stats.steps, stats.misses, list(stats.miss_events)) == (4, 3, [(20, 3)])
    copy = stats.copy()
    stats.count(30, 1)
    stats.compute_us.append(6.0)
    assert (copy.steps, copy.misses, list(copy.compute_us)) == (4, 3, [5.0])
    assert copy.summary()["deadline_miss_fraction"] == 0.75


def test_loop_stats_timing_covers_the_newest_steps_only() -> None:
    """`timing(last)`: a phase's own percentiles (the newest `last` steps run), where the
    whole window's would mix in the phases before it; clipped to the window, never empty
    of meaning (None before any step), and `last` < 1 refused."""
    stats = LoopStats(window=100)
    assert stats.timing(10) == {
        "steps_run": 0,
        "compute_us": {"p50": None, "p99": None, "max": None},
        "step_us": {"p50": None, "p99": None, "max": None},
        "lateness_us": {"p50": None, "p99": None, "max": None},
    }
    for k in range(150):  # 50 fall out of the window; then a slower phase of 20 steps
        stats.compute_us.append(1000.0 if k >= 130 else 100.0)
        # a step sample on every other step (the others had no fresh frame): NaN
        stats.step_us.append(math.nan if k % 2 else (600.0 if k >= 130 else 60.0))
        stats.lateness_us.append(float(k))
    phase = stats.timing(20)
    assert phase["steps_run"] == 20
    assert phase["compute_us"] == {"p50": 1000.0, "p99": 1000.0, "max": 1000.0}
    assert phase["step_us"] == {"p50": 600.0, "p99": 600.0, "max": 600.0}
    assert stats.timing(1)["step_us"]["p50"] is None  # the newest step had none
    assert phase["lateness_us"]["p50"] == pytest.approx(139.5)
    assert stats.summary()["compute_us"]["p50"] == 100.0  # the window's: mostly before it
    whole = stats.timing(10**30)  # beyond any index: a query string may carry it
    assert whole["steps_run"] == 100 and whole["lateness_us"]["max"] == 149.0
    assert whole["compute_us"] == stats.summary()["compute_us"]
    with pytest.raises(ValueError, match="at least 1"):
        stats.timing(0)


def test_loop_stats_timing_reads_while_the_loop_appends() -> None:
    """`timing` runs on a worker thread while the loop's thread appends to the same windows:
    it must never see a window change under it (an iterator made in one call and read in
    the next raised "deque mutated during iteration" here within 1 500 reads, five times of
    five, and in the served bench once)."""
    stats = LoopStats(window=1000)
    stop = threading.Event()

    def loop_thread() -> None:
        while not stop.is_set():
            stats.compute_us.append(1.0)
            stats.lateness_us.append(2.0)

    previous = sys.getswitchinterval()
    sys.setswitchinterval(1e-5)  # hand the GIL over often: many chances to land in between
    appender = threading.Thread(target=loop_thread)
    appender.start()
    try:
        for _ in range(3_000):
            assert stats.timing(500)["steps_run"] <= 500
    finally:
        stop.set()
        appender.join()
        sys.setswitchinterval(previous)
    assert stats.timing(500)["compute_us"]["p50"] == 1.0


def test_a_window_read_raced_every_time_is_read_whole() -> None:
    """When every read of a window's end meets an append (`reversed` raising as the loop's
    append makes it), `_newest` reads the whole window in one call: the same samples."""

    class AlwaysRaced(deque[float]):
        def __reversed__(self) -> Iterator[float]:
            raise RuntimeError("deque mutated during iteration")

    window = AlwaysRaced([1.0, 2.0, 3.0, 4.0], maxlen=10)
    assert _newest(window, 2) == [4.0, 3.0]
    assert _newest(deque([1.0, 2.0, 3.0, 4.0]), 2) == [4.0, 3.0]


def test_messages_stamped_after_the_step_began_are_age_zero(stepper: Stepper) -> None:
    """A frame or valve state stamped on a Zenoh thread after the step took its time (a race
    that made the telemetry's validation raise in `POST /api/estop`) is fresh: age 0, and
    the telemetry state passes the wire's validation."""
    now = stepper.now_ns
    stepper.frame()
    stepper.link.latest_mocap = (stepper.link.latest_mocap[0], now + 200_000)
    stepper.link.latest_valve_state = (
        ValveState(seq=1, t_ns=0, pressure_pa=[0.0] * N),
        now + 300_000,
    )
    stepper.loop.step(now)
    state = stepper.loop.telemetry(now)
    assert state.mocap_age_s == 0.0 and state.valve_state_age_s == 0.0
    validate_telemetry_state(state, N)
    assert age_s(now, now + 1) == 0.0 and age_s(now + 2_000_000, now) == pytest.approx(2e-3)


def test_guarded_step_turns_an_error_into_the_latched_safe_state(stepper: Stepper) -> None:
    """An exception in a step: counted, `STEP_FAILED` latched, a vented command published
    (the gripper left as it was), and steps after it stay safe until the latch is cleared."""
    stepper.loop.gripper_closed = True
    step = stepper.loop.controller.step

    stepper.loop.controller.step = injected_error  # type: ignore[method-assign]
    stepper.guarded_tick()
    assert stepper.loop.stats.step_errors == 1
    assert stepper.loop.stats.summary()["step_errors"] == 1
    assert stepper.loop.latched == [STEP_FAILED] and stepper.loop.mode == "safe"
    last = stepper.link.commands[-1]
    assert last.pressure_pa == [0.0] * N and last.gripper_closed
    assert last.seq == stepper.loop.seq
    stepper.loop.controller.step = step  # type: ignore[method-assign]
    stepper.tick(n=3)
    assert stepper.loop.mode == "safe" and stepper.loop.faults == [STEP_FAILED]
    assert stepper.pressures == [0.0] * N
    stepper.loop.clear_latched()
    stepper.tick()
    assert stepper.loop.mode == "holding" and any(p > 0 for p in stepper.pressures)


def test_a_step_failing_every_tick_is_shown_like_any_fault(stepper: Stepper) -> None:
    """The estimator raising on every frame: each tick vents (consecutive seq), the fault
    is raised once as an event, telemetry goes on at its rate, and the mode is safe."""
    events: list[tuple[str, bool]] = []
    stepper.loop.on_fault = lambda text, raised: events.append((text, raised))

    stepper.loop.estimator.update = injected_error  # type: ignore[method-assign]
    seq0, states0 = stepper.loop.seq, len(stepper.link.telemetry)
    for _ in range(40):
        stepper.guarded_tick()
    assert stepper.loop.stats.step_errors == 40
    sent = stepper.link.commands[-40:]
    assert [c.seq for c in sent] == list(range(seq0 + 1, seq0 + 41))
    assert all(c.pressure_pa == [0.0] * N for c in sent)
    assert events == [(STEP_FAILED, True)]
    states = stepper.link.telemetry[states0:]
    assert len(states) == 40 // stepper.loop.telemetry_every
    assert states[-1].mode == "safe" and states[-1].faults == [STEP_FAILED]


def test_a_command_refused_by_validation_leaves_no_seq_gap(stepper: Stepper) -> None:
    """A non-finite controller output is refused by the link's validation (nothing sent);
    the vent that follows takes the next seq, so the wire shows no lost command."""
    seq0 = stepper.loop.seq
    step = stepper.loop.controller.step

    def nan_output(*args: object, **kw: object) -> object:
        out = step(*args, **kw)  # type: ignore[arg-type]
        out.pressure_pa[0] = float("nan")
        return out

    stepper.loop.controller.step = nan_output  # type: ignore[method-assign]
    stepper.guarded_tick()
    assert stepper.link.commands[-1].seq == seq0 + 1 == stepper.loop.seq
    assert stepper.link.commands[-1].pressure_pa == [0.0] * N
    assert stepper.loop.latched == [STEP_FAILED]


def test_a_failed_step_during_an_estop_stays_estop(stepper: Stepper) -> None:
    stepper.loop.estop = True
    stepper.loop.estimator.update = injected_error  # type: ignore[method-assign]
    stepper.guarded_tick()
    assert stepper.loop.mode == "estop" and stepper.pressures == [0.0] * N


def test_faults_name_the_bridge_that_is_not_connected(stepper: Stepper) -> None:
    """While a bridge's liveliness is absent, `faults` names it; one raise and one clear each."""
    events: list[tuple[str, bool]] = []
    stepper.loop.on_fault = lambda text, raised: events.append((text, raised))
    stepper.tick(n=3)
    assert stepper.loop.faults == []
    stepper.link.mocap_alive = False
    stepper.tick(n=5)
    assert "mocap bridge not connected" in stepper.loop.faults
    stepper.link.valves_alive = False
    stepper.tick(n=5)
    assert {"mocap bridge not connected", "valve bridge not connected"} <= set(stepper.loop.faults)
    stepper.link.mocap_alive = stepper.link.valves_alive = True
    stepper.tick(n=5)
    assert stepper.loop.faults == []
    assert events == [("mocap bridge not connected", True), ("valve bridge not connected", True)]
    stepper.tick(n=round(EPISODE_GAP_S / 0.005) + 1)  # the episodes end a gap later
    assert sorted(text.split(" (for ")[0] for text, raised in events[2:] if not raised) == [
        "mocap bridge not connected",
        "valve bridge not connected",
    ]


def test_a_flickering_hold_is_one_episode_with_two_events(stepper: Stepper) -> None:
    """Stale mocap coming and going ten times within a second: one event when the holds
    begin, one when they have stayed away for EPISODE_GAP_S, with the count and length; the
    transition log keeps every one."""
    events: list[tuple[str, bool]] = []
    stepper.loop.on_fault = lambda text, raised: events.append((text, raised))
    for _ in range(10):
        stepper.tick(frame=False, n=5)  # 25 ms without a frame: holding
        stepper.tick(n=2)
    assert [raised for _, raised in events] == [True]
    assert events[0][0].startswith("mocap stale") and events[0][0].endswith("holding pressures")
    assert len(stepper.loop.fault_log) == 20
    assert stepper.loop.stats.stale_holds == 10
    stepper.tick(n=round(EPISODE_GAP_S / 0.005) - 2)
    assert len(events) == 1  # not yet a whole gap since the last hold
    stepper.tick(n=3)
    (text, raised) = events[1]
    assert not raised and text.startswith(events[0][0]) and text.endswith(", 10 times)")
    length_s = float(text.split("(for ")[1].split(" s")[0])
    assert 0.3 < length_s < 0.4  # from the first hold to the end of the last


def test_the_valve_bridge_s_own_fault_is_shown_as_one_episode(stepper: Stepper) -> None:
    """A valve state whose `fault` says the bridge vented (its watchdog, a gap of commands):
    `faults` names it while the bridge reports it, the arm goes on holding, and the episode
    is one event raised and one cleared; a fault in a state the next one cleared before the
    step counts too; a lost bridge's last report is not shown."""
    events: list[tuple[str, bool]] = []
    stepper.loop.on_fault = lambda text, raised: events.append((text, raised))
    stepper.tick(n=3)

    def report(fault: str | None, n: int = 1) -> None:
        """`n` ticks, each with a valve state (as a bridge sends one every period)."""
        for _ in range(n):
            state = ValveState(seq=stepper.loop.seq, t_ns=0, pressure_pa=[0.0] * N, fault=fault)
            stepper.link.latest_valve_state = (state, stepper.now_ns)
            stepper.tick()

    report("command timeout: vented", n=3)
    assert stepper.loop.faults == ["valve bridge: command timeout: vented"]
    assert stepper.loop.mode == "holding"
    report(None, n=round(EPISODE_GAP_S / 0.005) + 1)
    assert stepper.loop.faults == []
    assert [(text.split(" (for ")[0], raised) for text, raised in events] == [
        ("valve bridge: command timeout: vented", True),
        ("valve bridge: command timeout: vented", False),
    ]
    report(None, n=round(EPISODE_GAP_S / 0.005) + 1)
    vented = ValveState(seq=1, t_ns=0, pressure_pa=[0.0] * N, fault="command timeout: vented")
    stepper.loop.saw_valve_state(vented)  # arrived between two steps, cleared by the newest
    report(None)
    assert stepper.loop.faults == ["valve bridge: command timeout: vented"]
    report(None)
    assert stepper.loop.faults == []
    state = ValveState(seq=1, t_ns=0, pressure_pa=[0.0] * N, fault="command timeout: vented")
    stepper.link.latest_valve_state = (state, stepper.now_ns)
    stepper.link.valves_alive = False
    stepper.tick()
    assert stepper.loop.faults == ["valve bridge not connected"]


def test_a_silent_valve_bridge_is_shown_while_silent_and_not_latched(
    stepper: Stepper, description: RobotDescription
) -> None:
    """A valve bridge whose token is up but which sends no valve state: after
    `VALVE_STATE_SILENT_S` (counted from its token's appearance, or from its newest state)
    `faults` names the silence, the arm goes on holding and commands go on, but a reset is
    refused; the episode is one event raised and one cleared once states come again; a
    bridge that is gone is shown as gone, not as silent."""
    runtime = runtime_of(stepper, description)
    events: list[tuple[str, bool]] = []
    stepper.loop.on_fault = lambda text, raised: events.append((text, raised))
    silent_ticks = round(VALVE_STATE_SILENT_S / PERIOD_S)
    stepper.link.valves_alive_since_ns = stepper.now_ns  # the bridge appears, sends nothing
    stepper.tick(n=silent_ticks)
    assert stepper.loop.faults == []  # exactly VALVE_STATE_SILENT_S: not yet
    sent = len(stepper.link.commands)
    stepper.tick(n=2)
    assert stepper.loop.faults == [f"{VALVE_BRIDGE_SILENT} 510 ms"]
    assert stepper.loop.mode == "holding" and not stepper.loop.latched
    assert len(stepper.link.commands) == sent + 2  # commands go on
    assert events == [(f"{VALVE_BRIDGE_SILENT} 505 ms", True)]
    assert not runtime.reset()
    assert runtime.rearm_blocker() == (
        "cannot re-arm: the valve bridge sends no valve state (newest 510 ms ago); re-arming "
        "needs a bridge that answers"
    )

    def report(n: int) -> None:
        for _ in range(n):
            state = ValveState(seq=stepper.loop.seq, t_ns=0, pressure_pa=[0.0] * N)
            stepper.link.latest_valve_state = (state, stepper.now_ns)
            stepper.tick()

    report(round(EPISODE_GAP_S / PERIOD_S) + 1)
    assert stepper.loop.faults == []
    assert [raised for _, raised in events] == [True, False]
    assert runtime.rearm_blocker() is None
    stepper.tick(n=silent_ticks)  # silent again: counted from the newest state, 5 ms before
    assert stepper.loop.faults == [f"{VALVE_BRIDGE_SILENT} 505 ms"]
    stepper.link.valves_alive = False
    stepper.tick()
    assert stepper.loop.faults == ["valve bridge not connected"]


def test_the_hold_reference_is_made_once_per_target(stepper: Stepper) -> None:
    """Holding a point, every step gets the one reference made for it; a new target (even
    at the same point) gets a new one, at the new point, from its first step."""
    here = stepper.loop.estimator.estimate.p_world_tip
    a, b = here + np.array([0.0, 0.0, 0.01]), here + np.array([0.01, 0.0, 0.0])
    stepper.loop.set_target(a)
    stepper.tick(n=3)
    first, *rest = stepper.refs[-3:]
    assert all(ref is first for ref in rest)
    np.testing.assert_array_equal(first.position_m, a)
    np.testing.assert_array_equal(first.velocity_m_s, np.zeros(3))
    stepper.loop.set_target(b)
    stepper.tick()
    np.testing.assert_array_equal(stepper.refs[-1].position_m, b)
    stepper.loop.set_target(b.copy())
    stepper.tick()
    assert stepper.refs[-1] is not stepper.refs[-2]
    np.testing.assert_array_equal(stepper.refs[-1].position_m, b)
