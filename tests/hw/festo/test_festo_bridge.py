"""The Festo bridge (hw/festo/bridge.py) between a real Zenoh link on loopback (the test plays
the server with `hw.link.Link`) and the emulated terminal (pymodbus' own server, tracing
every request). In-process on one asyncio loop, except the signal tests, which run
`sopra bridge festo` as a subprocess.

Time bounds scale with what this machine shows: the bridge's own tick period is measured
from the terminal's request log. Figures are printed (`pytest -s`).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import io
import itertools
import logging
import math
import signal
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sopra_test_support import REPO, free_port

from control.description import RobotDescription, load_description
from hw.festo.bridge import (
    NO_COMMAND_FAULT,
    WATCHDOG_FAULT,
    dry_run_terminal,
    run_bridge,
)
from hw.festo.config import FestoSettings
from hw.festo.terminal import limits_mbar, setpoint_registers
from hw.keys import Keys
from hw.link import Link
from hw.messages import (
    MessageError,
    ValveCommand,
    ValveState,
    decode_valve_state,
    encode,
    validate_valve_state,
)
from hw.session import ZenohSettings
from hw.sim.festo_terminal import FestoTerminal, ServedRequest

KEYS = Keys()
DESCRIPTION = load_description()
N = DESCRIPTION.n_channels
LAB = FestoSettings(host="127.0.0.1")
LIMIT_MBAR = limits_mbar(DESCRIPTION.pressure_limits_pa)
GRIPPER_MBAR = min(LAB.gripper_closed_mbar, limits_mbar([DESCRIPTION.gripper.pressure_limit_pa])[0])
BRIDGE_FESTO = [sys.executable, "-m", "webapp.cli", "bridge", "festo"]


# --- the rig ----------------------------------------------------------------------------------


class Rig:
    """One terminal, one server-side Link and the bridge task, all on the running loop."""

    def __init__(self, terminal: FestoTerminal, link: Link, settings: FestoSettings) -> None:
        self.terminal = terminal
        self.link = link
        self.settings = settings
        self.states: list[tuple[ValveState, int]] = []
        self.alive: list[tuple[bool, int]] = []
        self.sent: list[tuple[ValveCommand, int]] = []
        self.task: asyncio.Task[int] | None = None
        self.stop = asyncio.Event()
        self._seq = 0

    def send(self, pressure_pa: list[float], gripper_closed: bool = False) -> ValveCommand:
        self._seq += 1
        cmd = ValveCommand(
            seq=self._seq,
            t_ns=time.time_ns(),
            pressure_pa=pressure_pa,
            gripper_closed=gripper_closed,
        )
        self.link.publish_valve_command(cmd)
        self.sent.append((cmd, time.monotonic_ns()))
        return cmd

    @contextlib.asynccontextmanager
    async def commanding(
        self, pressure_pa: list[float], period_s: float = 0.01, **kw: Any
    ) -> AsyncIterator[None]:
        """Send `pressure_pa` (mutable) every `period_s` until the block ends."""
        done = asyncio.Event()

        async def loop() -> None:
            while not done.is_set():
                self.send(list(pressure_pa), **kw)
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(done.wait(), period_s)

        task = asyncio.create_task(loop())
        try:
            yield
        finally:
            done.set()
            await task

    def writes(self, since_ns: int = 0) -> list[ServedRequest]:
        return [r for r in self.terminal.requests if r.function_code == 16 and r.t_ns >= since_ns]

    def state(self) -> ValveState:
        return self.states[-1][0]

    def tick_p99_s(self) -> float:
        """p99 interval between the bridge's writes seen so far [s] (its real tick period)."""
        t = np.array([r.t_ns for r in self.writes()], dtype=float) * 1e-9
        assert len(t) > 20, "too few ticks to measure"
        return float(np.percentile(np.diff(t), 99))

    async def bridge_exit(self, timeout_s: float = 10.0) -> int:
        assert self.task is not None
        return await asyncio.wait_for(self.task, timeout_s)


