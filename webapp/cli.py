"""The `sopra` command line.

Exit codes: 0 success, 2 bad arguments or robot description, 1 anything else.
Long work reports progress on stderr; `--json` prints one JSON document on stdout.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from control.description import DEFAULT_DESCRIPTION_PATH, DescriptionError
from hw.session import DEFAULT_ENDPOINT, ZenohSettings

DEFAULT_URDF_PATH = DEFAULT_DESCRIPTION_PATH.parent / "sopra.urdf"


class UsageError(ValueError):
    """A flag's value is wrong (exit code 2)."""


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _common(parser: argparse.ArgumentParser, json_output: bool = False) -> None:
    """--config and --robot, which every command takes; --json for those that print results."""
    if json_output:
        parser.add_argument("--json", action="store_true", help="print one JSON document on stdout")
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="PATH",
        help=f"robot description TOML (default: {DEFAULT_DESCRIPTION_PATH})",
    )
    parser.add_argument(
        "--robot", default="arm0", metavar="ID", help="robot id in the Zenoh namespace sopra/<ID>"
    )


def cmd_urdf(args: argparse.Namespace) -> int:
    from control.description import load_description
    from control.urdf import robot_urdf

    description = load_description(args.config)
    source = str(args.config) if args.config else "urdf/sopra.toml"
    text = robot_urdf(description, source=source)
    if str(args.out) == "-":
        sys.stdout.write(text)
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
        _stderr(f"wrote {args.out} ({description.n_segments} segments)")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from control import load_robot
    from webapp.bench import PARTS, run_bench

    if args.what == "soak":
        return cmd_bench_soak(args)
    robot = load_robot(args.config)
    if args.seconds <= 0:
        raise UsageError("--seconds must be > 0")
    only = tuple(args.only) if args.only else PARTS
    result = run_bench(
        robot,
        loop_seconds=args.seconds,
        progress=_stderr,
        only=only,
        realtime=not args.no_realtime,
    )
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"robot {result['robot']}: nq {result['nq']}, chain joints {result['chain_joints']}")
    if "model_update_us" in result:
        mu = result["model_update_us"]
        print(f"model_update_us   p50 {mu['p50']:8.1f}   p99 {mu['p99']:8.1f}")
    if "fk_batch_per_s" in result:
        print(f"fk_batch_per_s    {result['fk_batch_per_s']:,.0f}")
    if "plant_realtime_factor" in result:
        lo, hi = result["plant_realtime_factor_range"]
        print(
            f"plant_realtime_factor {result['plant_realtime_factor']:.1f} (1 kHz, one process; "
            f"median of 10 stretches of 0.2 s, range {lo:.1f}–{hi:.1f})"
        )
    if "zenoh_roundtrip_us" in result:
        rt = result["zenoh_roundtrip_us"]
        print(
            f"zenoh_roundtrip_us p50 {rt['p50']:8.1f}   p99 {rt['p99']:8.1f}   "
            f"(bare Zenoh p50 {rt['baseline_p50']:.1f}, p99 {rt['baseline_p99']:.1f}; "
            f"ratio {rt['ratio_p50']:.2f})"
        )
    if "control_step_us" in result:
        cs = result["control_step_us"]
        print(f"control_step_us   p50 {cs['p50']:8.1f}   p99 {cs['p99']:8.1f}")
    if "api_state" in result:
        api = result["api_state"]
        print(
            f"api_state_rps     {api['rps']:,.0f} (GET /api/state, {api['connections']} "
            f"keep-alive connections, {api['viewer_clients']} viewer clients; latency p50 "
            f"{api['latency_ms_p50']:.1f} ms, p99 {api['latency_ms_p99']:.1f} ms; "
            f"{api['errors']} errors)"
        )
        print(
            f"  loop ({api['loop_scheduling']}) deadline misses: "
            f"{api['miss_fraction_idle']:.2%} without the load, "
            f"{api['miss_fraction_loaded']:.2%} at full load ({api['miss_rise_pp']:+.2f} points), "
            f"{api['miss_fraction_paced']:.2%} at {api['paced_rps']:,.0f} requests/s "
            f"({api['miss_rise_paced_pp']:+.2f} points); the machine's floor in the same "
            f"phases {api['floor_fraction_idle']:.2%}, {api['floor_fraction_loaded']:.2%}, "
            f"{api['floor_fraction_paced']:.2%}"
        )
        print(
            f"  start-up: landing page and 3D view answer {api['startup_page_s']:.2f} s after "
            f"`sopra serve` starts, the arm is held at {api['startup_arm_holding_s']:.2f} s"
        )
    if "loop" in result:
        for key in ("loop", "loop_1khz"):
            lp = result[key]
            print(
                f"{key:17} {lp['rate_hz']:.0f} Hz for {lp['seconds']:g} s, {lp['scheduling']} "
                f"(Zenoh threads {lp['link_scheduling']}): "
                f"deadline_miss_fraction {lp['deadline_miss_fraction']:.4%} "
                f"({lp['misses']} of {lp['steps']}); compute p50 {lp['compute_us']['p50']:.0f} µs, "
                f"p99 {lp['compute_us']['p99']:.0f} µs; start lateness p99 "
                f"{lp['lateness_us']['p99']:.0f} µs; mocap→command p50 "
                f"{lp['mocap_to_command_us']['p50']:.0f} µs"
            )
            bare = lp["bare_ticks"]
            print(
                f"{'':17} machine floor, a bare process ticking beside it ({bare['scheduling']}): "
                f"{bare['deadline_miss_fraction']:.4%} ({bare['misses']} of {bare['steps']}; "
                f"worst wake-up {bare['worst_lateness_us'] / 1e3:.1f} ms late); the loop's "
                f"misses within 10 ms of one of those: {lp['misses_with_floor']} (by chance "
                f"~{lp['misses_with_floor_by_chance']:.1f}), the rest "
                f"{lp['own_miss_fraction']:.4%}"
            )
    return 0


