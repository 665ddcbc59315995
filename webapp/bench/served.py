"""`sopra bench --only served`: what the served system costs on this machine.

Starts `sopra serve` with its simulator, waits until it is ready, then measures two phases
of `seconds` each: idle (no browser), and with one viewer client reading every frame (the
websocket client a browser is to viser, no rendering). Per phase: CPU of the server and of
`sopra bridge sim` [% of one core, from /proc], the loop's deadline misses beside the
machine's floor (a bare process ticking at the loop's rate and priority over the same
window), the loop's compute p50 beside an isolated control step measured in the same run
(back to back; alone at the loop's rate and priority; and alone at that rate busy-waiting
between steps: on a VM a step a period after the last costs 2–4× a warm one whether the CPU
slept or spun meanwhile, a floor the served process cannot remove) and, inside that
compute, the served estimate + controller step (the isolated step's work) beside it,
stale-mocap holds per minute, and the frames and bytes the viewer client received.
"""

from __future__ import annotations

import asyncio
import os
import subprocess
import time
from dataclasses import dataclass
from typing import Any

from control import load_robot
from webapp.bench.api_load import _viewer_client, get_json, served
from webapp.bench.loop import FloorProcess, bench_control_step

PHASE_STEPS_COVERED = 0.9
"""The share of a phase's ticks its compute figure covers, the newest, asked for as the
phase ends: the margin keeps the window inside the phase when the loop ran fewer steps
than ticks (a late step skips ticks) or the request came late (the loop's own window of
20 000 steps spans the phases before it)."""


