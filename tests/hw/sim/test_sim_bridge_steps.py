"""The simulator's steps between wake-ups (hw/sim/bridge.py): every command counts from the
first step at or after its arrival, in order, however many arrive between two wake-ups; the
watchdog measures from the last one applied. In process, no Zenoh session (the link is not
started); times are the steps' monotonic stamps."""

from __future__ import annotations

from control.description import load_description
from hw.keys import Keys
from hw.messages import ValveCommand
from hw.session import ZenohSettings
from hw.sim.bridge import WATCHDOG_FAULT, BridgeSettings, SimBridge

MS = 1_000_000


def _bridge() -> SimBridge:
    return SimBridge(load_description(), ZenohSettings(), Keys("steps"), settings=BridgeSettings())


def _command(seq: int) -> ValveCommand:
    pressure = [100.0 * seq] * 6 + [0.0, 0.0]  # below the chamber limit for seq ≤ 600
    return ValveCommand(seq=seq, t_ns=seq, pressure_pa=pressure, gripper_closed=False)


def test_commands_at_1_khz_between_wake_ups_are_each_applied_at_their_step() -> None:
    """Commands arriving every 1 ms, 0.05 ms after each step (as if just after a wake-up
    boundary), handled in batches of 5 steps: each is applied at the step after it came, in
    order, and the watchdog never vents."""
    bridge = _bridge()
    applied: list[tuple[int, int]] = []
    for batch in range(40):  # 200 ms
        for k in range(5):  # the commands that arrive while the simulator sleeps
            seq = 5 * batch + k + 1
            bridge._commands.append((_command(seq), (5 * batch + k) * MS + MS // 20))
        for k in range(1, 6):  # then its steps since the last wake-up, in one go
            step_ns = (5 * batch + k) * MS
            bridge._apply_commands(step_ns)
            applied.append((step_ns, bridge.applied_seq))
            assert bridge.fault is None, step_ns
    # The command that arrived 0.05 ms after step n is in force from step n + 1.
    assert [seq for _t, seq in applied] == list(range(1, 201))
    assert bridge.plant.setpoint_pa[0] == 100.0 * 200  # the last one


def test_the_watchdog_vents_a_timeout_after_the_last_command_applied() -> None:
    """No command after the first: vented at the first step more than the timeout after it."""
    bridge = _bridge()
    timeout_ns = round(bridge.settings.valve_timeout_s * 1e9)
    bridge._commands.append((_command(1), 0))
    bridge._apply_commands(1 * MS)
    assert bridge.fault is None and bridge.applied_seq == 1
    bridge._apply_commands(timeout_ns)
    assert bridge.fault is None
    bridge._apply_commands(timeout_ns + 2 * MS)
    assert bridge.fault == WATCHDOG_FAULT
    assert not bridge.plant.setpoint_pa.any()
    bridge._commands.append((_command(2), timeout_ns + 3 * MS))  # a new valid command resumes
    bridge._apply_commands(timeout_ns + 4 * MS)
    assert bridge.fault is None and bridge.applied_seq == 2