def cmd_bench_soak(args: argparse.Namespace) -> int:
    from webapp.bench_soak import bench_soak

    if not args.minutes > 0:
        raise UsageError("--minutes must be > 0")
    interval = min(30.0, 60.0 * args.minutes / 4)
    result = bench_soak(args.minutes, interval_s=interval, progress=_stderr)
    if args.json:
        print(json.dumps(result))
        return 0
    growth = result["rss_growth_mb_per_min"]
    print(
        f"soak {result['minutes']:g} min (sopra serve, simulated plant, 4 viewer clients, "
        f"GET /api/state at 100 Hz, a target move every 3 s)"
    )
    print(
        f"  memory {result['rss_mb_first']:.1f} → {result['rss_mb_last']:.1f} MB "
        f"({growth:+.2f} MB/min)"
        if growth is not None
        else "  memory: too few rows"
    )
    print(f"  deadline misses {result['deadline_miss_fraction']:.3%} overall")
    for key, label, unit in (
        ("miss_fraction_trend", "misses per interval", ""),
        ("mocap_to_command_us_p99_trend", "mocap→command p99", " µs"),
        ("api_ms_p99_trend", "API latency p99", " ms"),
    ):
        trend = result[key]
        if trend["first"] is not None:
            print(
                f"  {label}: first third {trend['first']:.4g}{unit}, last third "
                f"{trend['last']:.4g}{unit}"
            )
    print(f"  request errors: {result['errors']}")
    return 0


def _realtime_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--no-realtime",
        action="store_true",
        help="keep the control loop's thread under normal scheduling (by default it asks the "
        "OS for SCHED_FIFO, which needs root or CAP_SYS_NICE, and runs normally without)",
    )


def _zenoh_flags(parser: argparse.ArgumentParser, connect: str | None, listen: str | None) -> None:
    parser.add_argument(
        "--zenoh-connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to connect to, repeatable (default: {connect or 'none'})",
    )
    parser.add_argument(
        "--zenoh-listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to listen on, repeatable (default: {listen or 'none'})",
    )
    parser.set_defaults(zenoh_default_connect=connect, zenoh_default_listen=listen)


