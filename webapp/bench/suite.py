"""`sopra bench`: figures for the model's speed, measured here and now (not a test)."""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from control import Robot
from hw.sim.config import PlantConfig
from webapp.bench.baseline import percentiles_us, pinocchio_update_calls


def random_configurations(robot: Robot, n: int, rng: np.random.Generator) -> np.ndarray:
    """Configurations (n, nq) over the stroke and bends up to 1 rad per axis."""
    Q = rng.uniform(-1.0, 1.0, size=(n, robot.nq))
    Q[:, 0] = rng.uniform(0.0, robot.description.prismatic.stroke_m, size=n)
    return Q


def bench_model_update(robot: Robot, calls: int = 5000, seed: int = 0) -> dict[str, float]:
    """Per-call time of `robot.update` (all model terms for one (q, q̇)) [µs], beside the
    bare Pinocchio calls it makes on the same model and chain states (`bare_pinocchio_*`),
    alternating so both see the same machine."""
    rng = np.random.default_rng(seed)
    Q = random_configurations(robot, calls, rng)
    Qd = rng.normal(0.0, 0.5, size=Q.shape)
    chain = [robot.chain_state(q, qd) for q, qd in zip(Q, Qd, strict=True)]
    bare_calls = pinocchio_update_calls(robot)

    def bare(i: int) -> None:
        bare_calls(chain[i])

    for i in range(min(200, calls)):  # warm caches and allocators
        robot.update(Q[i], Qd[i])
        bare(i)
    ours, theirs = [], []
    clock = time.perf_counter
    for i in range(calls):
        t0 = clock()
        robot.update(Q[i], Qd[i])
        t1 = clock()
        bare(i)
        t2 = clock()
        ours.append(t1 - t0)
        theirs.append(t2 - t1)
    out = percentiles_us(ours)
    baseline = percentiles_us(theirs)
    out["bare_pinocchio_p50"], out["bare_pinocchio_p99"] = baseline["p50"], baseline["p99"]
    out["ratio_p50"] = out["p50"] / baseline["p50"]
    return out


def bench_fk_batch(robot: Robot, batch: int = 100_000, repeats: int = 5, seed: int = 0) -> float:
    """Vectorized tip positions per second (median over `repeats` batches)."""
    Q = random_configurations(robot, batch, np.random.default_rng(seed))
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        robot.tip_positions(Q)
        rates.append(batch / (time.perf_counter() - t0))
    return float(np.median(rates))


PARTS = (
    "model",
    "fk",
    "plant",
    "zenoh",
    "control",
    "loop",
    "api",
    "served",
    "festo",
    "qualisys",
    "remote",
    "recovery",
)
"""What `sopra bench --only` can pick."""


def run_bench(
    robot: Robot,
    loop_seconds: float = 10.0,
    progress: Any = None,
    only: tuple[str, ...] = PARTS,
    realtime: bool = True,
    isolate_cpu: int | None = None,
) -> dict[str, Any]:
    """The benchmark figures of the parts in `only`, as one JSON-ready dict; `isolate_cpu`
    is passed to the served part's `sopra serve --isolate-cpu`."""
    from webapp.bench.loop import bench_control_step, bench_loop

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
        say("simulated plants at 1 kHz, pcc and rod (10 × 0.2 simulated seconds each)…")
        plants = bench_plant(robot)
        pcc, rod = plants["pcc"], plants["rod"]
        out["plant_realtime_factor"] = pcc["median"]
        out["plant_realtime_factor_range"] = [pcc["min"], pcc["max"]]
        out["rod_plant_realtime_factor"] = rod["median"]
        out["rod_plant_realtime_factor_range"] = [rod["min"], rod["max"]]
        out["rod_plant_links_per_segment"] = PlantConfig().rod_links
        out["rod_to_pcc_realtime_ratio"] = rod["median"] / pcc["median"]
    if "zenoh" in only:
        say("Zenoh round trip server → bridge → server beside bare Zenoh (2 × 1000 pings)…")
        from webapp.bench.zenoh_roundtrip import bench_zenoh_roundtrip

        out["zenoh_roundtrip_us"] = bench_zenoh_roundtrip(1000, robot.n_channels)
    if "control" in only:
        say("control step: estimate + model + control + allocation (3000 frames)…")
        # Each step followed by the bare Pinocchio calls it makes (one model update's) on the
        # same state, so both see the same machine.
        step = bench_control_step(robot, with_baseline=True)
        step["ratio_p50"] = step["p50"] / step["bare_pinocchio_p50"]
        out["control_step_us"] = step
    if "loop" in only:
        say(f"control loop at 500 Hz against sopra bridge sim for {loop_seconds:g} s…")
        out["loop"] = bench_loop(robot, 500.0, loop_seconds, realtime)
        say(f"control loop at 1 kHz for {loop_seconds / 2:g} s…")
        out["loop_1khz"] = bench_loop(robot, 1000.0, loop_seconds / 2, realtime)
    if "api" in only:
        from webapp.bench.api_load import bench_api_state

        say(
            f"GET /api/state against sopra serve with 4 viewer clients: {loop_seconds:g} s "
            f"without, then {loop_seconds:g} s with load (start-up and workspace first), then "
            f"a bare FastAPI app for {loop_seconds:g} s…"
        )
        api = bench_api_state(loop_seconds, realtime=realtime)
        out["api_state_rps"] = api["rps"]
        out["api_state"] = api
    if "served" in only:
        from webapp.bench.served import bench_served

        say(
            f"sopra serve with its simulator: {2 * loop_seconds:g} s idle, then "
            f"{2 * loop_seconds:g} s with one viewer client (start-up first)…"
        )
        served = bench_served(2 * loop_seconds, realtime, isolate_cpu)
        out["served"] = dataclasses.asdict(served)
    if "festo" in only:
        from webapp.bench.festo_cycle import bench_festo_cycle

        # 3 × the loop's window: at 200 Hz, 5 s are 1000 ticks, where one late tick is the
        # whole 0.1-point margin of the goal.
        festo_s = 3 * loop_seconds
        say(f"Festo bridge cycle (FC16 + FC03) beside bare pymodbus, then {festo_s:g} s at 200 Hz…")
        festo = bench_festo_cycle(seconds=festo_s)
        out["festo_cycle_us"] = dataclasses.asdict(festo)
    if "remote" in only:
        from webapp.bench.remote import bench_remote

        say("telemetry to another machine: through sopra router and directly, 10 s each at once…")
        out["remote_telemetry_us"] = bench_remote()
    if "recovery" in only:
        from webapp.bench.recovery import bench_recovery

        say("recovering a crash-cut recording of 60 s of served traffic…")
        out["recording_recovery_s"] = bench_recovery()
    if "qualisys" in only:
        from webapp.bench.qualisys_frame import bench_qualisys_frame

        say("Qualisys frame: QTM packet → mocap/frame beside bare qtm-rt decoding (20000 each)…")
        out["qualisys_frame_us"] = dataclasses.asdict(bench_qualisys_frame())
    return out


