"""`sopra bridge emulate`: the simulated plant behind the real hardware's protocols.

A Festo valve terminal (`hw.sim.festo_terminal.FestoTerminal`, Modbus TCP, the terminal's
register map) and a Qualisys QTM (`hw.sim.qtm_server.QtmServer`, QTM RT, 6D bodies) in front
of one `SimPlant`, so the real bridges (`sopra bridge festo`, `sopra bridge qualisys`) drive
it exactly as they would drive the lab's hardware. Setpoints written to the terminal go to
the plant's valves (the plant's valve lag shapes what the terminal reads back as actual);
the plant's bodies go out as QTM frames at the mocap rate, with the plant's noise (none on
the mount, which the simulated mocap treats as the fixed reference), latency and drops, in
a capture frame where the mount stands off the origin and turned about the vertical (the
server must take every pose relative to the mount; docs/hardware.md).

Unlike `sopra bridge sim` it has no command watchdog and no Zenoh presence: those are the
real bridges' (the terminal keeps its last setpoints, as the lab's does). With
`fault_injection` it joins Zenoh only to obey `sopra/<robot>/sim/fault` (drop, delay or
freeze QTM frames; hw/sim/faults.py).
"""

from __future__ import annotations

import asyncio
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from control.description import RobotDescription
from control.rotations import matrix_from_quat
from hw.festo.config import NO_GRIPPER, FestoSettings
from hw.festo.terminal import PA_PER_MBAR
from hw.keys import Keys
from hw.messages import MessageError, MocapFrame
from hw.qualisys.config import QualisysSettings
from hw.scene import Scene
from hw.session import ZenohSettings, open_session
from hw.sim.config import PlantConfig
from hw.sim.faults import MocapFaults, SimFault, decode_sim_fault
from hw.sim.festo_terminal import FestoTerminal
from hw.sim.mocap import MocapSynth
from hw.sim.plant import SimPlant
from hw.sim.qtm_server import BodyPose, QtmServer

_log = logging.getLogger(__name__)
MAX_CATCH_UP_S = 0.05


@dataclass(frozen=True)
class EmulatorSettings:
    """Where the emulated devices listen, the mocap rate and where the mount stands."""

    host: str = "127.0.0.1"
    modbus_port: int = 1502
    """The terminal's Modbus TCP port (the device's is 502, which needs root) [-]."""
    qtm_port: int = 22223
    """QTM RT's little-endian port, as QTM's."""
    mocap_rate_hz: float = 200.0
    seed: int = 0
    mount_position_m: tuple[float, float, float] = (0.8, -0.5, 1.6)
    """p_capture_mount: the mount is off the capture origin by default, to prove nothing
    assumes it is there (chosen) [m]."""
    mount_yaw_rad: float = math.radians(30.0)
    """The mount's turn about the capture frame's vertical (chosen) [rad]."""
    fault_injection: bool = False

    def __post_init__(self) -> None:
        for name in ("modbus_port", "qtm_port"):
            port = getattr(self, name)
            if not 0 <= port <= 65535:
                raise ValueError(f"--{name.replace('_', '-')} must be a port 0–65535, got {port}")
        if not 1.0 <= self.mocap_rate_hz <= 1000.0:
            raise ValueError(f"mocap rate must be in [1, 1000] Hz, got {self.mocap_rate_hz}")
        if not all(math.isfinite(v) for v in (*self.mount_position_m, self.mount_yaw_rad)):
            raise ValueError("the mount's pose must be finite")

    def T_capture_mount(self) -> np.ndarray:
        """The mount's pose in the capture frame (4, 4)."""
        c, s = math.cos(self.mount_yaw_rad), math.sin(self.mount_yaw_rad)
        T = np.eye(4)
        T[:2, :2] = [[c, -s], [s, c]]
        T[:3, 3] = self.mount_position_m
        return T


