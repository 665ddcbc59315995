"""The Festo bridge (hw/festo/bridge.py) between a real Zenoh link on loopback (the test plays
the server with `hw.link.Link`) and the emulated terminal (pymodbus' own server, tracing
every request), in-process on one asyncio loop: the wire, the watchdog, losing the terminal.
A wrong map, the dry run and the command line are in test_festo_bridge_cli.py.

Time bounds scale with what this machine shows: the bridge's own tick period is measured
from the terminal's request log. Figures are printed (`pytest -s`).
"""

from __future__ import annotations

import asyncio
import itertools
import math
import time

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sopra_festo_helpers import (
    GRIPPER_MBAR,
    LAB,
    LIMIT_MBAR,
    N,
    expected_registers,
    rig,
    up,
    wait_until,
)

from hw.festo.bridge import NO_COMMAND_FAULT, WATCHDOG_FAULT
from hw.festo.terminal import setpoint_registers
from hw.messages import (
    MessageError,
    ValveState,
    decode_valve_state,
    encode,
    validate_valve_state,
)
from hw.sim.festo_terminal import FestoTerminal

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


def test_a_busy_answer_is_a_missed_answer_not_a_wrong_map() -> None:
    """Exception 6 (device busy) once: a missed answer (a fault on that tick's state), the
    token stays and the next answer clears it; busy for longer: lost like a silent terminal
    (not exit 2: the map is right), then back when it answers again."""

    async def main() -> None:
        async with rig() as r:

            def busy_faults() -> list[int]:
                return [i for i, (s, _) in enumerate(r.states) if "device busy" in (s.fault or "")]

            await up(r)
            r.terminal.busy(1)
            await wait_until(busy_faults, "a state naming the busy answer")
            first = busy_faults()[0]
            await wait_until(lambda: len(r.states) > first + 5, "states after it")
            assert r.link.valves_alive and not r.task.done()
            assert not any("device busy" in (s.fault or "") for s, _ in r.states[-3:])
            r.terminal.busy(1_000_000)
            await wait_until(lambda: not r.link.valves_alive, "the token gone")
            assert not r.task.done()
            r.terminal.busy(0)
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