def bench_plant(
    robot: Robot, sim_seconds: float = 2.0, runs: int = 10
) -> dict[str, dict[str, float]]:
    """Simulated seconds per wall-clock second of the default plant at 1 kHz, one process,
    for each arm model (`pcc`, `rod`): the median over `runs` stretches of `sim_seconds /
    runs` each, the two models' stretches interleaved (a stall of this VM spoils one
    stretch, not a figure, and both see the same machine), slowest and fastest beside it."""
    from hw.sim.plant import SimPlant

    plants = {}
    for model in ("pcc", "rod"):
        plant = SimPlant(robot.description, PlantConfig(arm_model=model))
        p = np.zeros(robot.n_channels)
        p[0] = 0.5 * plant.limits_pa[0]
        p[-1] = 0.8 * plant.limits_pa[-1]
        plant.command(p, False)
        plant.step(100)  # warm up
        plants[model] = plant
    dt_s = PlantConfig().dt_s
    steps = max(1, int(sim_seconds / runs / dt_s))
    factors: dict[str, list[float]] = {model: [] for model in plants}
    for _ in range(runs):
        for model, plant in plants.items():
            t0 = time.perf_counter()
            plant.step(steps)
            factors[model].append(steps * dt_s / (time.perf_counter() - t0))
    return {
        model: {"median": float(np.median(f)), "min": float(min(f)), "max": float(max(f))}
        for model, f in factors.items()
    }