def _cpu_s(pid: int) -> float:
    """User + system CPU time of a process so far [s] (Linux /proc)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


@dataclass(frozen=True)
class ServedPhase:
    """One phase of the served bench."""

    name: str
    seconds: float
    server_cpu_pct: float
    """CPU of the `sopra serve` process [% of one core]."""
    sim_cpu_pct: float
    """CPU of its `sopra bridge sim` child [% of one core]."""
    steps: int
    misses: int
    deadline_miss_fraction: float
    floor_fraction: float
    """Late wake-ups of a bare process ticking beside it at the same rate and priority."""
    compute_p50_us: float
    """The loop's step compute p50 over the phase's own steps [µs]."""
    compute_steps: int
    """The steps that figure covers (`PHASE_STEPS_COVERED` of the phase's ticks)."""
    step_p50_us: float | None
    """Inside that compute, the estimate + controller step p50 [µs]: the work the isolated
    step times, over the covered steps that took a fresh frame (None if none did)."""
    stale_holds_per_min: float
    viewer_frames_per_s: float
    viewer_kbytes_per_s: float


@dataclass(frozen=True)
class ServedBench:
    """Both phases, and the isolated step measured in the same run."""

    rate_hz: float
    scheduling: str
    isolated_step_p50_us: float
    """The control step back to back in this process [µs] (`bench_control_step`)."""
    paced_step_p50_us: float
    """The same step alone, one per loop period at the loop's priority [µs]."""
    busy_step_p50_us: float
    """The same under normal scheduling, with a busy wait between the steps instead of a
    sleep [µs]: near `paced_step_p50_us`, the cost of a cold step is not the wake-up's."""
    idle: ServedPhase
    one_viewer: ServedPhase
    isolate_cpu: int | None = None
    """`sopra serve --isolate-cpu` of the run, None without."""

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ServedBench:
        """The inverse of `dataclasses.asdict` (the `--json` document back)."""
        phases = {k: ServedPhase(**d[k]) for k in ("idle", "one_viewer")}
        return cls(**{**d, **phases})

    def format_report(self) -> str:
        isolation = "" if self.isolate_cpu is None else f" --isolate-cpu {self.isolate_cpu}"
        lines = [
            f"served system (sopra serve{isolation} + sopra bridge sim, SIMULATION; loop "
            f"{self.rate_hz:g} Hz, {self.scheduling}); isolated control step p50 "
            f"{self.isolated_step_p50_us:.0f} µs "
            f"back to back, {self.paced_step_p50_us:.0f} µs alone at {self.rate_hz:g} Hz "
            f"({self.busy_step_p50_us:.0f} µs busy-waiting between steps instead of sleeping)"
        ]
        for p in (self.idle, self.one_viewer):
            lines.append(
                f"  {p.name:10} {p.seconds:g} s: CPU serve {p.server_cpu_pct:5.1f} %, bridge sim "
                f"{p.sim_cpu_pct:5.1f} % (of one core); misses {p.deadline_miss_fraction:.2%} "
                f"({p.misses} of {p.steps}), floor {p.floor_fraction:.2%}; compute p50 "
                f"{p.compute_p50_us:.0f} µs (×{p.compute_p50_us / self.isolated_step_p50_us:.2f} "
                f"the isolated step, ×{p.compute_p50_us / self.paced_step_p50_us:.2f} the paced "
                f"one), of which estimate + controller step {_step_share(p, self)}; "
                f"stale holds {p.stale_holds_per_min:.1f}/min; viewer "
                f"{p.viewer_frames_per_s:.0f} frames/s, {p.viewer_kbytes_per_s:.0f} kB/s"
            )
        return "\n".join(lines)


def _step_share(phase: ServedPhase, bench: ServedBench) -> str:
    """The served step beside the same step measured alone, for the report."""
    if phase.step_p50_us is None:
        return "not measured (no fresh frame)"
    step = phase.step_p50_us
    return (
        f"{step:.0f} µs (×{step / bench.isolated_step_p50_us:.2f} back to back, "
        f"×{step / bench.paced_step_p50_us:.2f} paced)"
    )


async def _phase(
    name: str,
    pids: tuple[int, int],
    api_port: int,
    viser_port: int | None,
    seconds: float,
    rate_hz: float,
    realtime: bool,
) -> ServedPhase:
    stop = asyncio.Event()
    received: list[int] = []
    viewer = None
    if viser_port is not None:
        viewer = asyncio.create_task(_viewer_client(viser_port, stop, received))
        await asyncio.sleep(2.0)  # past the connect-time backlog of the scene
        received.clear()
    floor = FloorProcess(rate_hz, seconds, realtime)
    try:
        await floor.start()
        before = get_json(api_port, "/api/state")["loop"]
        cpu0 = [_cpu_s(p) for p in pids]
        t0 = time.monotonic()
        await asyncio.sleep(seconds)
        elapsed = time.monotonic() - t0
        cpu1 = [_cpu_s(p) for p in pids]
        covered = max(1, int(PHASE_STEPS_COVERED * elapsed * rate_hz))
        timing = get_json(api_port, f"/api/loop/timing?last={covered}")
        after = get_json(api_port, "/api/state")["loop"]
        floor_fraction = float((await floor.result())["deadline_miss_fraction"])
    finally:
        floor.close()
        stop.set()
        if viewer is not None:
            await viewer
    steps = after["steps"] - before["steps"]
    misses = after["misses"] - before["misses"]
    server_cpu, sim_cpu = (100.0 * (b - a) / elapsed for a, b in zip(cpu0, cpu1, strict=True))
    return ServedPhase(
        name=name,
        seconds=seconds,
        server_cpu_pct=server_cpu,
        sim_cpu_pct=sim_cpu,
        steps=steps,
        misses=misses,
        deadline_miss_fraction=misses / steps if steps else 0.0,
        floor_fraction=floor_fraction,
        compute_p50_us=float(timing["compute_us"]["p50"]),
        compute_steps=int(timing["steps_run"]),
        step_p50_us=timing["step_us"]["p50"],
        stale_holds_per_min=60.0 * (after["stale_holds"] - before["stale_holds"]) / elapsed,
        viewer_frames_per_s=len(received) / elapsed,
        viewer_kbytes_per_s=sum(received) / elapsed / 1e3,
    )


def bench_served(
    seconds: float = 20.0, realtime: bool = True, isolate_cpu: int | None = None
) -> ServedBench:
    """`sopra serve` idle for `seconds`, then with one viewer client for `seconds`; with
    `isolate_cpu`, `sopra serve --isolate-cpu` (the isolated steps are timed as always)."""
    from webapp.core.runtime import ServeSettings

    rate_hz = ServeSettings.rate_hz
    robot = load_robot()
    isolated = bench_control_step(robot)["p50"]
    # The same steps paced at the loop's rate and priority, alone: what a step costs here
    # when it runs once per period, before anything else in the served process competes.
    paced = bench_control_step(robot, int(5 * rate_hz), 1.0 / rate_hz, realtime)["p50"]
    # And with the CPU kept busy between them (normal scheduling: a spin at the loop's
    # priority would hold a core from everything else): no idle CPU to wake.
    busy = bench_control_step(robot, int(5 * rate_hz), 1.0 / rate_hz, busy_wait=True)["p50"]
    extra = () if isolate_cpu is None else ("--isolate-cpu", str(isolate_cpu))
    with served("benchserved", None, realtime, extra) as (pid, api_port, viser_port, _startup):
        children = _children(pid)
        if len(children) != 1:
            raise RuntimeError(f"expected one bridge child of sopra serve, found {children}")
        pids = (pid, children[0])

        async def phases() -> tuple[ServedPhase, ServedPhase]:
            idle = await _phase("idle", pids, api_port, None, seconds, rate_hz, realtime)
            viewer = await _phase(
                "one viewer", pids, api_port, viser_port, seconds, rate_hz, realtime
            )
            return idle, viewer

        idle, one_viewer = asyncio.run(phases())
        loop: dict[str, Any] = get_json(api_port, "/api/state")["loop"]
    return ServedBench(
        rate_hz=rate_hz,
        scheduling=loop["scheduling"],
        isolate_cpu=isolate_cpu,
        isolated_step_p50_us=isolated,
        paced_step_p50_us=paced,
        busy_step_p50_us=busy,
        idle=idle,
        one_viewer=one_viewer,
    )
