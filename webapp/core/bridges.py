"""The bridge processes `sopra serve` starts beside itself (`--bridges`): the simulator, the
hardware emulator with both real bridges, or the real bridges. Each is a child process on the
Zenoh wire; none of them is imported here (docs/architecture.md, "Rooms")."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

from webapp.core.runtime import ServeSettings

CHILD_STOP_S = 3.0
"""How long a child may take to stop on SIGTERM before it is killed [s]."""
RESTART_EVERY_S = 5.0
"""A child that exits is started again, but no sooner than this after its last start: one
that fails at once restarts every few seconds, not in a tight loop [s]."""
RESTART_MAX_S = 60.0
"""A child that keeps failing waits twice as long before each restart, up to this [s]: a
bridge that cannot reach its hardware fills the event log with one line a minute, not 12."""
RAN_WELL_S = 60.0
"""A child that ran this long before it exited waits `RESTART_EVERY_S` again [s]."""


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


class BridgeChildren:
    """The bridge children of `sopra serve`, each started again when it exits on its own.

    Linux signals a child when the *thread* that started it ends: create, `check` and
    restart them from the thread that serves to the end. A restarted valve bridge starts
    vented and the server has latched its loss, so the arm stays vented until
    POST /api/reset (docs/architecture.md, "Processes and threads")."""

    def __init__(
        self,
        commands: list[list[str]],
        restart_every_s: float = RESTART_EVERY_S,
        restart_max_s: float = RESTART_MAX_S,
        ran_well_s: float = RAN_WELL_S,
    ) -> None:
        self.commands = commands
        self.restart_every_s = restart_every_s
        self.restart_max_s = restart_max_s
        self.ran_well_s = ran_well_s
        self.procs = [subprocess.Popen(cmd) for cmd in commands]
        self.started_s = [time.monotonic()] * len(commands)
        """Per child: when it was last started [s, monotonic] (the restart waits count from it)."""
        self._wait_s = [0.0] * len(commands)
        """Per child: the wait before its last restart (0 before any) [s]."""
        self._due_s: list[float | None] = [None] * len(commands)
        """Per child that has exited: when it may start again (None while it runs) [s]."""
        self.restarts = [0] * len(commands)

    @staticmethod
    def name(command: list[str]) -> str:
        """`sopra bridge <kind>` of a command from `bridge_commands`."""
        return f"sopra bridge {command[4]}"

    def check(self) -> list[str]:
        """Start again each child that has exited; a line for the event log for each.

        The first restart comes no sooner than `restart_every_s` after the child's last
        start; each exit in a row within `ran_well_s` of its start doubles that wait, up to
        `restart_max_s`."""
        lines = []
        for i, proc in enumerate(self.procs):
            code = proc.poll()
            if code is None:
                continue
            now = time.monotonic()
            due = self._due_s[i]
            if due is None:  # seen exited for the first time
                last = self._wait_s[i]
                if not last or now - self.started_s[i] >= self.ran_well_s:
                    wait = self.restart_every_s
                else:  # doubled, never past the most (no exponent to overflow in a long run)
                    wait = min(2.0 * last, self.restart_max_s)
                self._wait_s[i] = wait
                due = self._due_s[i] = self.started_s[i] + wait
            if now < due:
                continue
            self.started_s[i] = now
            try:
                self.procs[i] = subprocess.Popen(self.commands[i])
            except OSError as exc:  # tried again after the same wait; the watcher goes on
                self._due_s[i] = now + self._wait_s[i]
                lines.append(f"{self.name(self.commands[i])} exited (code {code}); {exc}")
                continue
            self._due_s[i] = None
            self.restarts[i] += 1
            lines.append(
                f"{self.name(self.commands[i])} exited (code {code}); started it again "
                f"(restart {self.restarts[i]}, pid {self.procs[i].pid})"
            )
        return lines

    def stop(self) -> None:
        """`stop_children` of the current children."""
        stop_children(self.procs)


def start_bridges(settings: ServeSettings) -> BridgeChildren:
    """Start the bridge children (see `BridgeChildren` for the thread to call it from)."""
    return BridgeChildren(bridge_commands(settings, os.getpid()))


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
