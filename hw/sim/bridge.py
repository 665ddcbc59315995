"""`sopra bridge sim`: the simulated plant as a Zenoh process, speaking the valve and mocap
bridges' protocol.

One thread paces the plant against the clock (fixed 1 ms steps, catching up by at most
`MAX_CATCH_UP_S` after a stall), applies the newest valid command, publishes mocap frames at
the mocap rate and valve state at the valve rate. It wakes only when something is due on the
wire (a frame whose latency has passed, a valve state) and then runs the steps since its
last wake in one go, each step at its own time: every command, in order, counts from the
step after its arrival, a capture is stamped with its step's time, and a frame goes out as
soon as both its capture step has run and its latency has passed. So the plant is the same
as one stepped on time at 1 kHz, for ~300 wake-ups a second at the default rates (200 Hz
frames, 100 Hz valve state) instead of 1000 (on a VM each wake-up costs more than a plant
step). Wire stamps (`t_ns`) are wall-clock time
(`time.time_ns`), comparable across machines with synchronized clocks.

Its own watchdog vents every channel to 0 Pa and sets `fault` when no valid command arrived
for `valve_timeout_s`; the next valid command clears the fault. The plant clamps every
channel to its limit whatever it is sent.

With `fault_injection` (`--fault-injection`, tests only) it also obeys fault requests on
`sopra/<robot>/sim/fault` that drop, delay or freeze its mocap frames (hw/sim/faults.py).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from control.description import RobotDescription
from hw.keys import Keys
from hw.link import BridgeLink
from hw.messages import VALVE_STATE_MIN_HZ, ValveCommand, ValveState
from hw.scene import Scene
from hw.session import ZenohSettings
from hw.sim.config import PlantConfig
from hw.sim.faults import MocapFaults, SimFault, decode_sim_fault
from hw.sim.mocap import MocapSynth
from hw.sim.plant import SimPlant

_log = logging.getLogger(__name__)
MAX_CATCH_UP_S = 0.05
MAX_SLEEP_S = 0.02
"""Longest sleep between wake-ups [s]: stop() is noticed, and a slow rate never looks like
a stall (below `MAX_CATCH_UP_S`)."""
STEP_FUZZ_S = 1e-9
"""Plant time is a float sum of steps: a step this close before an instant counts as at it,
so rounding never moves a capture or a valve state one step later [s]."""
COMMAND_BACKLOG = 1000
"""Commands kept for their steps; a stalled plant drops the oldest (1 s at 1 kHz)."""
WATCHDOG_FAULT = "command timeout: vented"


@dataclass(frozen=True)
class BridgeSettings:
    """Rates and the watchdog of the simulated bridge."""

    mocap_rate_hz: float = 200.0
    valve_rate_hz: float = 100.0
    valve_timeout_s: float = 0.1
    seed: int = 0
    fault_injection: bool = False
    """Obey `sopra/<robot>/sim/fault` requests (hw/sim/faults.py); for tests only."""

    def __post_init__(self) -> None:
        if not 1.0 <= self.mocap_rate_hz <= 1000.0:
            raise ValueError(f"mocap rate must be in [1, 1000] Hz, got {self.mocap_rate_hz}")
        if not VALVE_STATE_MIN_HZ <= self.valve_rate_hz <= 1000.0:
            raise ValueError(
                f"valve rate must be in [{VALVE_STATE_MIN_HZ:g}, 1000] Hz (the wire's minimum "
                f"for valves/state), got {self.valve_rate_hz}"
            )
        if not 0.005 <= self.valve_timeout_s <= 10.0:
            raise ValueError(f"valve timeout must be in [0.005, 10] s, got {self.valve_timeout_s}")


def step_at_or_after(sim_t: float, dt: float, t_s: float) -> float:
    """Plant time of the first step after `sim_t` that is at or after `t_s` [s]."""
    return sim_t + dt * max(1, math.ceil((t_s - STEP_FUZZ_S - sim_t) / dt))


class SimBridge:
    """The plant behind a `BridgeLink`; `run()` blocks until `stop()`."""

    def __init__(
        self,
        description: RobotDescription,
        zenoh_settings: ZenohSettings,
        keys: Keys,
        plant_config: PlantConfig | None = None,
        settings: BridgeSettings | None = None,
        scene: Scene | None = None,
    ) -> None:
        self.settings = settings or BridgeSettings()
        self.plant_config = plant_config or PlantConfig()
        self.plant = SimPlant(description, self.plant_config, scene)
        self.mocap = MocapSynth(
            self.plant, self.plant_config, np.random.default_rng(self.settings.seed)
        )
        # Every command with its arrival, applied at its own step (a wake-up runs several steps:
        # the newest command alone would lose those that arrived in between).
        self._commands: deque[tuple[ValveCommand, int]] = deque(maxlen=COMMAND_BACKLOG)
        self.link = BridgeLink(
            zenoh_settings,
            keys,
            self.plant.robot.n_channels,
            on_command=lambda cmd, arrival_ns: self._commands.append((cmd, arrival_ns)),
        )
        self.fault: str | None = WATCHDOG_FAULT  # vented until the first valid command
        self.applied_seq = 0
        self._last_seen: tuple[ValveCommand, int] | None = None
        self._stop = threading.Event()
        self._keys = keys
        self._fault_requests: queue.SimpleQueue[SimFault] = queue.SimpleQueue()
        self.mocap_faults = MocapFaults()

    def stop(self) -> None:
        self._stop.set()

    def _apply_commands(self, now_ns: int) -> None:
        """Apply, in order, the commands that had arrived by `now_ns` (a step's monotonic time)."""
        commands = self._commands
        while commands and commands[0][1] <= now_ns:
            self._last_seen = commands.popleft()
            cmd, _arrival = self._last_seen
            self.plant.command(cmd.pressure_pa, cmd.gripper_closed)
            self.applied_seq = cmd.seq
            if self.fault is not None:
                _log.info("valid command seq %d: resuming", cmd.seq)
            self.fault = None
        age_s = (now_ns - self._last_seen[1]) * 1e-9 if self._last_seen else float("inf")
        if age_s > self.settings.valve_timeout_s and self.fault is None:
            _log.warning("no valid command for %.0f ms: venting", age_s * 1e3)
            self.fault = WATCHDOG_FAULT
        if self.fault is not None:
            self.plant.vent()

    def run(self) -> None:
        """Serve until `stop()`: pace the plant, watchdog, publish frames and valve state."""
        self.link.start()
        try:
            if self.settings.fault_injection:
                self.link.subscribe(
                    self._keys.sim_fault,
                    decode_sim_fault,
                    lambda fault, _arrival: self._fault_requests.put(fault),
                )
                _log.warning("fault injection on: obeying %s", self._keys.sim_fault)
            self._loop()
        finally:
            self.link.close()

    def _loop(self) -> None:
        dt = self.plant.config.dt_s
        mocap_period = 1.0 / self.settings.mocap_rate_hz
        valve_period = 1.0 / self.settings.valve_rate_hz
        latency_s = self.plant_config.mocap_latency_s
        start_ns = time.monotonic_ns()
        sim_t = 0.0
        next_mocap = next_valve = 0.0
        while not self._stop.is_set():
            now = (time.monotonic_ns() - start_ns) * 1e-9
            wall_offset_ns = time.time_ns() - time.monotonic_ns()  # the wall clock may step
            while not self._fault_requests.empty():
                fault = self._fault_requests.get()
                _log.warning("injected fault: %s", fault)
                self.mocap_faults.apply(fault, time.monotonic_ns())
            self._release_frames()  # those captured at an earlier wake-up: before any step
            if now - sim_t > MAX_CATCH_UP_S:
                sim_t = now - MAX_CATCH_UP_S  # stalled: drop the backlog, don't spiral
            while sim_t + dt <= now:
                step_ns = start_ns + round((sim_t + dt) * 1e9)  # this step's monotonic time
                self._apply_commands(step_ns)
                self.plant.step()
                sim_t += dt
                if sim_t >= next_mocap - STEP_FUZZ_S:
                    self.mocap.capture(step_ns + wall_offset_ns)
                    next_mocap += mocap_period
                    if next_mocap < sim_t:
                        next_mocap = sim_t + mocap_period
                    self._release_frames()  # out before the steps after its capture
                if sim_t >= next_valve - STEP_FUZZ_S:
                    # On the plant's clock like mocap, so a starved process catches up on
                    # its valve-state rate too instead of publishing once per late wake-up.
                    self._publish_valve_state(step_ns + wall_offset_ns)
                    next_valve = max(next_valve + valve_period, sim_t - MAX_CATCH_UP_S)
            self._release_frames()
            # A frame needs no wake-up of its own at its capture: the wake-up at its release
            # steps through that instant first and captures it there, on the plant's clock
            # with the commands in force by their own stamps (300 wake-ups/s, not 400).
            release_s = step_at_or_after(sim_t, dt, next_mocap) + latency_s
            self._sleep_until_due(
                start_ns, sim_t, dt, min(release_s, step_at_or_after(sim_t, dt, next_valve))
            )

    def _release_frames(self) -> None:
        """Publish the frames whose latency has passed (and the mocap faults let through)."""
        frames = self.mocap_faults.filter(self.mocap.due(time.time_ns()), time.monotonic_ns())
        for frame in frames:
            self.link.publish_mocap_frame(frame)

    def _sleep_until_due(self, start_ns: int, sim_t: float, dt: float, next_s: float) -> None:
        """Sleep until something is due on the wire at `next_s` (plant time [s]: the next
        valve state, or the release of the next frame to capture), the next captured frame's
        release, or a new fault request; at most `MAX_SLEEP_S`."""
        wake_ns = start_ns + round(max(next_s, sim_t + dt) * 1e9)
        due_wall_ns = self.mocap.next_due_ns()
        if due_wall_ns is not None:
            wake_ns = min(wake_ns, due_wall_ns - (time.time_ns() - time.monotonic_ns()))
        release_ns = self.mocap_faults.next_release_ns()
        if release_ns is not None:
            wake_ns = min(wake_ns, release_ns)
        if self.settings.fault_injection:
            wake_ns = min(wake_ns, start_ns + round((sim_t + dt) * 1e9))  # requests promptly
        wait_s = (wake_ns - time.monotonic_ns()) * 1e-9
        if wait_s > 0:
            time.sleep(min(wait_s, MAX_SLEEP_S))  # cheaper than an Event's timed wait

    def _publish_valve_state(self, t_ns: int) -> None:
        self.link.publish_valve_state(
            ValveState(
                seq=self.applied_seq,
                t_ns=t_ns,
                pressure_pa=self.plant.pressure_pa.tolist(),
                fault=self.fault,
            )
        )