def zenoh_settings(args: argparse.Namespace) -> ZenohSettings:
    """Zenoh settings from the `--zenoh-*` flags (one clear error for a bad endpoint)."""
    connect = args.zenoh_connect or (
        [args.zenoh_default_connect] if args.zenoh_default_connect else []
    )
    listen = args.zenoh_listen or ([args.zenoh_default_listen] if args.zenoh_default_listen else [])
    try:
        return ZenohSettings(listen=tuple(listen), connect=tuple(connect))
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def cmd_bridge_sim(args: argparse.Namespace) -> int:
    import signal

    from control.description import load_description
    from hw.keys import Keys
    from hw.sim.bridge import BridgeSettings, SimBridge
    from hw.sim.config import PlantConfig

    if args.parent_pid is not None:
        from webapp.lifetime import end_with_parent

        try:
            # SIGKILL, not SIGTERM: a Python handler runs only between bytecodes, and the
            # main thread may be inside a blocking native call (a Zenoh open toward the dead
            # server) for long. Orphaned, the plant has nothing to serve or vent.
            if not end_with_parent(args.parent_pid, signal.SIGKILL):
                _stderr(f"sopra bridge sim: parent {args.parent_pid} is gone; not starting")
                return 1
        except OSError as exc:
            raise UsageError(f"--parent-pid: {exc}") from None
    description = load_description(args.config)
    try:
        base = PlantConfig.exact() if args.exact else PlantConfig()
        plant = dataclasses.replace(
            base,
            **{
                name: value
                for name, value in (
                    ("mocap_position_noise_m", args.mocap_noise_m),
                    ("mocap_latency_s", args.mocap_latency_s),
                    ("mocap_drop_rate", args.mocap_drop_rate),
                    ("payload_kg", args.payload_kg),
                )
                if value is not None
            },
        )
        settings = BridgeSettings(
            mocap_rate_hz=args.mocap_rate,
            valve_rate_hz=args.valve_rate,
            valve_timeout_s=args.valve_timeout,
            seed=args.seed,
            fault_injection=args.fault_injection,
        )
        keys = Keys(args.robot)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    bridge = SimBridge(description, zenoh_settings(args), keys, plant, settings)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: bridge.stop())
    endpoints = ", ".join(bridge.link.settings.connect) or "nothing"
    _stderr(
        f"sopra bridge sim: robot {args.robot}, connecting to {endpoints}; mocap "
        f"{settings.mocap_rate_hz:g} Hz, valve state {settings.valve_rate_hz:g} Hz, watchdog "
        f"{settings.valve_timeout_s * 1e3:g} ms; plant {'exact' if args.exact else 'with mismatch'}"
    )
    bridge.run()
    _stderr("sopra bridge sim: stopped")
    return 0


def cmd_monitor(args: argparse.Namespace) -> int:
    import signal

    from control.description import load_description
    from control.model import channel_names
    from hw.keys import Keys
    from webapp.monitor import Monitor, render

    description = load_description(args.config)
    try:
        keys = Keys(args.robot)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.seconds is not None and args.seconds <= 0:
        raise UsageError("--seconds must be > 0")
    monitor = Monitor(zenoh_settings(args), keys, description.n_channels)
    names = channel_names(description)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    monitor.start()
    deadline = None if args.seconds is None else time.monotonic() + args.seconds
    try:
        if args.json:
            stop.wait(args.seconds if args.seconds is not None else 2.0)
            print(json.dumps(monitor.snapshot()))
            return 0
        from rich.live import Live

        with Live(render(monitor.snapshot(), args.robot, names), refresh_per_second=10) as live:
            while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
                stop.wait(0.1)
                live.update(render(monitor.snapshot(), args.robot, names))
    except KeyboardInterrupt:
        pass
    finally:
        monitor.close()
    return 0


