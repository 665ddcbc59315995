"""`sopra bench`: figures for the model's speed, measured here and now (not a test)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from control import Robot


def _percentiles_us(samples_s: list[float]) -> dict[str, float]:
    arr = np.asarray(samples_s) * 1e6
    return {"p50": float(np.percentile(arr, 50)), "p99": float(np.percentile(arr, 99))}


def random_configurations(robot: Robot, n: int, rng: np.random.Generator) -> np.ndarray:
    """Configurations (n, nq) over the stroke and bends up to 1 rad per axis."""
    Q = rng.uniform(-1.0, 1.0, size=(n, robot.nq))
    Q[:, 0] = rng.uniform(0.0, robot.description.prismatic.stroke_m, size=n)
    return Q


def bench_model_update(robot: Robot, calls: int = 5000, seed: int = 0) -> dict[str, float]:
    """Per-call time of `robot.update` (all model terms for one (q, q̇)) [µs]."""
    rng = np.random.default_rng(seed)
    Q = random_configurations(robot, calls, rng)
    Qd = rng.normal(0.0, 0.5, size=Q.shape)
    for i in range(min(200, calls)):  # warm caches and allocators
        robot.update(Q[i], Qd[i])
    samples = []
    clock = time.perf_counter
    for q, qd in zip(Q, Qd, strict=True):
        t0 = clock()
        robot.update(q, qd)
        samples.append(clock() - t0)
    return _percentiles_us(samples)


def bench_fk_batch(robot: Robot, batch: int = 100_000, repeats: int = 5, seed: int = 0) -> float:
    """Vectorized tip positions per second (median over `repeats` batches)."""
    Q = random_configurations(robot, batch, np.random.default_rng(seed))
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        robot.tip_positions(Q)
        rates.append(batch / (time.perf_counter() - t0))
    return float(np.median(rates))


PARTS = ("model", "fk", "plant", "zenoh", "control", "loop", "api")
"""What `sopra bench --only` can pick."""


def run_bench(
    robot: Robot,
    loop_seconds: float = 10.0,
    progress: Any = None,
    only: tuple[str, ...] = PARTS,
    realtime: bool = True,
) -> dict[str, Any]:
    """The benchmark figures of the parts in `only`, as one JSON-ready dict."""
    from webapp.bench_loop import bench_control_step, bench_loop

    say = progress or (lambda _msg: None)
    out: dict[str, Any] = {
        "robot": robot.description.name,
        "nq": robot.nq,
        "chain_joints": robot.model.nq,
    }
    if "model" in only:
        say("model update (5000 calls)…")
        out["model_update_us"] = bench_model_update(robot)
    if "fk" in only:
        say("vectorized forward kinematics (5 × 100000 configurations)…")
        out["fk_batch_per_s"] = bench_fk_batch(robot)
    if "plant" in only:
        say("simulated plant at 1 kHz (10 × 0.2 simulated seconds)…")
        plant = bench_plant(robot)
        out["plant_realtime_factor"] = plant["median"]
        out["plant_realtime_factor_range"] = [plant["min"], plant["max"]]
    if "zenoh" in only:
        say("Zenoh round trip server → bridge → server beside bare Zenoh (2 × 1000 pings)…")
        from webapp.bench_zenoh import bench_zenoh_roundtrip

        out["zenoh_roundtrip_us"] = bench_zenoh_roundtrip(1000, robot.n_channels)
    if "control" in only:
        say("control step: estimate + model + control + allocation (3000 frames)…")
        out["control_step_us"] = bench_control_step(robot)
    if "loop" in only:
        say(f"control loop at 500 Hz against sopra bridge sim for {loop_seconds:g} s…")
        out["loop"] = bench_loop(robot, 500.0, loop_seconds, realtime)
        say(f"control loop at 1 kHz for {loop_seconds / 2:g} s…")
        out["loop_1khz"] = bench_loop(robot, 1000.0, loop_seconds / 2, realtime)
    if "api" in only:
        from webapp.bench_api import bench_api_state

        say(
            f"GET /api/state against sopra serve with 4 viewer clients: {loop_seconds:g} s "
            f"without, then {loop_seconds:g} s with load (start-up and workspace first)…"
        )
        api = bench_api_state(loop_seconds, realtime=realtime)
        out["api_state_rps"] = api["rps"]
        out["api_state"] = api
    return out


def bench_plant(robot: Robot, sim_seconds: float = 2.0, runs: int = 10) -> dict[str, float]:
    """Simulated seconds per wall-clock second of the default plant at 1 kHz, one process:
    the median over `runs` stretches of `sim_seconds / runs` each (a stall of this VM spoils
    one stretch, not the figure), with the slowest and fastest stretch beside it."""
    from hw.sim.plant import SimPlant

    plant = SimPlant(robot.description)
    p = np.zeros(robot.n_channels)
    p[0] = 0.5 * plant.limits_pa[0]
    p[-1] = 0.8 * plant.limits_pa[-1]
    plant.command(p, False)
    plant.step(100)  # warm up
    steps = max(1, int(sim_seconds / runs / plant.config.dt_s))
    factors = []
    for _ in range(runs):
        t0 = time.perf_counter()
        plant.step(steps)
        factors.append(steps * plant.config.dt_s / (time.perf_counter() - t0))
    return {
        "median": float(np.median(factors)),
        "min": float(min(factors)),
        "max": float(max(factors)),
    }
