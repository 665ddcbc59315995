"""A live served cell for experiments: `Runtime` + `TaskRunner` on this process's loop, the
simulated plant (`SimBridge`) in a child process, linked over Zenoh on loopback (multicast
scouting off) exactly like `sopra serve` and `sopra bridge sim`.

The child (`python -m webapp.experiments.live_cell`) runs the bridge like `sopra bridge sim`
does and answers pickled requests on its stdin/stdout: the plant's true state (object pose,
what the gripper holds, q_p) for judging, and putting the object somewhere between runs.
The bridge runs in its own process, not a thread, so it never competes with the control
loop for the interpreter lock (a thread did stall commands past the bridge's watchdog).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import pickle
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from control.description import RobotDescription
from hw.keys import Keys
from hw.scene import Scene, default_scene
from hw.session import ZenohSettings
from hw.sim.config import PlantConfig
from webapp.core.bridges import free_port
from webapp.core.runtime import Runtime, ServeSettings
from webapp.core.task_runner import FINAL, Task, TaskRunner

Array = NDArray[np.float64]
Progress = Callable[[str], None]
OBJECT = "object"
START_TIMEOUT_S = 45.0


class PlantSnapshot(NamedTuple):
    """The plant's true state as the experiment judges it."""

    object_m: Array
    """The object's bottom centre [m]."""
    held: str | None
    gripper_closed: bool
    q_p_m: float
    watchdog_vents: int
    """Times the bridge's watchdog vented (commands older than its valve timeout)."""