async def wait_until(pred: Callable[[], Any], what: str, timeout_s: float = 10.0) -> int:
    """Poll `pred` every 2 ms; the monotonic time [ns] it first held."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.002)
    return time.monotonic_ns()


@contextlib.asynccontextmanager
async def rig(
    *,
    start_terminal: bool = True,
    description: RobotDescription = DESCRIPTION,
    tau_s: float | None = 0.005,
    **overrides: Any,
) -> AsyncIterator[Rig]:
    """Terminal on a free port (started unless asked not to), Link listening on a free port,
    and `run_bridge` connecting to both with LAB settings plus `overrides`."""
    port = free_port()
    terminal = FestoTerminal(LAB, port=port, tau_s=tau_s)
    if start_terminal:
        await terminal.start()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    holder: list[Rig] = []

    def on_alive(name: str, alive: bool) -> None:
        if name == "valves":
            holder[0].alive.append((alive, time.monotonic_ns()))

    link = Link(
        ZenohSettings.server(endpoint),
        KEYS,
        N,
        asyncio.get_running_loop(),
        on_valve_state=lambda s, t: holder[0].states.append((s, t)),
        on_alive=on_alive,
    )
    settings = dataclasses.replace(LAB, port=port, **overrides)
    r = Rig(terminal, link, settings)
    holder.append(r)
    link.start()
    try:
        r.task = asyncio.create_task(
            run_bridge(
                settings,
                ZenohSettings.bridge(endpoint),
                KEYS,
                description=description,
                stop=r.stop,
            )
        )
        yield r
    finally:
        r.stop.set()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(r.task, 10.0)
        link.close()
        await r.terminal.stop()


async def up(r: Rig) -> None:
    """Wait until the bridge's token is there and its state flows."""
    await wait_until(lambda: r.link.valves_alive and len(r.states) > 5, "the bridge up")


def expected_registers(pressure_pa: list[float], gripper_closed: bool = False) -> list[int]:
    """What the lab's terminal must receive: mbar, clamped, rounded, at the lab's valves."""
    regs = [0] * 16
    for valve, p, limit in zip(LAB.channel_valves, pressure_pa, LIMIT_MBAR, strict=True):
        regs[valve] = min(limit, max(0, round(p / 100))) if math.isfinite(p) else 0
    regs[LAB.gripper_valve] = GRIPPER_MBAR if gripper_closed else 0
    return regs


# --- the wire to the terminal -----------------------------------------------------------------


def test_each_tick_is_one_fc16_at_40003_and_one_fc03_at_45395() -> None:
    """Only FC16×16 at 40003 and FC03×48 at 45395, unit 255, alternating, zeros first."""

    async def main() -> None:
        async with rig() as r:
            await up(r)
            await asyncio.sleep(1.0)
            reqs = r.terminal.requests
            kinds = {(q.unit_id, q.function_code, q.address, q.count) for q in reqs}
            assert kinds == {(255, 16, 40003, 16), (255, 3, 45395, 48)}
            codes = [q.function_code for q in reqs]
            assert codes[0] == 16 and reqs[0].values == (0,) * 16
            assert all(a != b for a, b in itertools.pairwise(codes)), "not alternating"
            writes = r.writes()
            rate = (len(writes) - 1) / ((writes[-1].t_ns - writes[0].t_ns) * 1e-9)
            t_half = time.monotonic_ns() - 500_000_000
            state_rate = sum(1 for _, t in r.states if t >= t_half) / 0.5
            print(
                f"\nticks {rate:.0f} Hz (asked {LAB.rate_hz:g}), p99 tick "
                f"{r.tick_p99_s() * 1e3:.1f} ms, valves/state {state_rate:.0f} Hz"
            )
            assert 0.5 * LAB.rate_hz < rate < 1.1 * LAB.rate_hz
            assert state_rate >= 50.0
            assert r.state().fault == NO_COMMAND_FAULT and r.state().seq == 0

    asyncio.run(main())


def test_commands_reach_their_valves_clamped_and_state_reports_the_actuals() -> None:
    """Commands land clamped at the lab's valves; the state echoes seq, actuals, diagnostics."""
    pressure_pa = [12345.0, -5000.0, 1e9, 0.0, 30049.0, 30051.0, 50000.0, 150000.0]

    async def main() -> None:
        async with rig() as r:
            await up(r)
            r.terminal.set_diagnostic(list(range(16)))
            async with r.commanding(pressure_pa, gripper_closed=True):
                await wait_until(
                    lambda: r.state().fault is None and r.state().seq > 3, "a healthy state"
                )
                await asyncio.sleep(0.1)  # the emulator's 5 ms lag settles
                want = expected_registers(pressure_pa, gripper_closed=True)
                assert r.writes()[-1].values == tuple(want)
                np.testing.assert_array_equal(r.terminal.setpoints_mbar(), want)
                state = r.state()
                sent_seqs = {c.seq for c, _ in r.sent}
                assert state.seq in sent_seqs
                measured_mbar = [want[v] for v in LAB.channel_valves]
                np.testing.assert_allclose(
                    state.pressure_pa, np.array(measured_mbar) * 100, atol=100
                )
                assert state.diagnostic == list(LAB.channel_valves)
                assert want[6] == GRIPPER_MBAR == 300
                print(f"\nregisters {want}")

    asyncio.run(main())


