"""The Festo bridge (hw/festo/bridge.py) refusing a wrong map, its dry run, and
`sopra bridge festo` as a subprocess: signals and exit codes. The rig and the lab's settings
are in sopra_festo_helpers.py; figures are printed (`pytest -s`).
"""

from __future__ import annotations

import asyncio
import dataclasses
import io
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from sopra_festo_helpers import (
    BRIDGE_FESTO,
    DESCRIPTION,
    KEYS,
    LAB,
    N,
    expected_registers,
    rig,
)
from sopra_test_support import REPO, free_port

from hw.festo.bridge import dry_run_terminal, run_bridge
from hw.link import Link
from hw.messages import ValveCommand
from hw.session import ZenohSettings
from hw.sim.festo_terminal import FestoTerminal

# --- a wrong map ------------------------------------------------------------------------------


WRONG = {
    "outputs one-based": ({"out_address": 0}, "FC16", "wire address 2"),
    "inputs past the map": ({"in_offset": 50}, "FC03", "wire address 45442"),
}


@pytest.mark.parametrize(("overrides", "fc", "where"), WRONG.values(), ids=WRONG.keys())
def test_a_wrong_map_exits_2_naming_the_function_code_and_address(
    overrides: dict[str, Any], fc: str, where: str, caplog: pytest.LogCaptureFixture
) -> None:
    """Exception 2 from the terminal: exit 2, one line naming FC and wire address, no token."""

    async def main() -> None:
        async with rig(**overrides) as r:
            assert await r.bridge_exit() == 2
            assert not any(alive for alive, _ in r.alive)

    with caplog.at_level(logging.ERROR, logger="hw.festo"):
        asyncio.run(main())
    lines = [rec.getMessage() for rec in caplog.records if "refused" in rec.getMessage()]
    assert lines, caplog.text
    print(f"\n{lines[0]}")
    assert fc in lines[0] and where in lines[0] and "exception 2" in lines[0]
    assert "\n" not in lines[0]