class _VentCounter(logging.Handler):
    """Counts the bridge's watchdog vents (its `… venting` warnings) and passes them on."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.count = 0

    def emit(self, record: logging.LogRecord) -> None:
        if "venting" in record.getMessage():
            self.count += 1
        print(f"  simulated bridge: {record.getMessage()}", flush=True)  # → parent's stderr


def _child_main() -> None:
    """`python -m webapp.experiments.live_cell`: the bridge on the main thread; pickled
    requests on stdin answered on stdout (print output goes to stderr)."""
    from hw.sim.bridge import BridgeSettings, SimBridge

    requests = sys.stdin.buffer
    replies = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    description, plant_config, seed, endpoint, robot_id = pickle.load(requests)
    vents = _VentCounter()
    logging.getLogger("hw.sim.bridge").addHandler(vents)
    scene = default_scene()
    bridge = SimBridge(
        description,
        ZenohSettings(connect=(endpoint,)),
        Keys(robot_id),
        plant_config,
        BridgeSettings(seed=seed),
        scene,
    )

    def answer(reply: Any) -> None:
        pickle.dump(reply, replies)
        replies.flush()

    def serve() -> None:
        while True:
            try:
                op, arg = pickle.load(requests)
            except EOFError:  # the parent is gone
                bridge.stop()
                return
            if op == "state":
                obj = scene.get(OBJECT)
                plant = bridge.plant
                answer(
                    (obj.position_m.tolist(), scene.held, plant.gripper_closed,
                     float(plant.q[0]), vents.count)
                )  # fmt: skip
            elif op == "place":
                if scene.held is not None:
                    answer("the object is held: open the gripper first")
                    continue
                # Replaced as a whole: the bridge thread only ever reads the array.
                scene.get(OBJECT).position_m = np.array([arg[0], arg[1], scene.table_z_m])
                answer(None)
            elif op == "stop":
                bridge.stop()
                answer(None)
                return

    threading.Thread(target=serve, name="plant-requests", daemon=True).start()
    bridge.run()


class LiveCell:
    """Use as `async with LiveCell(description) as cell:` on a running loop."""

    def __init__(
        self,
        description: RobotDescription,
        plant_config: PlantConfig | None = None,
        seed: int = 0,
        robot_id: str | None = None,
    ) -> None:
        self.description = description
        self.plant_config = plant_config or PlantConfig()
        self.seed = seed
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.robot_id = robot_id or f"exp{os.getpid()}"
        self.settings = ServeSettings(zenoh_listen=(self.endpoint,), robot=self.robot_id)
        self.scene: Scene = default_scene()
        """Mirror of the plant's scene, updated by `snapshot()` (for `Scene.inside`)."""
        self.runtime = Runtime(self.settings, description)
        self.runner = TaskRunner(self.runtime)
        self.runtime.tasks = self.runner
        self._runner_task: asyncio.Task[None] | None = None
        self._process: subprocess.Popen[bytes] | None = None
        self._lock = threading.Lock()

    async def __aenter__(self) -> LiveCell:
        await self.runtime.start()
        self._runner_task = asyncio.create_task(self.runner.run(), name="task-runner")
        self._process = subprocess.Popen(
            [sys.executable, "-m", "webapp.experiments.live_cell"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
        )
        try:
            assert self._process.stdin is not None
            init = (self.description, self.plant_config, self.seed, self.endpoint, self.robot_id)
            pickle.dump(init, self._process.stdin)
            self._process.stdin.flush()
            await self._wait_live()
        except BaseException:
            await self.__aexit__(None, None, None)
            raise
        return self

    async def __aexit__(self, *_exc: object) -> None:
        # The plant first: stopped after the runtime, its watchdog would vent meanwhile.
        if self._process is not None:
            if self._process.poll() is None:
                with contextlib.suppress(Exception):
                    await self._request("stop", None, timeout_s=5.0)
            try:
                await asyncio.get_running_loop().run_in_executor(None, self._process.wait, 10.0)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait(5.0)
            for pipe in (self._process.stdin, self._process.stdout):
                if pipe is not None:
                    pipe.close()
        if self._runner_task is not None:
            self._runner_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._runner_task
        await self.runtime.stop()

    async def _wait_live(self) -> None:
        control = self.runtime.control
        assert control is not None and self._process is not None
        deadline = time.monotonic() + START_TIMEOUT_S
        while control.mode != "holding":
            if self._process.poll() is not None:
                raise RuntimeError(f"the simulated plant exited ({self._process.returncode})")
            if time.monotonic() > deadline:
                raise RuntimeError(f"the arm did not come live (mode {control.mode})")
            await asyncio.sleep(0.05)

    # --- the plant ----------------------------------------------------------------------------
    def _call(self, op: str, arg: Any) -> Any:
        process = self._process
        assert process is not None and process.stdin is not None and process.stdout is not None
        with self._lock:
            pickle.dump((op, arg), process.stdin)
            process.stdin.flush()
            return pickle.load(process.stdout)

    async def _request(self, op: str, arg: Any, timeout_s: float = 10.0) -> Any:
        loop = asyncio.get_running_loop()
        try:
            return await asyncio.wait_for(
                loop.run_in_executor(None, self._call, op, arg), timeout_s
            )
        except TimeoutError:
            raise RuntimeError(f"the simulated plant did not answer {op!r}") from None

    async def snapshot(self) -> PlantSnapshot:
        """The plant's true state now (also mirrored into `scene`)."""
        obj, held, gripper, q_p, vents = await self._request("state", None)
        snap = PlantSnapshot(np.array(obj), held, gripper, q_p, vents)
        self.scene.get(OBJECT).position_m = snap.object_m.copy()
        self.scene.held = held
        return snap

    async def place_object(self, xy_m: Array) -> None:
        """Put the object on the table at `xy_m` (opens the gripper first if it holds it)."""
        self.runtime.set_gripper(False)
        deadline = time.monotonic() + 5.0
        while True:
            snap = await self.snapshot()
            if snap.held is None and not snap.gripper_closed:
                break
            if time.monotonic() > deadline:
                raise RuntimeError("the plant's gripper did not open")
            await asyncio.sleep(0.02)
        error = await self._request("place", [float(xy_m[0]), float(xy_m[1])])
        if error:
            raise RuntimeError(error)
        await self.snapshot()
        await asyncio.sleep(0.1)  # a fresh mocap frame shows the object there

    # --- the arm ------------------------------------------------------------------------------
    async def lock_prismatic_contracted(self, settle_s: float = 2.0) -> float:
        """Lock the joint at q_p = 0 (as the arm without it) and hold the straight arm's tip
        there; returns the plant's extension after `settle_s` [m]."""
        control = self.runtime.control
        assert control is not None
        home = self.runtime.robot.tip_pose(np.zeros(self.runtime.robot.nq))[:3, 3]
        for _attempt in range(3):  # a latched fault meanwhile vents the arm: re-arm, again
            if control.latched:
                await self.rearm()
            with control.lock:  # the step reads the joint's mode and lock position together
                control.controller.set_prismatic(False, 0.0)
                control.set_target(home)
            self.runtime.event("mode", "prismatic joint locked at 0.0 cm (experiment)")
            await asyncio.sleep(settle_s)
            if not control.latched:
                break
        return (await self.snapshot()).q_p_m

    def unlock_prismatic(self) -> None:
        self.runtime.set_prismatic(True)

    async def run_task(self, spec: dict[str, Any], timeout_s: float) -> tuple[Task, str | None]:
        """Submit a task to the runner and wait for it to end: (task, latched fault or None).

        A latched fault (e.g. mocap stale on a starved machine) would pause the task until an
        operator re-arms; here it ends the run instead: the task is cancelled, the fault
        returned and the arm re-armed for the next run. Cancelled after `timeout_s` too.
        """
        control = self.runtime.control
        assert control is not None
        task = self.runner.submit(spec["kind"], {k: v for k, v in spec.items() if k != "kind"})
        deadline = time.monotonic() + timeout_s
        fault: str | None = None
        while task.status not in FINAL:
            if fault is None and control.latched:
                fault = "; ".join(control.latched)
                self.runner.cancel(task.id)
            elif time.monotonic() > deadline:
                self.runner.cancel(task.id)
                deadline = float("inf")
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.3)  # the opened gripper's drop reaches the plant
        if fault is not None or control.latched:
            fault = fault or "; ".join(control.latched)
            await self.rearm()
        return task, fault

    async def rearm(self, timeout_s: float = 20.0) -> None:
        """Re-arm after a latched fault (as an operator would) and let the arm settle."""
        deadline = time.monotonic() + timeout_s
        while not self.runtime.reset():
            if time.monotonic() > deadline:
                raise RuntimeError(f"cannot re-arm: {self.runtime.rearm_blocker()}")
            await asyncio.sleep(0.1)
        await asyncio.sleep(1.0)


if __name__ == "__main__":
    _child_main()