def cmd_experiment_tracking(args: argparse.Namespace) -> int:
    from control.description import load_description
    from webapp.experiments.tracking import format_report, run_tracking

    description = load_description(args.config)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
    result = run_tracking(
        description,
        through_zenoh=args.through_zenoh,
        shapes=args.shape or None,
        out_dir=args.out,
        progress=_stderr,
        config_path=str(args.config) if args.config else None,
    )
    print(json.dumps(result) if args.json else format_report(result))
    return 0


def cmd_serve(args: argparse.Namespace) -> int:

    import uvloop

    from control.description import load_description
    from hw.keys import Keys
    from webapp.access import check_origin, operator_token
    from webapp.runtime import ServeSettings
    from webapp.serve import ServeError, serve

    description = load_description(args.config)
    zenoh = zenoh_settings(args)
    try:
        Keys(args.robot)
        if not 1.0 <= args.rate <= 2000.0:
            raise ValueError(f"--rate must be in [1, 2000] Hz, got {args.rate:g}")
        for name in ("api_port", "viser_port"):
            port = getattr(args, name)
            if not 1 <= port <= 65535:
                raise ValueError(f"--{name.replace('_', '-')} must be a port 1–65535, got {port}")
        if args.api_port == args.viser_port:
            raise ValueError("--api-port and --viser-port must differ")
        origins = tuple(check_origin(o) for o in args.cors_origin or ())
        access = operator_token(args.host, args.token)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if access.generated:
        print(
            f"sopra serve: --host {args.host} is not loopback, so commands need the operator "
            f"token (generated, shown only now):\n  {access.token}\n"
            f"  send it as `Authorization: Bearer <token>`; the e-stop never needs it",
            flush=True,
        )
    settings = ServeSettings(
        host=args.host,
        api_port=args.api_port,
        viser_port=args.viser_port,
        zenoh_listen=zenoh.listen,
        zenoh_connect=zenoh.connect,
        sim=not args.no_sim,
        rate_hz=args.rate,
        realtime=not args.no_realtime,
        robot=args.robot,
        config_path=args.config,
        data_dir=args.data_dir,
        token=access.token,
        cors_origins=origins,
    )
    try:
        # uvloop: the API's event loop costs about half the CPU per request of asyncio's.
        uvloop.run(serve(settings, description, say=lambda m: print(m, flush=True)))
    except ServeError as exc:
        _stderr(f"sopra: error: {exc}")
        return 1
    return 0


def cmd_experiment_payload(args: argparse.Namespace) -> int:
    from control.description import load_description
    from webapp.experiments.payload import max_payload

    description = load_description(args.config)
    _stderr("bisecting the payload (each trial: 3 s simulated)…")
    result = max_payload(description, progress=_stderr)
    if args.json:
        print(json.dumps(result))
    else:
        p = result["plant"]
        print(
            f"Payload (SIMULATION; plant masses ×{p['mass_scale']:.2f}, PAM curves "
            f"{p['pam_curve_shift_pa'] / 1e3:+.1f} kPa)"
        )
        limit_bar = result["pam_pressure_limit_pa"] / 1e5
        print(
            f"largest payload that still fully contracts the prismatic joint at {limit_bar:.1f} "
            f"bar: {result['max_payload_kg'] * 1e3:.0f} g (±{result['resolution_kg'] * 1e3:.0f} g;"
            " paper 200 g, SoPrA alone 75 g)"
        )
        print(f"criterion: {result['criterion']}")
    return 0


def cmd_experiment_tasks(args: argparse.Namespace) -> int:
    from control.description import load_description
    from webapp.experiments.tasks import format_report, run_tasks

    description = load_description(args.config)
    if args.runs < 1:
        raise UsageError("--runs must be >= 1")
    _stderr(f"pick tasks, {args.runs} runs each, through Zenoh in real time…")
    result = run_tasks(description, runs=args.runs, seed=args.seed, progress=_stderr)
    print(json.dumps(result) if args.json else format_report(result))
    return 0


def cmd_experiment_lateral(args: argparse.Namespace) -> int:
    from control.description import load_description
    from webapp.experiments.lateral import format_report, run_lateral

    description = load_description(args.config)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
    result = run_lateral(description, out_dir=args.out, progress=_stderr)
    print(json.dumps(result) if args.json else format_report(result))
    return 0