@settings(max_examples=500, deadline=None)
@given(
    pressure_pa=st.lists(
        st.floats(allow_nan=True, allow_infinity=True)
        | st.floats(-1e3, 3e5)
        | st.sampled_from([-0.0, 49.999, 50.0, 50.001, 59999.0, 60049.0, 60050.0, 1e308]),
        min_size=N,
        max_size=N,
    ),
    gripper_mbar=st.integers(-(2**20), 2**20),
)
def test_setpoint_registers_never_leave_zero_to_limit(
    pressure_pa: list[float], gripper_mbar: int
) -> None:
    """Any value (negative, huge, inf, NaN) maps to the nearest integer in [0, limit]."""
    regs = setpoint_registers(LAB, pressure_pa, LIMIT_MBAR, gripper_mbar)
    assert len(regs) == 16 and all(type(v) is int for v in regs)
    for valve, p, limit in zip(LAB.channel_valves, pressure_pa, LIMIT_MBAR, strict=True):
        assert 0 <= regs[valve] <= limit
        if math.isfinite(p):
            assert abs(regs[valve] - min(max(p / 100, 0), limit)) <= 0.5
        else:
            assert regs[valve] == (limit if p > 0 else 0)
    assert 0 <= regs[LAB.gripper_valve] <= 0xFFFF
    unused = set(range(16)) - set(LAB.used_valves)
    assert all(regs[v] == 0 for v in unused)


def test_no_register_on_the_wire_ever_leaves_zero_to_limit() -> None:
    """Under random extreme commands every register written is in [0, its valve's limit]."""
    rng = np.random.default_rng(7)
    extremes = [-1e300, -1e9, -1.0, 0.0, 1e-300, 49.0, 51.0, 59999.0, 60000.0, 6.1e4, 1e300]

    def command() -> list[float]:
        kind = rng.integers(3)
        if kind == 0:
            values = rng.choice(extremes, N)
        elif kind == 1:
            values = rng.normal(0, 1e5, N)
        else:
            values = 10.0 ** rng.uniform(-3, 300, N) * rng.choice([-1, 1], N)
        return [float(v) for v in values]

    limit_of = dict(zip(LAB.channel_valves, LIMIT_MBAR, strict=True)) | {6: GRIPPER_MBAR}

    async def main() -> None:
        async with rig() as r:
            await up(r)
            t0 = time.monotonic_ns()
            for _ in range(300):
                r.send(command(), gripper_closed=bool(rng.integers(2)))
                await asyncio.sleep(0.002)
            await asyncio.sleep(0.05)
            writes = r.writes(t0)
            assert len(writes) > 50
            for w in writes:
                assert w.values is not None
                for valve, value in enumerate(w.values):
                    assert 0 <= value <= limit_of.get(valve, 0), (valve, w)
            assert any(w.values and max(w.values) > 0 for w in writes), "nothing applied"
            print(f"\n{len(writes)} writes checked, none outside [0, limit]")

    asyncio.run(main())


def test_the_diagnostic_field_is_optional_and_checked() -> None:
    """valves/state's `diagnostic` is absent unless set, else 8 integers in [0, 65535]."""
    plain = ValveState(seq=1, t_ns=2, pressure_pa=[0.0] * N)
    assert b"diagnostic" not in encode(plain)
    with_diag = msgspec.structs.replace(plain, diagnostic=[0, 1, 2, 3, 4, 5, 6, 0xFFFF])
    assert decode_valve_state(encode(with_diag), N) == with_diag
    for bad in ([0] * 7, [0] * 7 + [0x10000], [0] * 7 + [-1], [0] * 7 + [1.5]):
        with pytest.raises(MessageError, match="diagnostic"):
            validate_valve_state(msgspec.structs.replace(plain, diagnostic=bad), N)


