"""`festo_cycle_us`: one bridge cycle to the emulated Festo terminal beside bare pymodbus, and
the bridge's sustained tick rate, in one run.

Ours: the bridge's own cycle code (hw/festo/terminal.py) — setpoint registers from a command
[Pa], one FC16, one FC03, decoding the inputs. Baseline: `write_registers` +
`read_holding_registers` of the same sizes on a second pymodbus client. Both talk to one
emulator server (hw/sim/festo_terminal.py) in a child process, the way a terminal is another
device; cycles alternate between the two so both see the same load. Then the real bridge
(`FestoBridge`, Zenoh session on loopback, no peer) runs at `rate_hz` for `seconds` and its
own counters give the fraction of late ticks.

`python -m webapp.bench.festo_cycle serve` is the emulator process (prints its port, serves
until stdin closes).
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np
from pymodbus.client import AsyncModbusTcpClient

from control.description import RobotDescription, load_description
from hw.festo.bridge import FestoBridge, TickStats
from hw.festo.config import FestoSettings
from hw.festo.terminal import FestoCycle, decode_inputs, limits_mbar, setpoint_registers
from hw.keys import Keys
from hw.session import ZenohSettings
from webapp.bench.children import end_by_stdin
from webapp.bench.loop import FloorProcess


@dataclass(frozen=True)
class FestoCycleBench:
    """One cycle's time [µs] beside bare pymodbus, and a sustained run's lateness."""

    p50: float
    """Median of one bridge cycle (registers, FC16, FC03, decode) [µs]."""
    p99: float
    baseline_p50: float
    """Median of a bare pymodbus FC16 + FC03 to the same server [µs]."""
    baseline_p99: float
    ratio_p50: float
    """p50 / baseline_p50 (goal ≤ 1.3)."""
    cycles: int
    """Cycles timed of each kind."""
    rate_hz: float
    """Rate of the sustained run [Hz]."""
    run_s: float
    ticks: int
    """Ticks the bridge ran in the sustained run."""
    late_fraction: float
    """Ticks whose work ran past the next tick's start, per tick run."""
    skipped: int
    """Ticks skipped after late ones."""
    floor_fraction: float
    """The machine's floor in the same window: late wake-ups of a bare process ticking at
    `rate_hz` beside it, per tick."""

    def format_report(self) -> str:
        achieved_hz = self.ticks / self.run_s if self.run_s > 0 else 0.0
        return "\n".join(
            [
                f"festo cycle (FC16 + FC03, emulator in a child process, {self.cycles} each):",
                f"  bridge  p50 {self.p50:8.0f} µs   p99 {self.p99:8.0f} µs",
                f"  bare    p50 {self.baseline_p50:8.0f} µs   p99 {self.baseline_p99:8.0f} µs"
                f"   ratio p50 {self.ratio_p50:.2f} (goal ≤ 1.3)",
                f"  sustained {self.rate_hz:g} Hz for {self.run_s:g} s: {self.ticks} ticks "
                f"({achieved_hz:.1f} Hz), late {self.late_fraction:.2%} "
                f"({round(self.late_fraction * self.ticks)}), skipped {self.skipped}; "
                f"the machine's floor beside it {self.floor_fraction:.2%} (goal: late ≤ floor "
                f"+ 0.1 point)",
            ]
        )


def serve_emulator() -> None:
    """The emulator process: the lab's map on a free loopback port until stdin closes."""
    from hw.sim.festo_terminal import FestoTerminal

    async def main() -> None:
        terminal = FestoTerminal(FestoSettings(host="127.0.0.1"), tau_s=0.01, record=False)
        await terminal.start()
        print(terminal.port, flush=True)
        await asyncio.get_running_loop().run_in_executor(None, sys.stdin.read)
        await terminal.stop()

    asyncio.run(main())


CYCLE_TIMEOUT_S = 1.0
"""How long both clients wait for an answer while cycles are timed [s]: a slow cycle on a
starved machine is a sample, not the end of the bench (the bridge's own 50 ms stays for the
sustained run, where a late answer is what it counts)."""