def cmd_experiment_all(args: argparse.Namespace) -> int:
    from control.description import load_description
    from webapp.experiments.report import run_all

    description = load_description(args.config)
    if args.runs is not None and args.runs < 1:
        raise UsageError("--runs must be >= 1")
    args.out.mkdir(parents=True, exist_ok=True)
    result = run_all(
        description,
        args.out,
        quick=args.quick,
        runs=args.runs,
        seed=args.seed,
        progress=_stderr,
        config_path=str(args.config) if args.config else None,
    )
    if args.json:
        print(json.dumps(result))
    else:
        print(f"wrote {result['report']}")
    for name in result["errors"]:
        _stderr(f"sopra: error: experiment {name} failed (see the report)")
    return 1 if result["errors"] else 0


def cmd_workspace(args: argparse.Namespace) -> int:
    from control.description import load_description
    from webapp.experiments.workspace import MIN_SAMPLES, format_report, run_workspace

    description = load_description(args.config)
    if args.samples < MIN_SAMPLES:
        raise UsageError(f"--samples must be >= {MIN_SAMPLES}, got {args.samples}")
    if args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn

    bar = Progress(
        TextColumn("sampling {task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        console=Console(stderr=True),
        transient=True,
    )
    tasks: dict[str, TaskID] = {}

    def progress(stage: str, done: int, total: int) -> None:
        if stage not in tasks:
            tasks[stage] = bar.add_task(stage, total=total)
        bar.update(tasks[stage], completed=done)

    with bar:
        result = run_workspace(
            description,
            args.samples,
            segments=args.segments,
            prismatic=not args.no_prismatic,
            out_dir=args.out,
            seed=args.seed,
            workers=args.workers,
            progress=progress,
        )
    print(json.dumps(result) if args.json else format_report(result))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sopra",
        description="Teleoperation and visualization server for the SoPrA soft arm on its "
        "soft prismatic base (simulated plant by default).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser(
        "serve",
        help="the server: control loop, 3D viewer, REST API (simulated plant by default)",
        description="Runs the controller loop and the Zenoh link, serves the 3D viewer (viser) "
        "and the REST API (FastAPI), and by default starts `sopra bridge sim` as a child "
        "process. Open the printed URLs in a browser.",
    )
    _common(p)
    _zenoh_flags(p, connect=None, listen=DEFAULT_ENDPOINT)
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--api-port", type=int, default=8000, metavar="PORT", help="default 8000")
    p.add_argument("--viser-port", type=int, default=8080, metavar="PORT", help="default 8080")
    p.add_argument("--no-sim", action="store_true", help="use real bridges, start no simulator")
    p.add_argument("--rate", type=float, default=200.0, metavar="HZ", help="control rate (200)")
    _realtime_flag(p)
    p.add_argument(
        "--token",
        default=None,
        help="operator token for mutating endpoints (generated and printed when --host is "
        "not loopback and none is given)",
    )
    p.add_argument(
        "--cors-origin",
        action="append",
        metavar="ORIGIN",
        help="browser origin allowed to call the API cross-origin, e.g. https://lab.example:8443 "
        "(repeatable; none by default: no CORS headers)",
    )
    p.add_argument(
        "--data-dir",
        type=Path,
        default=Path("sopra-data"),
        metavar="DIR",
        help="recordings and task store (default ./sopra-data)",
    )
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser(
        "urdf", help="write the augmented-rigid-body URDF generated from the description"
    )
    _common(p)
    p.add_argument(
        "--out",
        type=Path,
        default=DEFAULT_URDF_PATH,
        metavar="PATH",
        help=f"output file, '-' for stdout (default: {DEFAULT_URDF_PATH})",
    )
    p.set_defaults(func=cmd_urdf)

    p = sub.add_parser(
        "workspace",
        help="workspace volume with and without the prismatic joint (paper: +116 %)",
        description="Monte Carlo samples of the tip over the configurations the pressure limits "
        "can hold against stiffness and gravity; volumes by voxel occupancy and by the paper's "
        "fitted shells, with and without the prismatic joint, beside the paper's ×2.2.",
    )
    _common(p, json_output=True)
    p.add_argument(
        "--samples", type=int, default=200_000, metavar="N", help="per mode (default 200000)"
    )
    p.add_argument(
        "--segments",
        type=int,
        choices=range(1, 5),
        default=None,
        metavar="K",
        help="arm with K segments (1–4): the description's, then copies of its last",
    )
    p.add_argument("--no-prismatic", action="store_true", help="only the locked workspace")
    p.add_argument(
        "--out", type=Path, default=None, metavar="DIR", help="write x–z cross-sections (PNG)"
    )
    p.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")
    p.add_argument(
        "--workers", type=int, default=1, metavar="N", help="threads checking samples (1)"
    )
    p.set_defaults(func=cmd_workspace)

    p = sub.add_parser(
        "bench",
        help="measure model and loop speed on this machine",
        description="Speed figures measured here and now. `sopra bench soak --minutes N` "
        "instead runs the served system under steady use and reports memory, deadline misses "
        "and latencies over time.",
    )
    _common(p, json_output=True)
    p.add_argument("what", nargs="?", choices=["soak"], help="soak: the long-run test")
    p.add_argument(
        "--minutes", type=float, default=10.0, metavar="N", help="soak length (default 10)"
    )
    p.add_argument(
        "--seconds",
        type=float,
        default=10.0,
        metavar="S",
        help="control loop run length at 500 Hz (1 kHz runs half of it), and each phase of "
        "the API load (default 10)",
    )
    p.add_argument(
        "--only",
        action="append",
        choices=["model", "fk", "plant", "zenoh", "control", "loop", "api"],
        help="run only these parts (repeatable; default all)",
    )
    _realtime_flag(p)
    p.set_defaults(func=cmd_bench)

    bridge = sub.add_parser("bridge", help="run a hardware bridge process")
    bridge_sub = bridge.add_subparsers(dest="bridge", metavar="KIND", required=True)
    p = bridge_sub.add_parser(
        "sim",
        help="the simulated plant: valve and mocap bridge in one process",
        description="Simulated arm, valves and motion capture speaking the bridges' Zenoh "
        "protocol. Applies valves/cmd, publishes valves/state and mocap/frame; vents all "
        "channels when commands stop for --valve-timeout.",
    )
    _common(p)
    # Listening on a free local port lets monitors reach the bridge directly (Zenoh peers
    # learn each other's endpoints by gossip); peers don't forward for other peers.
    _zenoh_flags(p, connect=DEFAULT_ENDPOINT, listen="tcp/127.0.0.1:0")
    p.add_argument("--mocap-rate", type=float, default=200.0, metavar="HZ", help="default 200")
    p.add_argument("--valve-rate", type=float, default=100.0, metavar="HZ", help="default 100")
    p.add_argument(
        "--valve-timeout", type=float, default=0.1, metavar="S", help="watchdog (default 0.1 s)"
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument(
        "--parent-pid",
        type=int,
        default=None,
        metavar="PID",
        help="stop when process PID (our parent) ends, even by kill -9 (Linux; sopra serve "
        "passes its own)",
    )
    p.add_argument(
        "--exact", action="store_true", help="no mismatch, friction or noise (plant = model)"
    )
    p.add_argument("--mocap-noise-m", type=float, default=None, metavar="M", help="position σ")
    p.add_argument("--mocap-latency-s", type=float, default=None, metavar="S")
    p.add_argument("--mocap-drop-rate", type=float, default=None, metavar="P")
    p.add_argument("--payload-kg", type=float, default=None, metavar="KG", help="mass at the tip")
    p.add_argument(
        "--fault-injection",
        action="store_true",
        help="tests only: obey sopra/<robot>/sim/fault requests to drop, delay or freeze mocap "
        "frames (hw/sim/faults.py)",
    )
    p.set_defaults(func=cmd_bridge_sim)

    p = sub.add_parser(
        "monitor",
        help="live telemetry in the terminal (this or another machine)",
        description="Shows the server's telemetry and events and the bridges' mocap frames "
        "and valve state, with their rates and ages. From another machine: "
        "--zenoh-connect tcp/HOST:7447.",
    )
    _common(p)
    _zenoh_flags(p, connect=DEFAULT_ENDPOINT, listen=None)
    p.add_argument("--seconds", type=float, default=None, metavar="S", help="stop after S s")
    p.add_argument(
        "--json", action="store_true", help="print one snapshot (after --seconds, default 2 s)"
    )
    p.set_defaults(func=cmd_monitor)

    experiment = sub.add_parser("experiment", help="reproduce the paper's experiments (simulation)")
    experiment_sub = experiment.add_subparsers(dest="experiment", metavar="NAME", required=True)
    p = experiment_sub.add_parser(
        "tracking",
        help="helix, inclined circle and vertical line, with and without the prismatic joint",
        description="Tracks the paper's three trajectories against the simulated plant (default "
        "mismatch and noise) and prints mean and max tip error beside the paper's hardware "
        "figures; then again with the prismatic joint locked.",
    )
    _common(p, json_output=True)
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="write a PNG per run")
    p.add_argument(
        "--through-zenoh",
        action="store_true",
        help="run through `sopra bridge sim` in real time instead of lockstep in one process",
    )
    p.add_argument(
        "--shape", action="append", choices=["helix", "circle", "line"], help="only these shapes"
    )
    p.set_defaults(func=cmd_experiment_tracking)

    p = experiment_sub.add_parser(
        "payload",
        help="largest payload with which the prismatic joint still fully contracts",
        description="Bisects the tip payload in the simulated plant: the largest mass with which "
        "the PAMs at their pressure limit still pull the stage to the top of its stroke.",
    )
    _common(p, json_output=True)
    p.set_defaults(func=cmd_experiment_payload)

    p = experiment_sub.add_parser(
        "tasks",
        help="the paper's pick tasks (table to table, roll to roll), with and without the joint",
        description="Runs the paper's two pick tasks through the task runner the REST API uses, "
        "against the simulated plant over Zenoh in real time; success is judged from the "
        "object's pose in the plant. Each run varies the object's start by a few mm (seeded). "
        "Then again with the prismatic joint locked contracted (expected to fail: unreachable).",
    )
    _common(p, json_output=True)
    p.add_argument("--runs", type=int, default=10, metavar="N", help="runs per task (10)")
    p.add_argument("--seed", type=int, default=0, help="start-pose and noise seed (0)")
    p.set_defaults(func=cmd_experiment_tasks)

    p = experiment_sub.add_parser(
        "lateral",
        help="base motion while the tip tracks a circle, joint contracted and extended",
        description="Tracks a horizontal tip circle with the prismatic joint locked fully "
        "contracted and fully extended (lockstep simulation) and reports the stage's lateral "
        "motion and the lateral load the shaft carries (the paper's lateral-stiffness figure).",
    )
    _common(p, json_output=True)
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="write lateral.png")
    p.set_defaults(func=cmd_experiment_lateral)

    p = experiment_sub.add_parser(
        "all",
        help="every experiment; writes DIR/report.md with its PNGs",
        description="Runs workspace (if available), tracking, payload, pick tasks and lateral "
        "and writes one Markdown report with each of the paper's numbers beside ours.",
    )
    _common(p, json_output=True)
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="report directory")
    p.add_argument("--runs", type=int, default=None, metavar="N", help="task runs (10; quick 1)")
    p.add_argument("--seed", type=int, default=0, help="seed (0)")
    p.add_argument(
        "--quick",
        action="store_true",
        help="reduced sizes (one tracking shape, one task run, fewer samples) for a smoke run",
    )
    p.set_defaults(func=cmd_experiment_all)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except DescriptionError as exc:
        _stderr(f"sopra: error: robot description: {exc}")
        return 2
    except UsageError as exc:
        _stderr(f"sopra: error: {exc}")
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