def test_a_map_that_does_not_fit_the_description_exits_2(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """channel_valves with fewer valves than the description has channels: exit 2, named."""

    async def main() -> int:
        return await run_bridge(
            dataclasses.replace(LAB, channel_valves=(0, 1, 2)),
            ZenohSettings(),
            KEYS,
            description=DESCRIPTION,
        )

    with caplog.at_level(logging.ERROR, logger="hw.festo"):
        assert asyncio.run(main()) == 2
    assert "bridge.festo.channel_valves: need 8 valves" in caplog.text


# --- dry run ----------------------------------------------------------------------------------


def test_a_dry_run_reads_prints_the_map_and_writes_nothing() -> None:
    """Dry run: FC03 only, never FC16; prints channel → valve → registers, limit, actual."""

    async def main() -> None:
        terminal = FestoTerminal(LAB)
        await terminal.start()
        terminal.set_actual_mbar([float(10 * v) for v in range(16)])
        out = io.StringIO()
        try:
            settings = dataclasses.replace(LAB, port=terminal.port)
            assert await dry_run_terminal(settings, DESCRIPTION, out) == 0
            assert {r.function_code for r in terminal.requests} == {3}
            assert not terminal.setpoints_mbar().any()
        finally:
            await terminal.stop()
        text = out.getvalue()
        print("\n" + text)
        rows = {line[:16].strip(): line[16:].split() for line in text.splitlines()[2:]}
        assert rows["seg1 chamber 1"] == ["2", "40005", "45401", "600", "20"]
        assert rows["PAM"] == ["7", "40010", "45416", "2000", "70"]
        assert rows["gripper"][:3] == ["6", "40009", "45413"]

    asyncio.run(main())


def test_a_dry_run_without_a_terminal_exits_1(caplog: pytest.LogCaptureFixture) -> None:
    """Dry run against a port nobody listens on: exit 1 and a line saying it cannot connect."""
    settings = dataclasses.replace(LAB, port=free_port())
    with caplog.at_level(logging.ERROR, logger="hw.festo"):
        assert asyncio.run(dry_run_terminal(settings, DESCRIPTION, io.StringIO())) == 1
    assert "cannot connect" in caplog.text


# --- the command line: signals, exit codes ----------------------------------------------------


def spawn(args: list[str], stderr_path: Path) -> subprocess.Popen[bytes]:
    with stderr_path.open("wb") as stderr:
        return subprocess.Popen(
            [*BRIDGE_FESTO, *args],
            cwd=REPO,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=stderr,
        )


SETPOINT = [25000.0] * 6 + [0.0, 100000.0]


class Held:
    """An emulated terminal and the server's side of Zenoh, sending `SETPOINT` on demand;
    `args` are the bridge's flags to reach both."""

    def __init__(self) -> None:
        self.terminal = FestoTerminal(LAB, tau_s=0.005)
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.link: Link | None = None
        self.seq = 0

    @property
    def args(self) -> list[str]:
        port = str(self.terminal.port)
        return ["--host", "127.0.0.1", "--port", port, "--zenoh-connect", self.endpoint]

    async def __aenter__(self) -> Held:
        await self.terminal.start()
        self.link = Link(ZenohSettings.server(self.endpoint), KEYS, N, asyncio.get_running_loop())
        self.link.start()
        return self

    async def __aexit__(self, *_exc: object) -> None:
        assert self.link is not None
        self.link.close()
        await self.terminal.stop()

    async def command_while(self, holds: Callable[[], bool], timeout_s: float, why: str) -> None:
        """Send `SETPOINT` every 10 ms while `holds()`; AssertionError(why) on timeout."""
        assert self.link is not None
        deadline = time.monotonic() + timeout_s
        while holds():
            assert time.monotonic() < deadline, why
            self.seq += 1
            cmd = ValveCommand(
                seq=self.seq, t_ns=time.time_ns(), pressure_pa=SETPOINT, gripper_closed=True
            )
            self.link.publish_valve_command(cmd)
            await asyncio.sleep(0.01)

    def writes(self) -> list[tuple[int, ...]]:
        return [r.values for r in self.terminal.requests if r.function_code == 16]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_writes_zeros_then_exits_0(sig: signal.Signals, tmp_path: Path) -> None:
    """`sopra bridge festo` on SIGTERM/SIGINT: its last write is all zeros, then exit 0."""

    async def main() -> None:
        async with Held() as held:
            stderr_path = tmp_path / "bridge.stderr"
            proc = spawn(held.args, stderr_path)
            try:
                # A loaded machine starts it slowly.
                await held.command_while(
                    lambda: not held.terminal.setpoints_mbar().any() and proc.poll() is None,
                    60.0,
                    "the bridge never wrote the setpoints",
                )
                assert proc.poll() is None, stderr_path.read_text()
                proc.send_signal(sig)
                # Keep commanding until it exits: the zeros are the bridge's, not its watchdog's.
                await held.command_while(lambda: proc.poll() is None, 30.0, "it did not exit")
                code = await asyncio.to_thread(proc.wait, 30)
                err = stderr_path.read_text()
                assert code == 0, err
                assert held.writes()[-1] == (0,) * 16, err
                assert tuple(expected_registers(SETPOINT, True)) in held.writes()
                assert not held.terminal.setpoints_mbar().any()
                print(f"\n{sig.name}: exit {code}; stderr tail: {err.strip().splitlines()[-1]}")
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait(5)

    asyncio.run(main())


def test_a_parent_killed_with_sigkill_still_gets_zeros_written(tmp_path: Path) -> None:
    """`--parent-pid` as `sopra serve` starts it: the parent dies by kill -9 (no chance to stop
    its children) while the bridge holds pressures; the bridge writes zeros and exits on its
    own, without waiting for its watchdog (it gets SIGTERM when the parent dies)."""
    pid_path = tmp_path / "bridge.pid"
    err_path = tmp_path / "bridge.pid.err"
    # The parent: starts the bridge with its own pid as --parent-pid, then only waits.
    parent_code = (
        "import os, subprocess, sys, time\n"
        "cmd = sys.argv[2:] + ['--parent-pid', str(os.getpid())]\n"
        "with open(sys.argv[1] + '.err', 'wb') as err:\n"
        "    p = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,"
        " stderr=err)\n"
        "open(sys.argv[1], 'w').write(str(p.pid))\n"
        "time.sleep(600)\n"
    )

    async def main() -> None:
        async with Held() as held:
            parent = subprocess.Popen(
                [sys.executable, "-c", parent_code, str(pid_path), *BRIDGE_FESTO, *held.args],
                cwd=REPO,
            )
            bridge_pid: int | None = None
            try:
                await held.command_while(
                    lambda: not held.terminal.setpoints_mbar().any(),
                    60.0,  # a loaded machine starts it slowly
                    "the bridge never wrote the setpoints",
                )
                bridge_pid = int(pid_path.read_text())
                parent.kill()
                parent.wait(5)
                # Keep commanding: the zeros must come from the parent's death, not the watchdog.
                pid = bridge_pid
                await held.command_while(lambda: _alive(pid), 30.0, "the bridge did not exit")
                err = err_path.read_text()
                assert held.writes()[-1] == (0,) * 16, err
                assert "zeros written" in err, err
            finally:
                if parent.poll() is None:
                    parent.kill()
                    parent.wait(5)
                if bridge_pid is not None and _alive(bridge_pid):
                    os.kill(bridge_pid, signal.SIGKILL)

    asyncio.run(main())


def _alive(pid: int) -> bool:
    """Whether `pid` runs (an orphan is reaped by init, so a zombie does not linger long)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[1][0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


def test_the_command_line_exits_2_on_a_map_the_terminal_refuses(tmp_path: Path) -> None:
    """`sopra bridge festo` with a map the terminal refuses: exit 2, stderr names FC16 at 3."""
    wrong = tmp_path / "wrong.toml"
    shipped = (REPO / "urdf" / "sopra.toml").read_text()
    wrong.write_text(shipped.replace("out_address = 40001 ", "out_address = 1 "))

    async def main() -> None:
        terminal = FestoTerminal(LAB)
        await terminal.start()
        port, endpoint = str(terminal.port), f"tcp/127.0.0.1:{free_port()}"
        args = ["--config", str(wrong), "--host", "127.0.0.1", "--port", port]
        proc = spawn([*args, "--zenoh-connect", endpoint], tmp_path / "wrong.stderr")
        try:
            code = await asyncio.to_thread(proc.wait, 90)
        finally:
            if proc.poll() is None:
                proc.kill()
            await terminal.stop()
        err = (tmp_path / "wrong.stderr").read_text()
        assert code == 2, err
        assert "FC16" in err and "wire address 3 " in err and "exception 2" in err, err

    asyncio.run(main())


BAD_ARGS = {
    "port out of range": (["--port", "70000"], "--port: must be an integer in [1, 65535]"),
    "unit id out of range": (["--unit-id", "300"], "--unit-id: must be an integer in [0, 255]"),
    "bad table value": ([], "bridge.festo.out_offset: must be an integer"),
}


@pytest.mark.parametrize(("args", "expected"), BAD_ARGS.values(), ids=BAD_ARGS.keys())
def test_the_command_line_exits_2_on_a_bad_flag_or_table(
    args: list[str], expected: str, tmp_path: Path
) -> None:
    """A bad flag or [bridge.festo] value: exit 2 and one stderr line naming it."""
    bad = tmp_path / "arm.toml"
    bad.write_text(
        (REPO / "urdf" / "sopra.toml").read_text().replace("out_offset = 2 ", "out_offset = -2 ")
    )
    config = ["--config", str(bad)] if not args else []
    result = subprocess.run(
        [*BRIDGE_FESTO, *config, *args], cwd=REPO, capture_output=True, text=True, timeout=90
    )
    assert result.returncode == 2, result.stderr
    assert expected in result.stderr, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