class HardwareEmulator:
    """One plant behind a Modbus terminal and a QTM server; `run()` blocks until `stop()`."""

    def __init__(
        self,
        description: RobotDescription,
        festo: FestoSettings,
        qualisys: QualisysSettings,
        plant_config: PlantConfig | None = None,
        settings: EmulatorSettings | None = None,
        scene: Scene | None = None,
        fault_link: tuple[ZenohSettings, Keys] | None = None,
    ) -> None:
        self.settings = settings or EmulatorSettings()
        self.plant_config = plant_config or PlantConfig()
        self.plant = SimPlant(description, self.plant_config, scene)
        self.mocap = MocapSynth(
            self.plant, self.plant_config, np.random.default_rng(self.settings.seed)
        )
        self.festo = festo
        self.channel_valves = np.array(festo.channel_valves)
        self.terminal = FestoTerminal(
            festo,
            self.settings.host,
            self.settings.modbus_port,
            record=False,
        )
        # QTM's body list: the configured QTM names, then scene objects under their own names.
        self.qtm_name = {wire: qtm for qtm, wire in qualisys.bodies.items()}
        objects = [o.name for o in self.plant.scene.objects if o.name not in self.qtm_name]
        self.qtm = QtmServer(
            [*qualisys.bodies, *objects],
            host=self.settings.host,
            port=self.settings.qtm_port,
            frequency_hz=self.settings.mocap_rate_hz,
        )
        self.T_capture_mount = self.settings.T_capture_mount()
        self.mocap_faults = MocapFaults()
        self._fault_requests: queue.SimpleQueue[SimFault] = queue.SimpleQueue()
        self._fault_link = fault_link if self.settings.fault_injection else None
        self.behind_s = 0.0
        """Simulated time dropped because the plant could not keep up with the clock [s]."""
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._error: BaseException | None = None

    # --- the devices' side (their asyncio loop, own thread) --------------------------------
    async def _serve(self) -> None:
        try:
            await self.terminal.start()
            await self.qtm.start()
        except BaseException as exc:
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        try:
            while not self._stop.is_set():
                await asyncio.sleep(0.05)
        finally:
            await self.qtm.stop()
            await self.terminal.stop()

    def _device_thread(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._serve())
        finally:
            loop.close()

    # --- the plant's side (the calling thread) ---------------------------------------------
    def stop(self) -> None:
        self._stop.set()

    def start_devices(self, timeout_s: float = 10.0) -> tuple[int, int]:
        """Start the terminal and QTM servers; their (Modbus, QTM) ports. Raises OSError when a
        port is taken."""
        threading.Thread(target=self._device_thread, name="emulated-devices", daemon=True).start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError("the emulated devices did not start")
        if self._error is not None:
            raise self._error
        return self.terminal.port, self.qtm.port

    def run(self) -> None:
        """Serve until `stop()`: start the devices (if not yet), pace the plant, stream QTM."""
        if not self._ready.is_set():
            self.start_devices()
        session = None
        if self._fault_link is not None:
            zenoh_settings, keys = self._fault_link
            session = open_session(zenoh_settings)
            session.declare_subscriber(keys.sim_fault, self._got_fault)
            _log.warning("fault injection on: obeying %s", keys.sim_fault)
        try:
            self._pace()
        finally:
            self._stop.set()
            if session is not None:
                session.close()

    def _got_fault(self, sample: Any) -> None:
        """On a Zenoh thread: queue a fault request (a malformed one is logged, not obeyed)."""
        try:
            self._fault_requests.put(decode_sim_fault(sample.payload.to_bytes()))
        except MessageError as exc:
            _log.warning("ignored a fault request: %s", exc)

    def _apply_setpoints(self) -> None:
        # Read whole under the terminal's lock every step: a hand-over slot could lose the
        # last write (the bridge's final zeros) to a race with the device thread.
        setpoints = self.terminal.setpoints_mbar()
        pressure_pa = setpoints[self.channel_valves] * PA_PER_MBAR
        gripper = self.festo.gripper_valve
        closed = gripper != NO_GRIPPER and setpoints[gripper] * 2 >= self.festo.gripper_closed_mbar
        self.plant.command(pressure_pa, closed)

    def _publish_actuals(self) -> None:
        actual = self.terminal.setpoints_mbar().astype(float)  # valves without a plant: ideal
        actual[self.channel_valves] = self.plant.pressure_pa / PA_PER_MBAR
        self.terminal.set_actual_mbar(actual)

    def _qtm_poses(self, frame: MocapFrame) -> list[BodyPose]:
        """The frame's bodies in the capture frame, under QTM's names; invalid ones lost."""
        poses = []
        T0 = self.T_capture_mount
        for body in frame.bodies:
            name = self.qtm_name.get(body.name, body.name)
            if not body.valid:
                poses.append(BodyPose(name, None))
                continue
            R = T0[:3, :3] @ matrix_from_quat(np.array(body.wxyz))
            p = T0[:3, :3] @ np.array(body.position_m) + T0[:3, 3]
            poses.append(BodyPose(name, p, R))
        return poses

    def _pace(self) -> None:
        dt = self.plant.config.dt_s
        mocap_period = 1.0 / self.settings.mocap_rate_hz
        start = time.monotonic()
        sim_t = next_mocap = 0.0
        while not self._stop.is_set():
            now = time.monotonic() - start
            if now - sim_t > MAX_CATCH_UP_S:
                self.behind_s += now - MAX_CATCH_UP_S - sim_t
                sim_t = now - MAX_CATCH_UP_S  # stalled: drop the backlog, don't spiral
            while sim_t + dt <= now:
                self._apply_setpoints()
                self.plant.step()
                sim_t += dt
                if sim_t >= next_mocap:
                    self.mocap.capture(time.time_ns())
                    next_mocap = max(next_mocap + mocap_period, sim_t)
            self._publish_actuals()
            while not self._fault_requests.empty():
                fault = self._fault_requests.get()
                _log.warning("injected fault: %s", fault)
                self.mocap_faults.apply(fault, time.monotonic_ns())
            due = self.mocap.due(time.time_ns())
            for frame in self.mocap_faults.filter(due, time.monotonic_ns()):
                self.qtm.publish_threadsafe(self._qtm_poses(frame), timestamp_us=frame.t_ns // 1000)
            wait = sim_t + dt - (time.monotonic() - start)
            if wait > 0:
                self._stop.wait(wait)
