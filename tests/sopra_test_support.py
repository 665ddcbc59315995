"""Helpers shared by tests in several directories: free loopback ports, polling,
`sopra bridge sim` children that are always stopped, an event loop that counts its
wake-ups from other threads, and a `Runtime` + `TaskRunner` served
on an asyncio loop in a background thread (as `sopra serve` composes them)."""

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
from collections.abc import Callable, Coroutine
from concurrent.futures import Future
from pathlib import Path
from typing import Any, TypeVar

import uvicorn

from control.description import load_description
from hw.messages import TelemetryState
from webapp.api.app import close_streams, create_app
from webapp.core.runtime import Runtime, ServeSettings
from webapp.core.task_runner import TaskRunner

REPO = Path(__file__).resolve().parents[1]
BRIDGE_SIM = [sys.executable, "-m", "webapp.cli", "bridge", "sim"]
"""`sopra bridge sim`, run by the test's own interpreter (the venv's)."""
T = TypeVar("T")


def resting_state(t_ns: int, **fields: Any) -> TelemetryState:
    """The telemetry state of the default arm (5 coordinates, 8 channels) at rest on its
    target below the mount, vented; `fields` replace any of its fields."""
    rest: dict[str, Any] = {
        "q": [0.0] * 5,
        "q_dot": [0.0] * 5,
        "tip_position_m": [0.0, 0.0, -0.3],
        "target_position_m": [0.0, 0.0, -0.3],
        "tip_error_m": 0.0,
        "pressure_pa": [0.0] * 8,
    }
    return TelemetryState(t_ns=t_ns, **{**rest, **fields})


def free_port() -> int:
    """A loopback TCP port that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class WakeCountingLoop(asyncio.SelectorEventLoop):
    """A real event loop that notes each wake-up from another thread."""

    def __init__(self) -> None:
        super().__init__()
        self.wakes: list[int] = []  # list.append is atomic across Zenoh's threads

    def call_soon_threadsafe(self, callback: Any, *args: Any, context: Any = None) -> Any:
        self.wakes.append(threading.get_ident())
        return super().call_soon_threadsafe(callback, *args, context=context)


def process_running(pid: int) -> bool:
    """The process exists and has not exited (a zombie waits only to be reaped)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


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


class BridgeProcess:
    """One `sopra bridge sim ARGS…` child: its Popen, its stderr (a file) and a sure stop."""

    def __init__(self, args: list[str], stderr_path: Path) -> None:
        self.stderr_path = stderr_path
        with stderr_path.open("wb") as stderr:
            self.proc = subprocess.Popen(
                [*BRIDGE_SIM, *args],
                cwd=REPO,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=stderr,
            )

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def stop(self) -> int:
        """SIGTERM, wait, then SIGKILL if it does not stop; the exit code."""
        if self.proc.poll() is None:
            try:
                self.proc.send_signal(signal.SIGTERM)
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        return self.proc.returncode


class ServerThread:
    """`Runtime` + `TaskRunner` on an asyncio loop in a daemon thread; the test thread calls
    into it with `run`/`call`. Subclasses add parts around them (`_up`, `_down`)."""

    what = "server"
    """How start-up errors name it."""
    start_timeout_s = 30.0
    join_timeout_s = 10.0

    def __init__(self, settings: ServeSettings, thread_name: str = "server-loop") -> None:
        self.settings = settings
        self.loop: asyncio.AbstractEventLoop | None = None
        self.runtime: Runtime | None = None
        self.runner: TaskRunner | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._main, name=thread_name, daemon=True)

    # --- from the test thread --------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()
        if not self._ready.wait(self.start_timeout_s):
            raise RuntimeError(
                f"{self.what} not ready in {self.start_timeout_s} s{self._diagnostics()}"
            )
        if self._error is not None:
            raise RuntimeError(f"{self.what} failed: {self._error!r}{self._diagnostics()}")

    def stop(self) -> None:
        if self.loop is not None and self._stop is not None and self._thread.is_alive():
            self.loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(self.join_timeout_s)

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

    def _diagnostics(self) -> str:
        """Appended to start-up errors (e.g. a child's stderr)."""
        return ""

    # --- on the server's thread ------------------------------------------------------------
    async def _up(self, runtime: Runtime, runner: TaskRunner) -> None:
        """Start the parts around the runtime; ready when it returns."""

    async def _down(self) -> None:
        """Stop them (before the runner and the runtime stop)."""

    async def _after(self) -> None:
        """Clean up after the runtime stopped."""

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
        try:
            await self._up(runtime, runner)
            self._ready.set()
            await self._stop.wait()
        finally:
            await self._down()
            runner_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await runner_task
            await runtime.stop()
            await self._after()


