"""`sopra serve`: the composition root. One asyncio process hosts the Zenoh link, the control
loop and the task runner (`Runtime`), uvicorn with the REST API and the landing page; viser
runs its own thread. By default `sopra bridge sim` runs as a child process, so the served path
always crosses the same wire as real hardware. Under `--data-dir`: the recordings (MCAP,
`webapp.core.recording`) and the task store (SQLite, `webapp.core.task_store`).

A bridge child that exits is started again (`webapp.core.bridges.BridgeChildren`).

SIGINT / SIGTERM: uvicorn stops accepting, the running task is interrupted (the arm holds),
the viewer and the child stop, the Zenoh session closes; ports are free afterwards.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import socket
import sqlite3
from collections.abc import Callable
from typing import Any

import uvicorn

from control.description import RobotDescription
from hw.session import SessionError
from webapp.core.access import is_loopback
from webapp.core.bridges import BridgeChildren, describe_bridges, start_bridges
from webapp.core.recording_recovery import Recovery, recover_directory
from webapp.core.runtime import Runtime, ServeSettings
from webapp.core.task_runner import TaskRunner
from webapp.core.task_store import TaskStore


class _Server(uvicorn.Server):
    """uvicorn without its own signal handling: `serve` owns SIGINT/SIGTERM."""

    @contextlib.contextmanager
    def capture_signals(self) -> Any:
        yield


class ServeError(RuntimeError):
    """The server cannot start (a port in use, …); the message says what to do."""


def check_port_free(host: str, port: int, flag: str) -> None:
    """Refuse a busy TCP port before anything starts (one clear message, not a traceback)."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError as exc:
            raise ServeError(
                f"cannot bind {host}:{port} ({exc.strerror}); is another sopra serve running? "
                f"Choose another port with {flag}."
            ) from None


def recover_recordings(settings: ServeSettings) -> list[tuple[str, str]]:
    """Make the recordings a crash left unfinished in `<data-dir>/recordings/` whole again
    (webapp/core/recording_recovery.py); (kind, line) for the event log of each."""
    notes = []
    for done in recover_directory(settings.data_dir / "recordings"):
        if isinstance(done, Recovery):
            notes.append(
                (
                    "recording",
                    f"recovered unfinished recording {done.path.name}: {done.messages} "
                    f"messages, indexed ({done.seconds:.2f} s)",
                )
            )
        else:
            path, why = done
            notes.append(("recording", f"could not recover {path.name}: {why}"))
    return notes


def open_data_dir(settings: ServeSettings, runtime: Runtime) -> TaskStore:
    """Start recording into `<data-dir>/recordings/` and open `<data-dir>/tasks.sqlite3`."""
    data_dir = settings.data_dir
    try:
        runtime.recorder.start(
            data_dir / "recordings",
            metadata={"robot": settings.robot, "rate_hz": str(settings.rate_hz)},
        )
        return TaskStore(data_dir / "tasks.sqlite3")
    except (OSError, sqlite3.Error) as exc:
        runtime.recorder.close()
        raise ServeError(
            f"cannot use the data directory {data_dir} ({exc}); choose another with --data-dir"
        ) from None


CHILD_CHECK_S = 1.0
"""How often `sopra serve` looks for a bridge child that exited [s]."""


async def _watch_children(
    children: BridgeChildren, runtime: Runtime, say: Callable[[str], None]
) -> None:
    """Start again each bridge child that exits, with an event and a line on the console."""
    while True:
        await asyncio.sleep(CHILD_CHECK_S)
        for line in children.check():
            runtime.event("link", line)
            say(f"sopra serve: {line}")


async def serve(
    settings: ServeSettings,
    description: RobotDescription,
    say: Callable[[str], None] = print,
) -> None:
    """Run until SIGINT or SIGTERM; raises ServeError when it cannot start."""
    from webapp.api.app import close_streams, create_app
    from webapp.viewer.viewer import Viewer

    if not settings.token and not is_loopback(settings.host):
        raise ServeError(
            f"--host {settings.host} is not a loopback address: an operator token is required "
            "(--token, or let `sopra serve` generate one)"
        )
    check_port_free(settings.host, settings.api_port, "--api-port")
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    runtime = Runtime(settings, description)
    recovered = recover_recordings(settings)  # before the recorder opens its new file
    store = open_data_dir(settings, runtime)
    runner = TaskRunner(runtime, store)
    runtime.tasks = runner
    viewer: Viewer | None = None
    children: BridgeChildren | None = None
    watch_task: asyncio.Task[None] | None = None
    runner_task: asyncio.Task[None] | None = None
    api_task: asyncio.Task[None] | None = None
    server: _Server | None = None
    app = None
    try:
        # Everything slow to set up comes before the control loop starts, so the loop's
        # commands never pause long enough for the bridge's watchdog to vent.
        viewer = Viewer(runtime, settings.host, settings.viser_port, settings.viewer_rate_hz)
        viewer.start()
        app = create_app(runtime, runner)
        try:
            await runtime.start()
        except SessionError as exc:
            raise ServeError(
                f"Zenoh: {exc}. Is another sopra serve running? Choose another endpoint with "
                "--zenoh-listen."
            ) from None
        for kind, line in recovered:
            runtime.event(kind, line)
        runner_task = asyncio.create_task(runner.run(), name="task-runner")
        children = start_bridges(settings)
        watch_task = asyncio.create_task(_watch_children(children, runtime, say), name="bridges")
        server = _Server(
            uvicorn.Config(
                app, host=settings.host, port=settings.api_port, log_level="warning", lifespan="on"
            )
        )
        api_task = asyncio.create_task(server.serve(), name="uvicorn")
        while not server.started and not api_task.done():
            await asyncio.sleep(0.05)
        if api_task.done():
            raise ServeError(f"the API server did not start on port {settings.api_port}")
        host = "localhost" if settings.host in ("127.0.0.1", "0.0.0.0", "::") else settings.host
        say(f"sopra serve: robot {settings.robot}, {describe_bridges(settings.bridges)}")
        say(f"  3D view   http://{host}:{viewer.port}/")
        say(f"  API       http://{host}:{settings.api_port}/   (docs: /docs)")
        say(f"  Zenoh     listening on {', '.join(settings.zenoh_listen) or 'nothing'}")
        say(f"  Data      {settings.data_dir}/ (recordings/*.mcap, tasks.sqlite3)")
        for _kind, line in recovered:
            say(f"            {line}")
        token = "operator token required for commands" if settings.token else "no token (loopback)"
        say(f"  Access    {token}; one commanding client at a time (GET /api/lease)")
        say("  Ctrl-C stops everything.")
        stop_wait = asyncio.create_task(stop.wait())
        await asyncio.wait({stop_wait, api_task}, return_when=asyncio.FIRST_COMPLETED)
        stop_wait.cancel()
    finally:
        if watch_task is not None:
            watch_task.cancel()  # no restarts while everything stops
        if server is not None and api_task is not None:
            if app is not None:
                close_streams(app)  # uvicorn waits for open responses, SSE streams included
            server.should_exit = True
            with contextlib.suppress(BaseException):
                await asyncio.wait_for(api_task, 5.0)
        if runner_task is not None:
            runner_task.cancel()
            with contextlib.suppress(BaseException):
                await runner_task
        if viewer is not None:
            viewer.stop()
        await runtime.stop()
        await loop.run_in_executor(None, runtime.recorder.close)
        store.close()
        if children is not None:
            await loop.run_in_executor(None, children.stop)
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
    say("sopra serve: stopped")
