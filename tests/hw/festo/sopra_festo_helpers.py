"""Helpers of the Festo bridge's tests: the lab's settings and limits, and the rig (the
emulated terminal, a server-side `hw.link.Link` and `run_bridge`, on the running loop)."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
import sys
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

import numpy as np
from sopra_test_support import free_port

from control.description import RobotDescription, load_description
from hw.festo.bridge import run_bridge
from hw.festo.config import FestoSettings
from hw.festo.terminal import limits_mbar
from hw.keys import Keys
from hw.link import Link
from hw.messages import ValveCommand, ValveState
from hw.session import ZenohSettings
from hw.sim.festo_terminal import FestoTerminal, ServedRequest

KEYS = Keys()
DESCRIPTION = load_description()
N = DESCRIPTION.n_channels
LAB = FestoSettings(host="127.0.0.1")
LIMIT_MBAR = limits_mbar(DESCRIPTION.pressure_limits_pa)
GRIPPER_MBAR = min(LAB.gripper_closed_mbar, limits_mbar([DESCRIPTION.gripper.pressure_limit_pa])[0])
BRIDGE_FESTO = [sys.executable, "-m", "webapp.cli", "bridge", "festo"]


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
