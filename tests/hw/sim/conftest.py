"""Fixtures for the simulated plant's tests: the robot description, a free loopback endpoint
and `sopra bridge sim` subprocesses that are always terminated
(`sopra_test_support.BridgeProcess`)."""

from __future__ import annotations

import socket
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from sopra_test_support import BRIDGE_SIM, BridgeProcess

from control.description import RobotDescription, load_description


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
