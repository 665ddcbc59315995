"""The control loop: `ControlLoop` runs the controller at a fixed rate against a `Link`,
newest mocap estimate in, valve command out, with the mocap watchdogs (hold, then vent and
latch), the step guard, fault tracking and telemetry; `LoopStats` keeps its timing.

Why: docs/architecture.md, "Control loop".
"""

from __future__ import annotations

import asyncio
import logging
import math
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from control.controller import Controller, ControlOutput, Reference
from control.estimator import Estimator
from control.trajectories import Trajectory
from hw.frames import frame_bodies
from hw.link import Link, age_s
from hw.messages import VALVE_STATE_MIN_HZ, TelemetryState, ValveCommand, ValveState, as_floats
from webapp.core.fault_episodes import FaultTracker
from webapp.core.loop_stats import LoopStats
from webapp.core.scheduling import (
    NOT_ASKED,
    isolated_cpu,
    quick_gil_hand_over,
    raise_thread_priority,
)

Array = NDArray[np.float64]
SPIN_S = 0.0012
"""The last part of each wait is slept outside asyncio, for sub-ms tick accuracy [s]."""
DEFAULT_FRAME_PERIOD_S = 1.0 / 200.0
"""Mocap frame period assumed until enough frames arrived to measure it [s]."""
FRAME_PERIOD_WINDOW = 64
"""Recent frame intervals the period estimate takes the median of."""
MIN_INTERVALS = 8
LATCHED_SUFFIX = "vented, latched until POST /api/reset"
STEP_FAILED = f"internal error in the control step (see the server log): {LATCHED_SUFFIX}"
STEP_ERROR_LOG_S = 5.0
"""A step error is logged with its traceback at most this often [s]."""
VALVE_BRIDGE_SAYS = "valve bridge: "
"""Prefix of a fault the valve bridge reports of itself (`valve_bridge_fault`)."""
VALVE_STATE_SILENT_S = 25 / VALVE_STATE_MIN_HZ
"""A connected valve bridge that sent no valve state for longer than this (0.5 s: 25 periods
of the wire's slowest, beyond any stall a loaded machine showed) is shown as silent [s]."""
VALVE_BRIDGE_SILENT = "valve bridge silent: no valve state for"
"""Start of the fault a silent valve bridge raises (its token up, no `valves/state`)."""
_log = logging.getLogger(__name__)


def next_tick_after(tick_ns: int, end_ns: int, period_ns: int) -> tuple[int, int]:
    """The next tick to run after the step due at `tick_ns` ended at `end_ns`, and the ticks
    missed: 0 in time; else 1 for the late step plus every tick it ran over (those are
    skipped, not run late to catch up). The loop and the bench's bare ticker both count so."""
    tick_ns += period_ns
    if end_ns <= tick_ns:
        return tick_ns, 0
    skipped = (end_ns - tick_ns) // period_ns
    return tick_ns + skipped * period_ns, 1 + skipped


RATE_HZ_MIN, RATE_HZ_MAX = 1.0, 2000.0
"""Control rates the loop accepts [Hz]."""


def check_rate_hz(rate_hz: float) -> float:
    """`rate_hz` if the loop can run at it, else ValueError naming the bounds."""
    if not RATE_HZ_MIN <= rate_hz <= RATE_HZ_MAX:
        raise ValueError(
            f"control rate must be in [{RATE_HZ_MIN:g}, {RATE_HZ_MAX:g}] Hz, got {rate_hz:g}"
        )
    return rate_hz


