"""Fixtures for the simulated plant's tests: the robot description, a free loopback endpoint
and `sopra bridge sim` subprocesses that are always terminated."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from control.description import RobotDescription, load_description

REPO = Path(__file__).resolve().parents[3]
BRIDGE_SIM = [sys.executable, "-m", "webapp.cli", "bridge", "sim"]
"""`sopra bridge sim`, run by the test's own interpreter (the venv's)."""


class BridgeProcess:
    """One `sopra bridge sim` child: its Popen, its stderr (a file) and a sure stop."""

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


@pytest.fixture(scope="session")
def description() -> RobotDescription:
    """The default robot description (urdf/sopra.toml)."""
    return load_description()


@pytest.fixture
def endpoint() -> str:
    """A loopback TCP endpoint on a port that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


@pytest.fixture(scope="session")
def bridge_command() -> list[str]:
    """argv of `sopra bridge sim` through this interpreter (no flags)."""
    return list(BRIDGE_SIM)


@pytest.fixture
def spawn_bridge(tmp_path: Path) -> Iterator[Callable[..., BridgeProcess]]:
    """Start `sopra bridge sim ARGS…` (stderr to a file in tmp_path); stopped after the test."""
    procs: list[BridgeProcess] = []

    def spawn(*args: str) -> BridgeProcess:
        procs.append(BridgeProcess(list(args), tmp_path / f"bridge{len(procs)}.stderr"))
        return procs[-1]

    try:
        yield spawn
    finally:
        for proc in reversed(procs):
            proc.stop()
