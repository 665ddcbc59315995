"""The bridge children `sopra serve --bridges` starts: which processes, connected where."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sopra_test_support import BridgeProcess

from webapp.core.bridges import BridgeChildren, bridge_commands, describe_bridges
from webapp.core.runtime import BRIDGE_SETS, ServeSettings
from webapp.core.scheduling import BRIDGE_PRIORITY, NOT_ASKED

ENDPOINT = "tcp/127.0.0.1:17001"


def _settings(bridges: tuple[str, ...], **kw: object) -> ServeSettings:
    return ServeSettings(zenoh_listen=(ENDPOINT,), robot="armx", bridges=bridges, **kw)


def _flag(argv: list[str], name: str) -> str:
    return argv[argv.index(name) + 1]


@pytest.mark.parametrize("bridges", BRIDGE_SETS, ids=lambda b: ",".join(b) or "none")
def test_each_set_starts_its_bridges_on_the_servers_wire(bridges: tuple[str, ...]) -> None:
    """Every child is a `sopra bridge KIND` of this robot, connected to the server's endpoint
    and ending with it; the emulator comes first with both real bridges on its ports."""
    argvs = bridge_commands(_settings(bridges, config_path=Path("arm.toml")), parent_pid=4242)
    kinds = [argv[argv.index("bridge") + 1] for argv in argvs]
    assert kinds == (["emulate", "festo", "qualisys"] if bridges == ("emulate",) else list(bridges))
    for argv in argvs:
        assert argv[:3] == [sys.executable, "-m", "webapp.cli"]
        assert _flag(argv, "--robot") == "armx" and _flag(argv, "--zenoh-connect") == ENDPOINT
        assert _flag(argv, "--config") == "arm.toml"
        if sys.platform.startswith("linux"):
            assert _flag(argv, "--parent-pid") == "4242"
        assert "--no-realtime" not in argv  # they ask for SCHED_FIFO, as the server does
    for argv in bridge_commands(_settings(bridges, realtime=False), parent_pid=4242):
        assert "--no-realtime" in argv  # `sopra serve --no-realtime` passes it on
    if bridges == ("emulate",):
        emulate, festo, qualisys = argvs
        assert _flag(festo, "--port") == _flag(emulate, "--modbus-port")
        assert _flag(qualisys, "--port") == _flag(emulate, "--qtm-port")
        assert _flag(festo, "--host") == _flag(qualisys, "--host") == "127.0.0.1"
    assert describe_bridges(bridges)


def test_a_server_listening_on_all_interfaces_gives_its_children_loopback() -> None:
    """--zenoh-listen tcp/0.0.0.0:P: the children connect to 127.0.0.1:P."""
    settings = ServeSettings(zenoh_listen=("tcp/0.0.0.0:17002",), bridges=("sim",))
    (argv,) = bridge_commands(settings, parent_pid=1)
    assert _flag(argv, "--zenoh-connect") == "tcp/127.0.0.1:17002"


def test_an_unknown_set_is_refused_naming_the_choices() -> None:
    """ServeSettings refuses a bridge set it cannot start (the CLI turns it into exit 2)."""
    with pytest.raises(ValueError, match="--bridges must be one of sim, emulate, festo,qualisys"):
        _settings(("sim", "festo"))


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--bridges", "warp"], "--bridges must be one of"),
        (["--no-sim", "--bridges", "sim"], "--no-sim and --bridges sim contradict each other"),
    ],
)
def test_the_command_line_refuses_a_bad_bridge_set(args: list[str], says: str) -> None:
    """`sopra serve` with a bad --bridges: exit 2 and one line saying what is wrong."""
    done = subprocess.run(
        [sys.executable, "-m", "webapp.cli", "serve", *args],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and says in done.stderr


@pytest.mark.parametrize("realtime", [True, False], ids=["realtime", "no-realtime"])
def test_a_bridge_runs_every_thread_under_the_scheduling_it_reports(
    realtime: bool, tmp_path: Path
) -> None:
    """`sopra bridge sim` asks for SCHED_FIFO `BRIDGE_PRIORITY` for the whole process (its
    Zenoh and plant threads inherit it) unless `--no-realtime`; it says which it got, and
    every thread runs under what it said (SCHED_OTHER where the OS refuses)."""
    args = ["--zenoh-connect", "tcp/127.0.0.1:9", "--robot", f"sched{os.getpid()}"]
    bridge = BridgeProcess(args if realtime else [*args, "--no-realtime"], tmp_path / "err")
    try:
        deadline = time.monotonic() + 60.0
        while "sopra bridge sim: robot" not in bridge.stderr():  # past the threads' start
            assert bridge.alive() and time.monotonic() < deadline, bridge.stderr()
            time.sleep(0.05)
        time.sleep(0.5)  # Zenoh's pools and the plant's thread are up
        said = next(line for line in bridge.stderr().splitlines() if "SCHED_" in line).split(
            ": ", 1
        )[1]
        threads = [int(t) for t in os.listdir(f"/proc/{bridge.pid}/task")]
        policies = {os.sched_getscheduler(t) for t in threads}
        priorities = {os.sched_getparam(t).sched_priority for t in threads}
        print(f"\n{said}: {len(threads)} threads, policies {policies}, priorities {priorities}")
        assert len(threads) > 2
        if said.startswith("SCHED_FIFO"):
            assert realtime and said == f"SCHED_FIFO {BRIDGE_PRIORITY}"
            assert policies == {os.SCHED_FIFO} and priorities == {BRIDGE_PRIORITY}
        else:
            assert said == NOT_ASKED if not realtime else "refused" in said
            assert policies == {os.SCHED_OTHER}
    finally:
        bridge.stop()


def _restart_times(children: BridgeChildren, restarts: int) -> tuple[list[float], list[str]]:
    """Call `check` every 20 ms until `restarts` restarts of child 0: its start times as the
    watcher took them (the first start, then each restart) [s, monotonic] and the lines.
    (A clock read after `check` would be late by each spawn's own time, which varies.)"""
    starts, lines = [children.started_s[0]], []
    deadline = time.monotonic() + 120.0
    while len(lines) < restarts:
        assert time.monotonic() < deadline, f"only {len(lines)} restarts in 120 s: {lines}"
        new = children.check()
        if new:
            starts.append(children.started_s[0])
            lines += new
        time.sleep(0.02)
    return starts, lines


def test_a_child_that_keeps_failing_waits_twice_as_long_each_time_up_to_the_most() -> None:
    """`BridgeChildren.check` restarts an exited child with the same argv, one line each
    time; each restart in a row waits twice as long after the last start as the one before,
    from `restart_every_s` up to `restart_max_s`. A running child is left alone."""
    failing = ["sh", "-c", "exit 3", "-", "nonesuch"]
    running = [sys.executable, "-c", "import time; time.sleep(60)"]
    children = BridgeChildren([failing, running], restart_every_s=0.25, restart_max_s=1.0)
    try:
        sleeper = children.procs[1]
        starts, lines = _restart_times(children, 5)
        gaps = [b - a for a, b in itertools.pairwise(starts)]
        print("gaps between starts [s]:", [round(g, 2) for g in gaps])
        for gap, least in zip(gaps, (0.25, 0.5, 1.0, 1.0, 1.0), strict=True):
            assert gap >= least, gaps
        assert max(gaps[3:]) < 2.0, f"the wait grew past restart_max_s: {gaps}"
        assert lines[0].startswith("sopra bridge nonesuch exited (code 3); started it again ")
        assert lines[-1] == (
            f"sopra bridge nonesuch exited (code 3); started it again "
            f"(restart 5, pid {children.procs[0].pid})"
        )
        assert children.restarts == [5, 0]
        assert children.procs[0].args == failing
        assert children.procs[1] is sleeper and sleeper.poll() is None
    finally:
        children.stop()
    assert all(proc.poll() is not None for proc in children.procs)


def test_a_child_that_ran_well_before_it_exited_waits_the_first_interval_again() -> None:
    """Exits after `ran_well_s` of running do not count as failures in a row: the wait stays
    at `restart_every_s` (doubling, the fourth restart would wait 2 s)."""
    lasting = ["sh", "-c", "sleep 0.4; exit 5", "-", "lasting"]
    children = BridgeChildren([lasting], restart_every_s=0.25, restart_max_s=60.0, ran_well_s=0.3)
    try:
        starts, _lines = _restart_times(children, 4)
        gaps = [b - a for a, b in itertools.pairwise(starts)]
        print("gaps between starts [s]:", [round(g, 2) for g in gaps])
        assert min(gaps) >= 0.4  # each ran its 0.4 s
        assert gaps[-1] < 2.0, f"the wait doubled though each run lasted ran_well_s: {gaps}"
    finally:
        children.stop()


def test_a_child_that_cannot_be_started_again_is_reported_and_tried_again(tmp_path: Path) -> None:
    """A restart that fails to spawn (here: the program is gone) gives a line, not an
    exception that would end `sopra serve`'s watcher, and is tried again later."""
    program = tmp_path / "bridge"
    program.write_text("#!/bin/sh\nexit 4\n")
    program.chmod(0o755)
    command = [str(program), "-", "-", "bridge", "gone"]
    children = BridgeChildren([command], restart_every_s=0.0)
    try:
        children.procs[0].wait(60)
        program.unlink()
        (line,) = children.check()
        assert line.startswith("sopra bridge gone exited (code 4); [Errno 2]")
        assert children.restarts == [0]
        (again,) = children.check()
        assert again == line
    finally:
        children.stop()
