"""`sopra serve`: the served system (control loop, Zenoh link, viewer, REST API)."""

from __future__ import annotations

import argparse
import os

from hw.session import DEFAULT_ENDPOINT
from webapp.cli.common import (
    UsageError,
    add_arm_model_flags,
    add_common,
    add_data_dir_flag,
    add_realtime_flag,
    add_zenoh_flags,
    robot_keys,
    stderr,
    zenoh_settings,
)
from webapp.core.recording_retention import DEFAULT_RECORDINGS_MAX_GB


def bridges_of(args: argparse.Namespace) -> tuple[str, ...]:
    """The bridge set of `--bridges` / `--no-sim` (ServeSettings checks it)."""
    if args.no_sim and args.bridges not in (None, "none"):
        raise UsageError(f"--no-sim and --bridges {args.bridges} contradict each other")
    if args.no_sim or args.bridges == "none":
        return ()
    if args.bridges is None:
        return ("sim",)
    return tuple(part.strip() for part in args.bridges.split(","))


def cmd_serve(args: argparse.Namespace) -> int:
    import uvloop

    from control.description import load_description
    from webapp.core.access import check_origin, operator_token
    from webapp.core.collector import freeze_imported_heap
    from webapp.core.runtime import ServeSettings
    from webapp.core.scheduling import keep_off_cpu
    from webapp.serve import ServeError, serve
    from webapp.viewer.redraw import check_rate_hz as check_viewer_rate_hz

    description = load_description(args.config)
    zenoh = zenoh_settings(args)
    robot_keys(args)
    try:
        origins = tuple(check_origin(o) for o in args.cors_origin or ())
        access = operator_token(args.host, args.token)
        settings = ServeSettings(
            host=args.host,
            api_port=args.api_port,
            viser_port=args.viser_port,
            zenoh_listen=zenoh.listen,
            zenoh_connect=zenoh.connect,
            bridges=bridges_of(args),
            plant=args.plant,
            rod_links=args.rod_links,
            rate_hz=args.rate,
            viewer_rate_hz=check_viewer_rate_hz(args.viewer_rate),
            realtime=not args.no_realtime,
            isolate_cpu=args.isolate_cpu,
            robot=args.robot,
            config_path=args.config,
            data_dir=args.data_dir,
            recordings_max_gb=None if args.recordings_max_gb == 0 else args.recordings_max_gb,
            token=access.token,
            cors_origins=origins,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if access.generated:
        print(
            f"sopra serve: --host {args.host} is not loopback, so commands need the operator "
            f"token (generated, shown only now):\n  {access.token}\n"
            f"  send it as `Authorization: Bearer <token>`; the e-stop never needs it",
            flush=True,
        )
    if settings.isolate_cpu is not None:
        # Before any thread or bridge starts: they all inherit the other CPUs.
        keep_off_cpu(settings.isolate_cpu)
        others = sorted(os.sched_getaffinity(0))
        print(
            f"sopra serve: the control loop runs on CPU {settings.isolate_cpu} alone, "
            f"everything else (bridges too) on CPUs {others}",
            flush=True,
        )
    freeze_imported_heap()  # before any thread starts (webapp/core/collector.py)
    try:
        # uvloop: the API's event loop costs about half the CPU per request of asyncio's.
        uvloop.run(serve(settings, description, say=lambda m: print(m, flush=True)))
    except ServeError as exc:
        stderr(f"sopra: error: {exc}")
        return 1
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="the server: control loop, 3D viewer, REST API (simulated plant by default)",
        description="Runs the controller loop and the Zenoh link, serves the 3D viewer (viser) "
        "and the REST API (FastAPI), and by default starts `sopra bridge sim` as a child "
        "process. Open the printed URLs in a browser.",
    )
    add_common(p)
    add_zenoh_flags(p, connect=None, listen=DEFAULT_ENDPOINT)
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--api-port", type=int, default=8000, metavar="PORT", help="default 8000")
    p.add_argument("--viser-port", type=int, default=8080, metavar="PORT", help="default 8080")
    p.add_argument(
        "--bridges",
        default=None,
        metavar="SET",
        help="bridge processes to start beside the server: sim (the simulated plant, default), "
        "emulate (the plant behind emulated Modbus and QTM RT, with both real bridges), "
        "festo,qualisys (the real hardware, settings from [bridge.*] of the description), "
        "festo or qualisys alone, or none. A bridge that exits is started again after 5 s, "
        "twice as long each time it fails again, up to 60 s (the arm stays vented until "
        "POST /api/reset)",
    )
    p.add_argument(
        "--no-sim", action="store_true", help="start no bridge (the same as --bridges none)"
    )
    add_arm_model_flags(p)
    p.add_argument("--rate", type=float, default=200.0, metavar="HZ", help="control rate (200)")
    p.add_argument("--viewer-rate", type=float, default=30.0, metavar="HZ", help="3D view fps (30)")
    add_realtime_flag(p)
    p.add_argument(
        "--isolate-cpu",
        type=int,
        default=None,
        metavar="N",
        help="run the control loop alone on CPU N, everything else (bridges too) on the "
        "others, and keep idle CPUs polling instead of halting while it runs (writing 0 to "
        "/dev/cpu_dma_latency, which needs root): on a 2-vCPU VM its tick cost about 40 %% "
        "less, at the price of CPUs that never sleep (docs/architecture.md, 'Control "
        "loop'). Default: off",
    )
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
    add_data_dir_flag(p)
    p.add_argument(
        "--recordings-max-gb",
        type=float,
        default=DEFAULT_RECORDINGS_MAX_GB,
        metavar="GB",
        help=f"keep the recordings within this size, deleting the oldest first (default "
        f"{DEFAULT_RECORDINGS_MAX_GB:g}, about 18 h of an idle server; 0 keeps every one)",
    )
    p.set_defaults(func=cmd_serve)