class LiveServer(ServerThread):
    """The API tests' live server: `ServerThread` + uvicorn on a free port, with a
    `sopra bridge sim` child so the arm is live (ready once it holds). `settings` override
    `ServeSettings` fields (a token, CORS origins, lease times)."""

    robot = f"apitest{os.getpid()}"
    """A robot id of this test run only, so no other Zenoh session interferes."""
    workspace_samples = 3000
    """Fewer than `sopra serve`'s default: the startup computation shares the planner thread
    with the tasks' reachability checks."""
    what = "live server"
    start_timeout_s = 45.0
    join_timeout_s = 20.0

    def __init__(self, stderr_path: Path, **settings: Any) -> None:
        self.api_port = free_port()
        self.zenoh_endpoint = f"tcp/127.0.0.1:{free_port()}"
        super().__init__(
            ServeSettings(
                api_port=self.api_port,
                viser_port=free_port(),
                zenoh_listen=(self.zenoh_endpoint,),
                robot=self.robot,
                workspace_samples=self.workspace_samples,
                **settings,
            ),
            thread_name="api-test-loop",
        )
        self.base_url = f"http://127.0.0.1:{self.api_port}"
        self.stderr_path = stderr_path
        self.app: Any = None
        self.bridge: BridgeProcess | None = None
        self._server: uvicorn.Server | None = None
        self._api_task: asyncio.Task[None] | None = None

    def free_lease(self) -> None:
        """Free the control lease, whoever holds it (as if it had lapsed)."""
        runtime = self.runtime
        assert runtime is not None

        def drop() -> None:
            held = runtime.lease.holder()
            if held is not None:
                runtime.lease.release(held.client)

        self.call(drop)

    def _diagnostics(self) -> str:
        with contextlib.suppress(OSError):
            text = self.stderr_path.read_text(errors="replace")
            return f"\nbridge stderr:\n{text[-3000:]}" if text else ""
        return ""

    async def _up(self, runtime: Runtime, runner: TaskRunner) -> None:
        self.bridge = BridgeProcess(
            ["--robot", self.robot, "--zenoh-connect", self.zenoh_endpoint], self.stderr_path
        )
        self.app = create_app(runtime, runner)
        server = self._server = uvicorn.Server(
            uvicorn.Config(self.app, host="127.0.0.1", port=self.api_port, log_level="warning")
        )
        api_task = self._api_task = asyncio.create_task(server.serve(), name="uvicorn")
        deadline = time.monotonic() + self.start_timeout_s - 5.0
        while not (server.started and runtime.control and runtime.control.mode == "holding"):
            if api_task.done():
                api_task.result()
            if not self.bridge.alive():
                raise RuntimeError(f"bridge exited with {self.bridge.proc.returncode}")
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"arm not live: mode {runtime.control.mode if runtime.control else None}"
                )
            await asyncio.sleep(0.05)

    async def _down(self) -> None:
        if self.app is not None:
            close_streams(self.app)
        if self._server is not None and self._api_task is not None:
            self._server.should_exit = True
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._api_task, 5.0)

    async def _after(self) -> None:
        if self.bridge is not None:
            await asyncio.get_running_loop().run_in_executor(None, self.bridge.stop)


class ServeProcess:
    """`sopra serve` as a user starts it (its simulated plant beside it) on free ports, its
    output in a file; `stop()` ends it whatever state it is in."""

    def __init__(self, data_dir: Path, robot: str, log_path: Path, *args: str) -> None:
        self.api_port, self.viser_port, zenoh_port = free_port(), free_port(), free_port()
        self.api = f"http://127.0.0.1:{self.api_port}"
        self.log_path = log_path
        with log_path.open("ab") as log:
            self.proc = subprocess.Popen(
                [
                    *[sys.executable, "-m", "webapp.cli", "serve", "--robot", robot],
                    *["--api-port", str(self.api_port), "--viser-port", str(self.viser_port)],
                    *["--zenoh-listen", f"tcp/127.0.0.1:{zenoh_port}"],
                    *["--data-dir", str(data_dir), *args],
                ],
                cwd=REPO,
                stdout=log,
                stderr=subprocess.STDOUT,
            )

    def output(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_live(self, timeout_s: float = 120.0) -> None:
        """Until the API answers with a live arm (mocap flowing, holding or running)."""
        import httpx

        deadline = time.monotonic() + timeout_s
        while True:
            if self.proc.poll() is not None:
                raise AssertionError(f"sopra serve exited:\n{self.output()[-3000:]}")
            with contextlib.suppress(httpx.HTTPError):
                health = httpx.get(f"{self.api}/api/health", timeout=2).json()
                if health.get("mocap_alive") and health.get("mode") in ("holding", "running"):
                    return
            if time.monotonic() > deadline:
                raise AssertionError(f"sopra serve had no live arm in {timeout_s} s")
            time.sleep(0.3)

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 30.0) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