async def _cycles(settings: FestoSettings, description: RobotDescription, cycles: int) -> dict:
    settings = dataclasses.replace(settings, timeout_s=CYCLE_TIMEOUT_S)
    limit = limits_mbar(description.pressure_limits_pa)
    rng = np.random.default_rng(0)
    commands = [[float(p) for p in rng.uniform(0, 7e4, description.n_channels)] for _ in range(64)]
    ours = FestoCycle(settings)
    await ours.connect()
    bare = AsyncModbusTcpClient(
        settings.host, port=settings.port, timeout=settings.timeout_s, retries=0
    )
    if not await bare.connect():
        raise RuntimeError(f"bare client cannot connect to {settings.host}:{settings.port}")
    s = settings
    samples: dict[str, list[float]] = {"ours": [], "bare": []}

    async def once_ours(i: int) -> None:
        registers = setpoint_registers(s, commands[i % 64], limit, 0)
        await ours.write(registers)
        decode_inputs(s, await ours.read())

    precomputed = [setpoint_registers(s, c, limit, 0) for c in commands]

    async def once_bare(i: int) -> None:
        await bare.write_registers(s.out_wire_address, precomputed[i % 64], device_id=s.unit_id)
        await bare.read_holding_registers(s.in_wire_address, count=s.in_count, device_id=s.unit_id)

    kinds = {"ours": once_ours, "bare": once_bare}
    try:
        for i in range(100):  # warm up both connections
            await once_ours(i)
            await once_bare(i)
        for i in range(cycles):
            for kind in ("ours", "bare") if i % 2 else ("bare", "ours"):
                t0 = time.perf_counter_ns()
                await kinds[kind](i)
                samples[kind].append((time.perf_counter_ns() - t0) / 1e3)
    finally:
        ours.close()
        bare.close()
    o, b = np.array(samples["ours"]), np.array(samples["bare"])
    return {
        "p50": float(np.median(o)),
        "p99": float(np.percentile(o, 99)),
        "baseline_p50": float(np.median(b)),
        "baseline_p99": float(np.percentile(b, 99)),
        "ratio_p50": float(np.median(o) / np.median(b)),
        "cycles": int(o.size),
    }


async def _sustained(
    settings: FestoSettings, description: RobotDescription, seconds: float
) -> tuple[TickStats, TickStats, float]:
    """The bridge's counters once it ticks and `seconds` later, and the machine's floor over
    the same window: the miss fraction of a bare process ticking at the same rate."""
    # An isolated Zenoh peer: the bridge publishes its state to nobody, as cheap as to a server.
    bridge = FestoBridge(settings, description, ZenohSettings(), Keys("bench"))
    stop = asyncio.Event()
    task = asyncio.create_task(bridge.run(stop))
    deadline = time.monotonic() + 10.0
    while bridge.stats.exchanges == 0:  # connected and ticking
        if task.done() or time.monotonic() > deadline:
            stop.set()
            raise RuntimeError(f"the bridge did not start (exit {await task})")
        await asyncio.sleep(0.01)
    floor = FloorProcess(settings.rate_hz, seconds, realtime=False)
    try:
        await floor.start()
        before = bridge.stats
        await asyncio.sleep(seconds)
        after = bridge.stats
        floor_fraction = float((await floor.result())["deadline_miss_fraction"])
    finally:
        floor.close()
        stop.set()
        await task
    return before, after, floor_fraction


def bench_festo_cycle(
    cycles: int = 2000, seconds: float = 30.0, rate_hz: float = 200.0
) -> FestoCycleBench:
    """Time `cycles` bridge cycles and as many bare ones, then run the bridge at `rate_hz`
    for `seconds`; against an emulator child process on loopback."""
    emulator = subprocess.Popen(
        [sys.executable, "-m", "webapp.bench.festo_cycle", "serve"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert emulator.stdout is not None
        port = int(emulator.stdout.readline())
        settings = dataclasses.replace(
            FestoSettings(), host="127.0.0.1", port=port, rate_hz=rate_hz
        )
        description = load_description()

        async def main() -> tuple[dict, tuple[TickStats, TickStats, float]]:
            timed = await _cycles(settings, description, cycles)
            return timed, await _sustained(settings, description, seconds)

        timed, (before, after, floor_fraction) = asyncio.run(main())
    finally:
        end_by_stdin(emulator, 5.0)
    ticks = after.ticks - before.ticks
    return FestoCycleBench(
        **timed,
        rate_hz=rate_hz,
        run_s=seconds,
        ticks=ticks,
        late_fraction=(after.late - before.late) / ticks if ticks else 1.0,
        skipped=after.skipped - before.skipped,
        floor_fraction=floor_fraction,
    )


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m webapp.bench.festo_cycle")
    sub = parser.add_subparsers(dest="cmd", required=True)
    sub.add_parser("serve", help="the emulator process (prints its port)")
    sub.add_parser("run", help="run the benchmark and print its report")
    args = parser.parse_args()
    if args.cmd == "serve":
        serve_emulator()
    else:
        print(bench_festo_cycle().format_report())


if __name__ == "__main__":
    main()
