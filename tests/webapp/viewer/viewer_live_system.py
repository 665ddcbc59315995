"""A live served system for the viewer's tests: a real `Runtime` (and `TaskRunner`) on an
asyncio loop in a background thread, a real `sopra bridge sim` subprocess over Zenoh on
loopback, and the `Viewer` on a free port."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

import numpy as np

from control.description import load_description
from webapp.core.runtime import Runtime, ServeSettings
from webapp.core.task_runner import TaskRunner
from webapp.viewer.arm_view import SEGMENTS_NAME
from webapp.viewer.viewer import Viewer

REPO = Path(__file__).resolve().parents[3]
HOME_LIFT_M = 0.02
"""`LiveSystem.home` is this far above the tip the arm hung at on start-up [m]."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def port_is_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


class LiveSystem:
    """Start with `start()`, always `stop()`; `run(coro)` runs on the runtime's loop."""

    def __init__(self, tmp: Path) -> None:
        self.robot = f"vw{os.getpid()}{uuid.uuid4().hex[:6]}"
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.settings = ServeSettings(
            api_port=free_port(),
            viser_port=free_port(),
            zenoh_listen=(self.endpoint,),
            robot=self.robot,
            workspace_samples=4000,
        )
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="test-loop", daemon=True)
        self.runtime = Runtime(self.settings, load_description())
        self.runner: TaskRunner | None = None
        self._runner_task: asyncio.Task[None] | None = None
        self.bridge: subprocess.Popen[bytes] | None = None
        self.bridge_log = tmp / "bridge.log"
        self.viewer: Viewer | None = None
        self.home = np.zeros(3)
        """The target every test starts from (set by `start`) [m]."""

    def run(self, coro: Coroutine[Any, Any, Any], timeout_s: float = 10.0) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout_s)

    def on_loop(self, fn: Callable[[], Any]) -> Any:
        async def call() -> Any:
            return fn()

        return self.run(call())

    def start(self) -> None:
        self.thread.start()
        self.run(self.runtime.start())

        async def start_runner() -> None:
            self.runner = TaskRunner(self.runtime)
            self.runtime.tasks = self.runner
            self._runner_task = asyncio.create_task(self.runner.run())

        self.run(start_runner())
        with self.bridge_log.open("wb") as log:
            self.bridge = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "webapp.cli",
                    "bridge",
                    "sim",
                    "--robot",
                    self.robot,
                    "--zenoh-connect",
                    self.endpoint,
                ],
                cwd=REPO,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=log,
            )
        self.wait(lambda: self.mode() in ("holding", "running"), "the arm to be live", 15.0)
        self.viewer = Viewer(self.runtime, host="127.0.0.1", port=self.settings.viser_port)
        self.on_loop(self.viewer.start)  # as `sopra serve` does: from the loop thread
        # The workspace thread competes for the CPU and the GIL while it samples: tests
        # start after it, not beside it (their first drags timed out on a loaded machine).
        workspace = self.viewer.workspace
        self.wait(
            lambda: workspace.ready.is_set() or workspace.note.startswith("workspace surfaces"),
            "the workspace surfaces",
            60.0,
        )
        # The idle arm hangs at the bottom of its workspace, where a sideways drag can leave
        # it: every test starts from a target 2 cm above that.
        snap = self.runtime.snapshot
        assert snap is not None
        self.home = np.array(snap.state.tip_position_m) + np.array([0.0, 0.0, HOME_LIFT_M])
        self.run(self.runtime.set_target(self.home))
        self.wait(lambda: self.tip_error_m() < 0.005, "the arm at the home target", 10.0)

    def tip_error_m(self) -> float:
        """Distance of the tip from the target [m], from the newest snapshot."""
        snap = self.runtime.snapshot
        return float("inf") if snap is None else snap.state.tip_error_m

    def mode(self) -> str | None:
        snap = self.runtime.snapshot
        return snap.state.mode if snap is not None else None

    def wait(self, pred: Callable[[], bool], what: str, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not pred():
            if time.monotonic() > deadline:
                log = self.bridge_log.read_text(errors="replace")[-2000:]
                events = [f"{e.kind}: {e.detail}" for e in list(self.runtime.events)[-8:]]
                gizmo = self.viewer.gizmo.status if self.viewer is not None else "-"
                raise AssertionError(
                    f"timed out after {timeout_s} s waiting for {what}\nmode {self.mode()}; "
                    f"gizmo status {gizmo!r}; last events {events}\n{self.loop_report()}\n{log}"
                )
            time.sleep(0.01)

    def loop_report(self) -> str:
        """What the control loop did, for a failure's message: the newest snapshot's age and
        faults, the loop's timing and the last fault transitions."""
        control, snap = self.runtime.control, self.runtime.snapshot
        if control is None or snap is None:
            return "loop: not running"
        stats = control.stats.summary()
        timing = {k: stats[k] for k in ("steps", "misses", "stale_holds", "step_errors")}
        worst = {k: stats[k]["max"] for k in ("compute_us", "lateness_us")}
        now_ns = time.monotonic_ns()
        transitions = [
            f"{(t - now_ns) * 1e-9:+.2f} s {'raised' if up else 'cleared'} {text}"
            for t, text, up in list(control.fault_log)[-6:]
        ]
        return (
            f"snapshot {(time.time_ns() - snap.state.t_ns) * 1e-9:.2f} s old, faults "
            f"{snap.state.faults}; loop {timing}, max {worst}; fault transitions {transitions}"
        )

    def stop(self) -> None:
        if self.viewer is not None:
            self.viewer.stop()
        if self.bridge is not None and self.bridge.poll() is None:
            self.bridge.send_signal(signal.SIGTERM)
            try:
                self.bridge.wait(5.0)
            except subprocess.TimeoutExpired:
                self.bridge.kill()
                self.bridge.wait(5.0)

        async def shutdown() -> None:
            if self._runner_task is not None:
                self._runner_task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await self._runner_task
            await self.runtime.stop()

        if self.thread.is_alive():
            try:
                self.run(shutdown(), timeout_s=15.0)
            finally:
                self.loop.call_soon_threadsafe(self.loop.stop)
                self.thread.join(5.0)


def port(live: LiveSystem) -> int:
    """The port the live system's viewer serves on."""
    assert live.viewer is not None
    return live.viewer.port


def target(live: LiveSystem) -> np.ndarray:
    """The runtime's tip target [m], from its newest snapshot."""
    snap = live.runtime.snapshot
    assert snap is not None
    return np.array(snap.state.target_position_m)


def client_wait_s(measured_s: float) -> float:
    """How long a browser waits for an answer [s]: 3 s plus three times what a like request
    took the same system just before (`measured_s`), so a loaded machine waits longer."""
    return 3.0 + 3.0 * measured_s


async def click_reset_until_rearmed(browser: Any, live: LiveSystem, timeout_s: float = 5.0) -> None:
    """Click Reset (on a `viser_ws_client.BrowserClient`) until the e-stop is cleared: the
    watchdog refuses re-arming while mocap is late for a moment on a loaded machine."""
    control = live.runtime.control
    assert control is not None
    deadline = time.monotonic() + timeout_s
    while control.estop:
        if time.monotonic() > deadline:
            raise AssertionError(f"Reset clicked for {timeout_s} s, still e-stopped")
        await browser.click("Reset")
        await asyncio.sleep(0.2)


def arm_vertex_updates(
    received: list[tuple[float, dict[str, Any]]], t0: float, t1: float, name: str = SEGMENTS_NAME
) -> list[float]:
    """Arrival times in [t0, t1) of vertex updates of mesh `name`, from a browser's
    `received` list ((arrival monotonic time, message) pairs)."""
    return [
        t
        for t, m in received
        if t0 <= t < t1
        and m["type"] == "SceneNodeUpdateMessage"
        and m["name"] == name
        and "vertices" in m["updates"]
    ]


async def set_target_soon(live: LiveSystem, p: np.ndarray) -> None:
    """`Runtime.set_target` on the runtime's loop, awaited without blocking the caller's
    loop (a browser's reader keeps time-stamping what arrives meanwhile)."""
    future = asyncio.run_coroutine_threadsafe(live.runtime.set_target(p), live.loop)
    await asyncio.wrap_future(future)


async def circle_target(
    live: LiveSystem,
    seconds: float,
    radius_m: float = 0.02,
    period_s: float = 1.5,
    step_s: float = 0.05,
) -> None:
    """Move the target round a horizontal circle through `live.home` for `seconds`, a new
    target every `step_s` (as a drag or a REST client streams them), then back home."""
    t0 = time.monotonic()
    while (elapsed := time.monotonic() - t0) < seconds:
        angle = 2.0 * np.pi * elapsed / period_s
        offset = radius_m * np.array([np.cos(angle) - 1.0, np.sin(angle), 0.0])
        await set_target_soon(live, live.home + offset)
        await asyncio.sleep(step_s)
    await set_target_soon(live, live.home)


def wait_no_browser(live: LiveSystem, timeout_s: float = 10.0) -> None:
    """Until viser has seen every earlier browser go (its disconnects are asynchronous)."""
    viewer = live.viewer
    assert viewer is not None and viewer.server is not None
    server = viewer.server
    live.wait(lambda: not server.get_clients(), "no browser connected", timeout_s)


def wait_at_rest(live: LiveSystem, settle_s: float = 1.5, timeout_s: float = 60.0) -> None:
    """Until the tip has been within 5 mm of the target for `settle_s` (mocap noise is 0.5 mm;
    on a loaded machine stale-mocap holds let it drift by a few mm)."""
    since: list[float] = []

    def rested() -> bool:
        if live.tip_error_m() > 0.005:
            since.clear()
            return False
        if not since:
            since.append(time.monotonic())
        return time.monotonic() - since[0] >= settle_s

    live.wait(rested, "the arm at rest", timeout_s)