def format_report(result: dict[str, Any]) -> str:
    """The figures of `run_bench` for a person, one part a line or two."""
    lines: list[str] = []
    out = lines.append
    out(f"robot {result['robot']}: nq {result['nq']}, chain joints {result['chain_joints']}")
    if "model_update_us" in result:
        mu = result["model_update_us"]
        out(
            f"model_update_us   p50 {mu['p50']:8.1f}   p99 {mu['p99']:8.1f}   bare Pinocchio "
            f"calls p50 {mu['bare_pinocchio_p50']:.1f}: ratio {mu['ratio_p50']:.1f} (goal ≤ 2)"
        )
    if "fk_batch_per_s" in result:
        out(f"fk_batch_per_s    {result['fk_batch_per_s']:,.0f}")
    if "plant_realtime_factor" in result:
        lo, hi = result["plant_realtime_factor_range"]
        out(
            f"plant_realtime_factor {result['plant_realtime_factor']:.1f} (pcc plant, 1 kHz, one "
            f"process; median of 10 stretches of 0.2 s, range {lo:.1f}–{hi:.1f})"
        )
    if "rod_plant_realtime_factor" in result:
        lo, hi = result["rod_plant_realtime_factor_range"]
        out(
            f"rod_plant_realtime_factor {result['rod_plant_realtime_factor']:.1f} (rod plant, "
            f"{result['rod_plant_links_per_segment']} links/segment, stretches interleaved with "
            f"the pcc plant's, range {lo:.1f}–{hi:.1f}): ×{result['rod_to_pcc_realtime_ratio']:.2f}"
            " of the pcc plant (goal ≥ 0.5)"
        )
    if "zenoh_roundtrip_us" in result:
        rt = result["zenoh_roundtrip_us"]
        out(
            f"zenoh_roundtrip_us p50 {rt['p50']:8.1f}   p99 {rt['p99']:8.1f}   "
            f"(bare Zenoh p50 {rt['baseline_p50']:.1f}, p99 {rt['baseline_p99']:.1f}; "
            f"ratio {rt['ratio_p50']:.2f})"
        )
    if "control_step_us" in result:
        cs = result["control_step_us"]
        out(
            f"control_step_us   p50 {cs['p50']:8.1f}   p99 {cs['p99']:8.1f}   bare Pinocchio "
            f"calls p50 {cs['bare_pinocchio_p50']:.1f}: ratio {cs['ratio_p50']:.1f} (goal ≤ 8)"
        )
    if "api_state" in result:
        api = result["api_state"]
        out(
            f"api_state_rps     {api['rps']:,.0f} (GET /api/state, {api['connections']} "
            f"keep-alive connections, {api['viewer_clients']} viewer clients; latency p50 "
            f"{api['latency_ms_p50']:.1f} ms, p99 {api['latency_ms_p99']:.1f} ms; "
            f"{api['errors']} errors)"
        )
        out(
            f"  a bare FastAPI app returning the same JSON, same load, same run: "
            f"{api['bare_rps']:,.0f} requests/s; ratio "
            + ("–" if api["ratio_to_bare"] is None else f"{api['ratio_to_bare']:.2f}")
            + " (goal ≥ 0.5)"
        )
        out(
            f"  loop ({api['loop_scheduling']}) deadline misses: "
            f"{api['miss_fraction_idle']:.2%} without the load, "
            f"{api['miss_fraction_loaded']:.2%} at full load ({api['miss_rise_pp']:+.2f} points), "
            f"{api['miss_fraction_paced']:.2%} at {api['paced_rps']:,.0f} requests/s "
            f"({api['miss_rise_paced_pp']:+.2f} points); the machine's floor in the same "
            f"phases {api['floor_fraction_idle']:.2%}, {api['floor_fraction_loaded']:.2%}, "
            f"{api['floor_fraction_paced']:.2%}"
        )
        out(
            f"  start-up: landing page and 3D view answer {api['startup_page_s']:.2f} s after "
            f"`sopra serve` starts, the arm is held at {api['startup_arm_holding_s']:.2f} s"
        )
    if "served" in result:
        from webapp.bench.served import ServedBench

        out(ServedBench.from_dict(result["served"]).format_report())
    if "festo_cycle_us" in result:
        from webapp.bench.festo_cycle import FestoCycleBench

        out(FestoCycleBench(**result["festo_cycle_us"]).format_report())
    if "remote_telemetry_us" in result:
        r = result["remote_telemetry_us"]
        via, direct = r["through_router"], r["direct"]
        out(
            f"remote_telemetry_us through sopra router p50 {via['p50']:.0f} p99 {via['p99']:.0f}; "
            f"direct p50 {direct['p50']:.0f} p99 {direct['p99']:.0f} ({via['samples']} and "
            f"{direct['samples']} states, {r['where']}): p99 ×{r['ratio_p99']:.2f} (goal ≤ 2)"
        )
    if "recording_recovery_s" in result:
        r = result["recording_recovery_s"]
        out(
            f"recording_recovery_s {r['seconds']:.2f} s for {r['recorded_s']:.0f} s of served "
            f"traffic ({r['messages_recovered']} of {r['messages_written']} messages, "
            f"{r['bytes'] / 1e6:.1f} MB, cut as kill -9 leaves it) (goal ≤ 2 s)"
        )
    if "qualisys_frame_us" in result:
        from webapp.bench.qualisys_frame import QualisysFrameBench

        out(QualisysFrameBench(**result["qualisys_frame_us"]).format_report())
    if "loop" in result:
        for key in ("loop", "loop_1khz"):
            lp = result[key]
            out(
                f"{key:17} {lp['rate_hz']:.0f} Hz for {lp['seconds']:g} s, {lp['scheduling']} "
                f"(Zenoh threads {lp['link_scheduling']}): "
                f"deadline_miss_fraction {lp['deadline_miss_fraction']:.4%} "
                f"({lp['misses']} of {lp['steps']}); compute p50 {lp['compute_us']['p50']:.0f} µs, "
                f"p99 {lp['compute_us']['p99']:.0f} µs; start lateness p99 "
                f"{lp['lateness_us']['p99']:.0f} µs; mocap→command p50 "
                f"{lp['mocap_to_command_us']['p50']:.0f} µs"
            )
            bare = lp["bare_ticks"]
            out(
                f"{'':17} machine floor, a bare process ticking beside it ({bare['scheduling']}): "
                f"{bare['deadline_miss_fraction']:.4%} ({bare['misses']} of {bare['steps']}; "
                f"worst wake-up {bare['worst_lateness_us'] / 1e3:.1f} ms late); the loop's "
                f"misses within 10 ms of one of those: {lp['misses_with_floor']} (by chance "
                f"~{lp['misses_with_floor_by_chance']:.1f}), the rest "
                f"{lp['own_miss_fraction']:.4%}"
            )
    return "\n".join(lines)
