"""The API tests' live server: a real `Runtime`, `TaskRunner` and uvicorn on a free port, all
on one asyncio loop in a background thread, with a `sopra bridge sim` child so the arm is
live. Tests talk to it over HTTP from the test thread (httpx, sync)."""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Coroutine
from concurrent.futures import Future
from pathlib import Path
from typing import Any, TypeVar

import uvicorn

from control.description import load_description
from webapp.api.app import close_streams, create_app
from webapp.runtime import Runtime, ServeSettings
from webapp.tasks import TaskRunner

REPO = Path(__file__).resolve().parents[3]
ROBOT = f"apitest{os.getpid()}"
"""A robot id of this test run only, so no other Zenoh session interferes."""
BRIDGE_SIM = [sys.executable, "-m", "webapp.cli", "bridge", "sim"]
START_TIMEOUT_S = 45.0
WORKSPACE_SAMPLES = 3000
"""Fewer than `sopra serve`'s default: the startup computation shares the planner thread
with the tasks' reachability checks."""
T = TypeVar("T")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class LiveServer:
    """Runtime + runner + uvicorn on a loop in a thread; the bridge as a child process.
    `settings` override `ServeSettings` fields (a token, CORS origins, lease times)."""

    def __init__(self, stderr_path: Path, **settings: Any) -> None:
        self.api_port = free_port()
        self.zenoh_endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.settings = ServeSettings(
            api_port=self.api_port,
            viser_port=free_port(),
            zenoh_listen=(self.zenoh_endpoint,),
            robot=ROBOT,
            workspace_samples=WORKSPACE_SAMPLES,
            **settings,
        )
        self.base_url = f"http://127.0.0.1:{self.api_port}"
        self.stderr_path = stderr_path
        self.loop: asyncio.AbstractEventLoop | None = None
        self.runtime: Runtime | None = None
        self.runner: TaskRunner | None = None
        self.app: Any = None
        self.bridge: subprocess.Popen[bytes] | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._main, name="api-test-loop", daemon=True)

    # --- from the test thread --------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()
        if not self._ready.wait(START_TIMEOUT_S):
            raise RuntimeError(f"live server not ready in {START_TIMEOUT_S} s{self._bridge_log()}")
        if self._error is not None:
            raise RuntimeError(f"live server failed: {self._error!r}{self._bridge_log()}")

    def stop(self) -> None:
        if self.loop is not None and self._stop is not None and self._thread.is_alive():
            self.loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(20.0)

    def run(self, coro: Coroutine[Any, Any, T], timeout: float = 10.0) -> T:
        """Run a coroutine on the server's loop and return its result."""
        assert self.loop is not None
        fut: Future[T] = asyncio.run_coroutine_threadsafe(coro, self.loop)
        return fut.result(timeout)

    def call(self, fn: Callable[[], T], timeout: float = 10.0) -> T:
        """Call `fn()` on the server's loop thread and return its result."""

        async def wrapper() -> T:
            return fn()

        return self.run(wrapper(), timeout)

    def free_lease(self) -> None:
        """Free the control lease, whoever holds it (as if it had lapsed)."""
        runtime = self.runtime
        assert runtime is not None

        def drop() -> None:
            held = runtime.lease.holder()
            if held is not None:
                runtime.lease.release(held.client)

        self.call(drop)

    def _bridge_log(self) -> str:
        with contextlib.suppress(OSError):
            text = self.stderr_path.read_text(errors="replace")
            return f"\nbridge stderr:\n{text[-3000:]}" if text else ""
        return ""

    # --- on the server's thread ------------------------------------------------------------
    def _main(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as exc:
            self._error = exc
            self._ready.set()

    async def _serve(self) -> None:
        self.loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        runtime = self.runtime = Runtime(self.settings, load_description())
        await runtime.start()
        runner = self.runner = TaskRunner(runtime)
        runtime.tasks = runner
        runner_task = asyncio.create_task(runner.run(), name="task-runner")
        with self.stderr_path.open("wb") as stderr:
            self.bridge = subprocess.Popen(
                [*BRIDGE_SIM, "--robot", ROBOT, "--zenoh-connect", self.zenoh_endpoint],
                cwd=REPO,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=stderr,
            )
        self.app = create_app(runtime, runner)
        server = uvicorn.Server(
            uvicorn.Config(self.app, host="127.0.0.1", port=self.api_port, log_level="warning")
        )
        api_task = asyncio.create_task(server.serve(), name="uvicorn")
        try:
            deadline = time.monotonic() + START_TIMEOUT_S - 5.0
            while not (server.started and runtime.control and runtime.control.mode == "holding"):
                if api_task.done():
                    api_task.result()
                if self.bridge.poll() is not None:
                    raise RuntimeError(f"bridge exited with {self.bridge.returncode}")
                if time.monotonic() > deadline:
                    raise RuntimeError(
                        f"arm not live: mode {runtime.control.mode if runtime.control else None}"
                    )
                await asyncio.sleep(0.05)
            self._ready.set()
            await self._stop.wait()
        finally:
            close_streams(self.app)
            server.should_exit = True
            with contextlib.suppress(Exception):
                await asyncio.wait_for(api_task, 5.0)
            runner_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await runner_task
            await runtime.stop()
            await asyncio.get_running_loop().run_in_executor(None, self._stop_bridge)

    def _stop_bridge(self) -> None:
        if self.bridge is None or self.bridge.poll() is not None:
            return
        self.bridge.terminate()
        try:
            self.bridge.wait(5.0)
        except subprocess.TimeoutExpired:
            self.bridge.kill()
            self.bridge.wait(5.0)


def wait_for(predicate: Callable[[], Any], timeout: float, what: str, every: float = 0.05) -> Any:
    """Poll until `predicate()` is truthy; its value, or AssertionError naming `what`."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(every)