class ControlLoop:
    """Runs `Controller` at `rate_hz` against a `Link`."""

    def __init__(
        self,
        controller: Controller,
        estimator: Estimator,
        link: Link,
        rate_hz: float = 200.0,
        telemetry_hz: float = 50.0,
        stale_safe_s: float = 0.5,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        hold_periods: float = 3.0,
        realtime: bool = True,
        blocking_wait: bool = False,
        cpu: int | None = None,
    ) -> None:
        check_rate_hz(rate_hz)
        self.controller = controller
        self.estimator = estimator
        self.link = link
        self.rate_hz = rate_hz
        self.period_ns = round(1e9 / rate_hz)
        self.telemetry_every = max(1, round(rate_hz / telemetry_hz))
        self.stale_safe_s = stale_safe_s
        """No fresh mocap for longer than this: safe state and a latched fault [s]."""
        self.hold_periods = hold_periods
        """No fresh mocap for more than this many frame periods: hold the last pressures."""
        self.clock_ns = clock_ns
        self.realtime = realtime
        """`run()` asks for SCHED_FIFO on its thread (see `webapp.core.scheduling`)."""
        self.blocking_wait = blocking_wait
        """Wait for each tick in `time.sleep`, blocking the asyncio loop: its other callbacks
        run once per tick, after the step. Cheaper than asyncio's timer; for a loop that has
        its thread to itself (docs/architecture.md, "Control loop")."""
        self.cpu = cpu
        """`run()` takes this CPU alone, idle CPUs kept polling (`isolated_cpu`); None: any."""
        self.stats = LoopStats()
        self.seq = 0
        self.gripper_closed = False
        self.estop = False
        self.mode = "safe"
        self.faults: list[str] = []
        self._hold: Reference | None = None
        """The reference that holds the target (`target_m`), made when the target is set."""
        self._vent = np.zeros(controller.robot.n_channels)
        self._vent.setflags(write=False)
        self._trajectory: tuple[Trajectory, int] | None = None
        self.last_output: ControlOutput | None = None
        self.last_command: ValveCommand | None = None
        self._last_seq_used = -1
        self._frame_arrival_ns = 0
        """Arrival of the newest fresh frame (new seq, taken by the estimator) [ns]."""
        self._intervals_ns: deque[float] = deque(maxlen=FRAME_PERIOD_WINDOW)
        self._period_s = DEFAULT_FRAME_PERIOD_S
        self._holding = False
        """The last step held the last pressures for want of fresh mocap."""
        self._valve_fault_seen: str | None = None
        """A fault in a valve state that arrived since the last step (`saw_valve_state`)."""
        self.latched: list[str] = []
        """Faults that keep the safe state until `clear_latched()` (POST /api/reset)."""
        self.fault_tracker = FaultTracker()
        self.fault_log = self.fault_tracker.log
        """Fault transitions: (clock_ns, fault text, True when raised / False when cleared)."""
        self._error_logged_ns: dict[str, int] = {}
        """When each kind of step error was last logged (`_log_error`) [ns]."""
        self._stop = asyncio.Event()
        self._run_loop: asyncio.AbstractEventLoop | None = None
        self.lock = threading.RLock()
        """Held by each step and each command: `sopra serve` runs the loop on its own thread,
        and commands arrive from the API's thread."""
        self.on_telemetry: Callable[[TelemetryState], None] | None = None
        """Called on the loop thread with each telemetry state published."""
        self.on_command: Callable[[ValveCommand], None] | None = None
        """Called on the loop thread with each valve command published (the recorder: it
        must only enqueue)."""

    # --- commands (call on the loop thread) ------------------------------------------------

    @property
    def on_fault(self) -> Callable[[str, bool], None] | None:
        """Called on the loop thread with (fault, raised) when a fault episode starts or ends."""
        return self.fault_tracker.on_fault

    @on_fault.setter
    def on_fault(self, callback: Callable[[str, bool], None] | None) -> None:
        self.fault_tracker.on_fault = callback

    def set_target(self, position_m: Array) -> None:
        """Hold the tip at a point (replaces any trajectory)."""
        with self.lock:
            self._hold = Reference.hold(position_m)
            self._trajectory = None
            self.controller.reset()

    def play(self, trajectory: Trajectory) -> None:
        """Follow a trajectory from now; afterwards hold its end point."""
        with self.lock:
            self._trajectory = (trajectory, self.clock_ns())
            self._hold = Reference.hold(trajectory.sample(trajectory.duration_s).position_m)
            self.controller.reset()

    @property
    def target_m(self) -> Array | None:
        """The point the tip holds, or will hold when the trajectory ends [m]; None before
        the first estimate."""
        return None if self._hold is None else self._hold.position_m

    @property
    def active_trajectory(self) -> Trajectory | None:
        """The trajectory being followed, None while holding a point."""
        return None if self._trajectory is None or self.trajectory_done() else self._trajectory[0]

    def trajectory_done(self) -> bool:
        if self._trajectory is None:
            return True
        traj, t0 = self._trajectory
        return (self.clock_ns() - t0) * 1e-9 >= traj.duration_s

    def reference(self, now_ns: int) -> Reference | None:
        if self._trajectory is not None:
            traj, t0 = self._trajectory
            t_s = (now_ns - t0) * 1e-9
            if t_s < traj.duration_s:
                return traj.sample(t_s)
            self._trajectory = None  # ended: hold its end point (target_m), mode "holding"
        return self._hold

    def stop(self) -> None:
        """End `run()` after its current tick; safe to call from any thread."""
        loop = self._run_loop
        if loop is not None and loop.is_running():
            loop.call_soon_threadsafe(self._stop.set)
        else:
            self._stop.set()

    # --- the loop ----------------------------------------------------------------------------
    async def run(self) -> None:
        """Tick at `rate_hz` until `stop()`."""
        self._run_loop = asyncio.get_running_loop()
        restore: Callable[[], None] = lambda: None  # noqa: E731
        if self.realtime:
            self.stats.scheduling, restore = raise_thread_priority()
        else:
            self.stats.scheduling = NOT_ASKED
        try:
            with quick_gil_hand_over(), isolated_cpu(self.cpu) as placed:
                if placed:
                    self.stats.scheduling += f", {placed}"
                await self._ticks()
        finally:
            restore()

    async def _ticks(self) -> None:
        period = self.period_ns
        next_tick = self.clock_ns()
        while not self._stop.is_set():
            now = self.clock_ns()
            if now < next_tick:
                remaining = (next_tick - now) * 1e-9
                if remaining > SPIN_S and not self.blocking_wait:
                    # asyncio's timers fire up to 1 ms late (epoll rounds up to whole ms):
                    # wake early and sleep the rest precisely below.
                    await asyncio.sleep(remaining - SPIN_S)
                    continue
                time.sleep(remaining)  # < SPIN_S, or the whole wait if blocking_wait
            start = self.clock_ns()
            self.stats.lateness_us.append((start - next_tick) / 1e3)
            with self.lock:
                # the mocap and valve state that arrived since the last tick
                self.link.poll(next_within_ns=2 * period)
                self.guarded_step(start)
            end = self.clock_ns()
            self.stats.compute_us.append((end - start) / 1e3)
            next_tick, missed = next_tick_after(next_tick, end, period)
            self.stats.count(end, missed)
            await asyncio.sleep(0)  # let other tasks (API, viewer) run every tick

    def _take_frame(self, now_ns: int) -> bool:
        """Feed the newest frame to the estimator; True when it was fresh and taken."""
        latest = self.link.latest_mocap
        if latest is None:
            return False
        frame, arrival = latest
        if frame.seq == self._last_seq_used:
            return False  # nothing new, or a frozen source repeating its frame: not fresh
        self._last_seq_used = frame.seq
        bodies = frame_bodies(frame)
        last = self.estimator.estimate
        est = self.estimator.update(frame.seq, frame.t_ns, bodies)
        if est is None and last is not None and self.latched:
            age = self.frame_age_s(now_ns)
            if age is not None and age > self.stale_safe_s:
                # A restarted mocap source counts seq from 0 again: start over from it.
                self.estimator.reset()
                est = self.estimator.update(frame.seq, frame.t_ns, bodies)
                last = None
        if est is None:
            return False
        if last is not None and est.seq > last.seq and self._frame_arrival_ns:
            self._intervals_ns.append((arrival - self._frame_arrival_ns) / (est.seq - last.seq))
            if len(self._intervals_ns) >= MIN_INTERVALS:
                # statistics.median: np.median costs ~30 µs on 64 values, this ~3 µs
                median_s = statistics.median(self._intervals_ns) * 1e-9
                self._period_s = min(max(median_s, 1e-4), self.stale_safe_s / self.hold_periods)
        self._frame_arrival_ns = arrival
        return True

    def frame_period_s(self) -> float:
        """Mocap frame period, the median of recent arrival intervals per seq step [s]."""
        return self._period_s

    def hold_after_s(self) -> float:
        """No fresh mocap for longer than this: the last pressures are held [s]."""
        return self.hold_periods * self._period_s

    def frame_age_s(self, now_ns: int) -> float | None:
        """Time since the newest fresh frame arrived [s], None before the first."""
        if not self._frame_arrival_ns:
            return None
        return age_s(now_ns, self._frame_arrival_ns)

    def latch(self, fault: str) -> None:
        """Keep the safe state with `fault` until `clear_latched()` (any thread)."""
        with self.lock:
            if fault not in self.latched:
                self.latched.append(fault)

    def clear_latched(self) -> list[str]:
        """Forget the latched faults (re-arm); returns them."""
        with self.lock:
            cleared, self.latched = self.latched, []
            return cleared

    def missing_bridges(self) -> list[str]:
        """A fault text for each bridge whose liveliness token is absent (valve, mocap)."""
        link = self.link
        present = (("valve", link.valves_alive), ("mocap", link.mocap_alive))
        return [f"{name} bridge not connected" for name, alive in present if not alive]

    def saw_valve_state(self, state: ValveState) -> None:
        """Note a valve state as it arrives (on the loop's thread, from `Link.poll`): the
        bridge clears its fault a tick later, so the newest state alone could hide it."""
        if state.fault is not None:
            self._valve_fault_seen = state.fault

    def valve_bridge_fault(self, now_ns: int) -> list[str]:
        """The fault the connected valve bridge reports (its watchdog vented, its terminal not
        answering) in its newest state or one since the last step, as a fault text; and
        whether it went silent: no state for longer than `VALVE_STATE_SILENT_S` since the
        later of its newest state and its token's appearance.

        Silence is shown, not latched: the commands still go out and reach a bridge that is
        only slow. A hung bridge's watchdog hangs with it, so its valves keep their last
        setpoints until its token lapses (Zenoh's lease, 10 s), which latches the safe
        state (`Runtime`); the fault tells the operator before that."""
        link = self.link
        measured = link.latest_valve_state
        seen, self._valve_fault_seen = self._valve_fault_seen, None
        if not link.valves_alive:
            return []
        fault = measured[0].fault if measured is not None else None
        fault = fault if fault is not None else seen
        faults = [] if fault is None else [VALVE_BRIDGE_SAYS + fault]
        silent_s = self.valve_bridge_silent_s(now_ns)
        if silent_s is not None:
            faults.append(f"{VALVE_BRIDGE_SILENT} {silent_s * 1e3:.0f} ms")
        return faults

    def valve_bridge_silent_s(self, now_ns: int) -> float | None:
        """How long the connected valve bridge has sent no valve state, counted from the
        later of its newest state and its token's appearance [s], when that is longer than
        `VALVE_STATE_SILENT_S`; else (or with no valve bridge up) None."""
        link = self.link
        if not link.valves_alive:
            return None
        measured = link.latest_valve_state
        heard_ns = link.valves_alive_since_ns
        if measured is not None and (heard_ns is None or measured[1] > heard_ns):
            heard_ns = measured[1]
        if heard_ns is None:
            return None
        silent_s = age_s(now_ns, heard_ns)
        return silent_s if silent_s > VALVE_STATE_SILENT_S else None

    def step(self, now_ns: int) -> None:
        """One control period."""
        began_ns = self.clock_ns()
        fresh = self._take_frame(now_ns)
        est = self.estimator.estimate
        age = self.frame_age_s(now_ns)
        pressure: Array | list[float] = self._vent
        faults: list[str] = []
        ran = False
        step_us = math.nan
        if (
            est is not None
            and age is not None
            and age > self.stale_safe_s
            and not any(f.startswith("mocap stale") for f in self.latched)
        ):
            self.latched.append(f"mocap stale {age * 1e3:.0f} ms: {LATCHED_SUFFIX}")
        if self.estop:
            mode, faults = "estop", list(self.latched)
        elif self.latched:
            mode, faults = "safe", list(self.latched)
        elif est is None or age is None:
            mode, faults = "safe", ["no mocap estimate"]
        elif age > self.hold_after_s():
            # Stale: repeat the last command rather than run the controller on old data.
            if self.last_command is not None:
                pressure = self.last_command.pressure_pa
            mode = "running" if self._trajectory is not None else "holding"
            faults = [f"mocap stale {age * 1e3:.0f} ms: holding pressures"]
            if not self._holding:
                self.stats.stale_holds += 1
        else:
            ref = self.reference(now_ns)
            if ref is None:
                self.set_target(est.p_world_tip)  # first estimate: hold where we are
                ref = self._hold
            out = self.controller.step(
                est.q, est.q_dot, ref, 1.0 / self.rate_hz, p_world_tip=est.p_world_tip
            )
            if fresh:  # the work the isolated step times: estimate + controller
                step_us = (self.clock_ns() - began_ns) / 1e3
            self.last_output = out
            pressure = out.pressure_pa
            ran = True
            mode = "running" if self._trajectory is not None else "holding"
            if out.unreachable:
                faults.append("target unreachable: holding")
        self.stats.step_us.append(step_us)
        self._holding = bool(faults) and faults[0].endswith("holding pressures")
        faults += self.missing_bridges()
        faults += self.valve_bridge_fault(now_ns)
        self._send(pressure)
        if ran and fresh:  # the first command computed from this frame
            self.stats.latency_us.append((self.clock_ns() - self._frame_arrival_ns) / 1e3)
        self.mode, self.faults = mode, faults
        self.fault_tracker.track(now_ns, faults)
        if self.seq % self.telemetry_every == 0:
            self._publish_telemetry(now_ns)

    def _send(self, pressure_pa: Array | list[float]) -> None:
        """Publish the valve command; `seq` counts published commands only (a gap on the
        wire is a lost command, never one that failed validation here)."""
        cmd = ValveCommand(
            seq=self.seq + 1,
            t_ns=time.time_ns(),
            pressure_pa=as_floats(pressure_pa),
            gripper_closed=self.gripper_closed,
        )
        self.link.publish_valve_command(cmd)
        self.seq = cmd.seq
        self.last_command = cmd
        if self.on_command is not None:
            self.on_command(cmd)

    def _publish_telemetry(self, now_ns: int) -> None:
        state = self.telemetry(now_ns)
        self.link.publish_telemetry(state)
        if self.on_telemetry is not None:
            self.on_telemetry(state)

    def publish_now(self) -> None:
        """Run a step at once (e.g. to send the safe state right after an e-stop)."""
        with self.lock:
            self.guarded_step(self.clock_ns())

    def guarded_step(self, now_ns: int) -> None:
        """`step`, where an exception means the safe state instead of the end of the loop.

        An error in a step is a bug (ours or a dependency's), and no step after it can be
        trusted. So it latches `STEP_FAILED`, all channels are vented at once, and the loop
        goes on ticking. The failure is shown as any fault is: mode, faults, a fault event
        and telemetry (each tried on its own: the error may be in one of them). Without
        this, the loop would die and the last pressures would stay on until the bridge's
        watchdog vented them, with the server still up and unable to command. Each kind of
        error is logged with its traceback at most once every `STEP_ERROR_LOG_S`."""
        try:
            self.step(now_ns)
        except Exception as exc:
            self.stats.step_errors += 1
            self.latch(STEP_FAILED)
            count = self.stats.step_errors
            self._log_error(now_ns, "control step failed (%d so far): %s", count, exc)
            self.mode = "estop" if self.estop else "safe"
            self.faults = list(self.latched)
            n = self.controller.robot.n_channels
            sent = self._try(now_ns, "the safe state", lambda: self._send([0.0] * n))
            self._try(now_ns, "the fault", lambda: self.fault_tracker.track(now_ns, self.faults))
            if not sent or self.seq % self.telemetry_every == 0:
                self._try(now_ns, "telemetry", lambda: self._publish_telemetry(now_ns))

    def _try(self, now_ns: int, what: str, action: Callable[[], None]) -> bool:
        """`action()` after a failed step; False (logged) if it failed too."""
        try:
            action()
        except Exception as exc:  # the link itself may be broken: the bridge's watchdog vents
            self._log_error(now_ns, f"after a failed step, {what} failed too: %s", exc)
            return False
        return True

    def _log_error(self, now_ns: int, message: str, *args: object) -> None:
        """`_log.exception`, at most once every `STEP_ERROR_LOG_S` per `message`."""
        if now_ns - self._error_logged_ns.get(message, -(2**62)) >= STEP_ERROR_LOG_S * 1e9:
            self._error_logged_ns[message] = now_ns
            _log.exception(message, *args)

    def telemetry(self, now_ns: int) -> TelemetryState:
        """The current state as the wire and the API show it."""
        est = self.estimator.estimate
        nq = self.controller.robot.nq
        q = est.q if est is not None else np.zeros(nq)
        q_dot = est.q_dot if est is not None else np.zeros(nq)
        tip = est.p_world_tip if est is not None else np.zeros(3)
        target = as_floats(self.target_m if self.target_m is not None else tip)
        tip_m = as_floats(tip)
        measured = self.link.latest_valve_state
        age = self.frame_age_s(now_ns)  # of fresh frames: a frozen source shows as stale
        if age is None:
            age = self.link.mocap_age_s(now_ns)
        return TelemetryState(
            t_ns=time.time_ns(),
            q=as_floats(q),
            q_dot=as_floats(q_dot),
            tip_position_m=tip_m,
            target_position_m=target,
            tip_error_m=math.dist(target, tip_m),
            pressure_pa=list(self.last_command.pressure_pa) if self.last_command else [],
            measured_pressure_pa=list(measured[0].pressure_pa) if measured else [],
            prismatic_enabled=self.controller.prismatic_enabled,
            gripper_closed=self.gripper_closed,
            mode=self.mode,  # type: ignore[arg-type]
            faults=list(self.faults),
            mocap_age_s=age,
            valve_state_age_s=age_s(now_ns, measured[1]) if measured else None,
        )
