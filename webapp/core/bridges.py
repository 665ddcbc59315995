"""The bridge processes `sopra serve` starts beside itself (`--bridges`): the simulator, the
hardware emulator with both real bridges, or the real bridges. Each is a child process on the
Zenoh wire; none of them is imported here (docs/architecture.md, "Rooms")."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

from webapp.core.runtime import ServeSettings

CHILD_STOP_S = 3.0
"""How long a child may take to stop on SIGTERM before it is killed [s]."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on `host` that was free a moment ago (the child binds it soon after)."""
    with socket.socket() as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def bridge_commands(settings: ServeSettings, parent_pid: int) -> list[list[str]]:
    """argv of each bridge child for `settings.bridges`, connected to the server's first
    listen endpoint; with `--parent-pid`, each ends when this process ends, even by kill -9
    (`webapp.core.lifetime`; Linux only)."""
    if not settings.bridges:
        return []
    listen = settings.zenoh_listen[0] if settings.zenoh_listen else None
    if listen is None:
        raise ValueError("the bridges need the server to listen (--zenoh-listen)")
    endpoint = listen.replace("0.0.0.0", "127.0.0.1").replace("[::]", "127.0.0.1")
    common = ["--robot", settings.robot, "--zenoh-connect", endpoint]
    if not settings.realtime:
        common.append("--no-realtime")
    if sys.platform.startswith("linux"):  # PR_SET_PDEATHSIG; elsewhere SIGTERM stops them
        common += ["--parent-pid", str(parent_pid)]
    if settings.config_path is not None:
        common += ["--config", str(settings.config_path)]
    bridge = [sys.executable, "-m", "webapp.cli", "bridge"]
    plant = ["--plant", settings.plant, "--rod-links", str(settings.rod_links)]
    if settings.bridges == ("emulate",):
        modbus, qtm = free_port(), free_port()
        return [
            [
                *bridge,
                "emulate",
                *common,
                *plant,
                "--modbus-port",
                str(modbus),
                "--qtm-port",
                str(qtm),
            ],
            [*bridge, "festo", *common, "--host", "127.0.0.1", "--port", str(modbus)],
            [*bridge, "qualisys", *common, "--host", "127.0.0.1", "--port", str(qtm)],
        ]
    return [
        [*bridge, name, *common, *(plant if name == "sim" else [])] for name in settings.bridges
    ]


def start_bridges(settings: ServeSettings) -> list[subprocess.Popen[bytes]]:
    """Start the bridge children. Linux signals a child when the *thread* that started it
    ends: call this from the thread that serves to the end."""
    return [subprocess.Popen(cmd) for cmd in bridge_commands(settings, os.getpid())]


def describe_bridges(bridges: tuple[str, ...]) -> str:
    """What the server drives, in the start-up banner's words."""
    if bridges == ("sim",):
        return "simulated plant (sopra bridge sim)"
    if bridges == ("emulate",):
        return (
            "emulated hardware: the simulated plant behind Modbus TCP and QTM RT, driven by "
            "sopra bridge festo and sopra bridge qualisys"
        )
    if bridges:
        return "real hardware (sopra bridge " + ", sopra bridge ".join(bridges) + ")"
    return "bridges started elsewhere (none started here)"


def stop_children(procs: list[subprocess.Popen[bytes]]) -> None:
    """SIGTERM to each child still running, last started first (a real valve bridge writes
    its zeros while the emulated terminal it drives is still up); SIGKILL if one hangs."""
    for proc in reversed(procs):
        if proc.poll() is not None:
            continue
        proc.terminate()
        try:
            proc.wait(CHILD_STOP_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(CHILD_STOP_S)