# --- the watchdog -----------------------------------------------------------------------------


def test_a_stale_command_gives_zeros_within_the_watchdog_and_a_tick() -> None:
    """Commands stop: zeros (and the fault) from 100 to 150 ms after the last; the next resumes."""
    setpoint = [30000.0, 0.0, 20000.0, 0.0, 30000.0, 0.0, 0.0, 80000.0]

    async def main() -> None:
        async with rig() as r:
            await up(r)
            async with r.commanding(setpoint):
                await wait_until(lambda: r.state().fault is None, "commands applied")
                await asyncio.sleep(0.3)
            last_sent_ns = r.sent[-1][1]
            await asyncio.sleep(0.4)
            zeros = [w for w in r.writes(last_sent_ns) if not any(w.values or ())]
            assert zeros, "never zeroed"
            zero_ms = (zeros[0].t_ns - last_sent_ns) * 1e-6
            tick_s = r.tick_p99_s()
            bound_ms = LAB.watchdog_s * 1e3 + max(50.0, 5 * tick_s * 1e3)
            print(
                f"\nzeros {zero_ms:.1f} ms after the last command (bound {bound_ms:.0f} ms, "
                f"p99 tick {tick_s * 1e3:.1f} ms)"
            )
            assert LAB.watchdog_s * 1e3 <= zero_ms < bound_ms
            # Until then the last command is held; from then on only zeros.
            assert all(
                any(w.values or ()) for w in r.writes(last_sent_ns) if w.t_ns < zeros[0].t_ns
            )
            assert all(not any(w.values or ()) for w in r.writes(zeros[0].t_ns))
            assert r.state().fault == WATCHDOG_FAULT
            async with r.commanding(setpoint):
                await wait_until(lambda: r.state().fault is None, "resumed", 2.0)
                await wait_until(lambda: any(r.writes()[-1].values or ()), "written again", 2.0)

    asyncio.run(main())


# --- losing the terminal ----------------------------------------------------------------------


def test_a_killed_terminal_faults_withdraws_the_token_and_reconnects_to_zeros() -> None:
    """Killed: fault, token gone < 250 ms; back: token back, zeros until a command after it."""
    a = [20000.0] * 6 + [0.0, 50000.0]
    b = [10000.0] * 6 + [30000.0, 0.0]

    async def main() -> None:
        # A long watchdog keeps command A fresh through the outage: only the rule "a command
        # received after the reconnection" can keep it off the valves.
        async with rig(watchdog_s=5.0) as r:
            await up(r)
            async with r.commanding(a):
                await wait_until(lambda: r.terminal.setpoints_mbar().any(), "A applied")
                await asyncio.sleep(0.2)
            tick_s = r.tick_p99_s()
            n_states = len(r.states)
            t_kill = time.monotonic_ns()
            await r.terminal.stop()
            fault_ns = await wait_until(
                lambda: any(s.fault and "lost" in s.fault for s, _ in r.states[n_states:]),
                "a lost-terminal fault",
            )
            gone_ns = await wait_until(lambda: not r.link.valves_alive, "the token gone")
            bound_ms = max(250.0, 2 * LAB.timeout_s * 1e3 + 10 * tick_s * 1e3)
            fault_ms, gone_ms = (fault_ns - t_kill) * 1e-6, (gone_ns - t_kill) * 1e-6
            print(
                f"\nkilled: fault after {fault_ms:.0f} ms, token gone after {gone_ms:.0f} ms "
                f"(bound {bound_ms:.0f} ms); fault: {r.state().fault}"
            )
            assert fault_ms < bound_ms and gone_ms < bound_ms
            await asyncio.sleep(0.3)  # a few failed reconnections
            assert not r.link.valves_alive

            back = FestoTerminal(LAB, port=r.settings.port, tau_s=0.005)
            r.terminal = back
            await back.start()
            await wait_until(lambda: r.link.valves_alive, "the token back", 5.0)
            await asyncio.sleep(0.3)
            assert r.writes() and all(not any(w.values or ()) for w in r.writes())
            assert r.state().fault == NO_COMMAND_FAULT
            t_b = time.monotonic_ns()
            async with r.commanding(b):
                await wait_until(lambda: r.state().fault is None, "B applied", 2.0)
                await asyncio.sleep(0.05)
            assert r.writes()[-1].values == tuple(expected_registers(b))
            assert all(w.t_ns >= t_b for w in r.writes() if any(w.values or ()))
            assert [alive for alive, _ in r.alive] == [True, False, True]

    asyncio.run(main())


