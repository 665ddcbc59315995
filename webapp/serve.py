"""`sopra serve`: the composition root. One asyncio process hosts the Zenoh link, the control
loop and the task runner (`Runtime`), uvicorn with the REST API and the landing page; viser
runs its own thread. By default `sopra bridge sim` runs as a child process, so the served path
always crosses the same wire as real hardware.

SIGINT / SIGTERM: uvicorn stops accepting, the running task is interrupted (the arm holds),
the viewer and the child stop, the Zenoh session closes; ports are free afterwards.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import subprocess
import sys
from collections.abc import Callable
from typing import Any

import uvicorn

from control.description import RobotDescription
from webapp.runtime import Runtime, ServeSettings
from webapp.tasks import TaskRunner

CHILD_STOP_S = 3.0


class _Server(uvicorn.Server):
    """uvicorn without its own signal handling: `serve` owns SIGINT/SIGTERM."""

    @contextlib.contextmanager
    def capture_signals(self) -> Any:
        yield


def start_sim_bridge(settings: ServeSettings) -> subprocess.Popen[bytes]:
    """`sopra bridge sim` connected to the server's first listen endpoint."""
    listen = settings.zenoh_listen[0] if settings.zenoh_listen else None
    if listen is None:
        raise ValueError("the simulated bridge needs the server to listen (--zenoh-listen)")
    endpoint = listen.replace("0.0.0.0", "127.0.0.1").replace("[::]", "127.0.0.1")
    cmd = [sys.executable, "-m", "webapp.cli", "bridge", "sim", "--robot", settings.robot]
    cmd += ["--zenoh-connect", endpoint]
    if settings.config_path is not None:
        cmd += ["--config", str(settings.config_path)]
    return subprocess.Popen(cmd)


def stop_child(proc: subprocess.Popen[bytes] | None) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(CHILD_STOP_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(CHILD_STOP_S)


async def serve(
    settings: ServeSettings,
    description: RobotDescription,
    say: Callable[[str], None] = print,
) -> None:
    """Run until SIGINT or SIGTERM."""
    from webapp.api.app import create_app
    from webapp.viewer.viewer import Viewer

    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    runtime = Runtime(settings, description)
    await runtime.start()
    runner = TaskRunner(runtime)
    runtime.tasks = runner
    runner_task = asyncio.create_task(runner.run(), name="task-runner")
    child = start_sim_bridge(settings) if settings.sim else None
    viewer = Viewer(runtime, host=settings.host, port=settings.viser_port)
    viewer.start()
    app = create_app(runtime, runner)
    server = _Server(
        uvicorn.Config(
            app, host=settings.host, port=settings.api_port, log_level="warning", lifespan="on"
        )
    )
    api_task = asyncio.create_task(server.serve(), name="uvicorn")
    try:
        while not server.started and not api_task.done():
            await asyncio.sleep(0.05)
        if api_task.done():
            api_task.result()  # raises the bind error, e.g. port in use
        host = "localhost" if settings.host in ("127.0.0.1", "0.0.0.0", "::") else settings.host
        say(
            f"sopra serve: robot {settings.robot}, {'simulated plant' if child else 'real bridges'}"
        )
        say(f"  3D view   http://{host}:{viewer.port}/")
        say(f"  API       http://{host}:{settings.api_port}/   (docs: /docs)")
        say(f"  Zenoh     listening on {', '.join(settings.zenoh_listen) or 'nothing'}")
        say("  Ctrl-C stops everything.")
        stop_wait = asyncio.create_task(stop.wait())
        await asyncio.wait({stop_wait, api_task}, return_when=asyncio.FIRST_COMPLETED)
        stop_wait.cancel()
    finally:
        server.should_exit = True
        with contextlib.suppress(Exception):
            await asyncio.wait_for(api_task, 5.0)
        runner_task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await runner_task
        viewer.stop()
        await runtime.stop()
        await loop.run_in_executor(None, stop_child, child)
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
    say("sopra serve: stopped")