def test_a_hung_terminal_is_declared_lost_after_two_missed_answers() -> None:
    """No answers on an open connection: lost after two timeouts; answers bring it back."""

    async def main() -> None:
        async with rig() as r:
            await up(r)
            await asyncio.sleep(0.2)
            tick_s = r.tick_p99_s()
            t0 = time.monotonic_ns()
            r.terminal.freeze()
            gone_ns = await wait_until(lambda: not r.link.valves_alive, "the token gone")
            gone_ms = (gone_ns - t0) * 1e-6
            bound_ms = max(250.0, 2 * LAB.timeout_s * 1e3 + 10 * tick_s * 1e3)
            print(f"\nhung: token gone after {gone_ms:.0f} ms (bound {bound_ms:.0f} ms)")
            assert 2 * LAB.timeout_s * 1e3 * 0.9 <= gone_ms < bound_ms
            # The state published with the loss may arrive just after the liveliness change.
            await wait_until(lambda: "Festo terminal lost" in (r.state().fault or ""), "fault", 1.0)
            r.terminal.thaw()
            await wait_until(lambda: r.link.valves_alive, "the token back", 5.0)

    asyncio.run(main())


def test_started_before_the_terminal_it_keeps_trying_then_comes_up() -> None:
    """No terminal at start: faulted state, no token, retrying; once it listens: up, zeros."""

    async def main() -> None:
        async with rig(start_terminal=False) as r:
            await wait_until(lambda: len(r.states) > 20, "states while unreachable")
            assert not r.link.valves_alive
            assert "unreachable" in (r.state().fault or "")
            assert r.task is not None and not r.task.done()
            await r.terminal.start()
            await wait_until(lambda: r.link.valves_alive, "the token", 5.0)
            assert r.writes()[0].values == (0,) * 16

    asyncio.run(main())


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


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_writes_zeros_then_exits_0(sig: signal.Signals, tmp_path: Path) -> None:
    """`sopra bridge festo` on SIGTERM/SIGINT: its last write is all zeros, then exit 0."""
    setpoint = [25000.0] * 6 + [0.0, 100000.0]

    async def main() -> None:
        terminal = FestoTerminal(LAB, tau_s=0.005)
        await terminal.start()
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        link = Link(ZenohSettings.server(endpoint), KEYS, N, asyncio.get_running_loop())
        link.start()
        stderr_path = tmp_path / "bridge.stderr"
        args = ["--host", "127.0.0.1", "--port", str(terminal.port), "--zenoh-connect", endpoint]
        proc = spawn(args, stderr_path)
        try:
            seq = 0
            deadline = time.monotonic() + 60.0  # a loaded machine starts it slowly
            while not terminal.setpoints_mbar().any():
                assert time.monotonic() < deadline, stderr_path.read_text()
                assert proc.poll() is None, stderr_path.read_text()
                seq += 1
                link.publish_valve_command(
                    ValveCommand(
                        seq=seq, t_ns=time.time_ns(), pressure_pa=setpoint, gripper_closed=True
                    )
                )
                await asyncio.sleep(0.01)
            proc.send_signal(sig)
            # Keep commanding until it exits: the zeros are the bridge's, not its watchdog's.
            deadline = time.monotonic() + 30.0
            while proc.poll() is None and time.monotonic() < deadline:
                seq += 1
                link.publish_valve_command(
                    ValveCommand(
                        seq=seq, t_ns=time.time_ns(), pressure_pa=setpoint, gripper_closed=True
                    )
                )
                await asyncio.sleep(0.01)
            code = await asyncio.to_thread(proc.wait, 30)
            err = stderr_path.read_text()
            assert code == 0, err
            writes = [r for r in terminal.requests if r.function_code == 16]
            assert writes[-1].values == (0,) * 16, err
            assert any(w.values == tuple(expected_registers(setpoint, True)) for w in writes)
            assert not terminal.setpoints_mbar().any()
            print(f"\n{sig.name}: exit {code}; stderr tail: {err.strip().splitlines()[-1]}")
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
            link.close()
            await terminal.stop()

    asyncio.run(main())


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
