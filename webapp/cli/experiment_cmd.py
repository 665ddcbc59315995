"""`sopra experiment …`: the paper's experiments in simulation, beside the paper's figures."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from webapp.cli.common import (
    UsageError,
    add_arm_model_flags,
    add_common,
    default_plant,
    stderr,
)


def cmd_experiment_tracking(args: argparse.Namespace) -> int:
    from control.description import load_description
    from webapp.experiments.tracking import format_report, run_tracking

    description = load_description(args.config)
    if args.through_zenoh and args.through_hardware:
        raise UsageError("--through-zenoh and --through-hardware exclude each other")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
    result = run_tracking(
        description,
        path="hardware" if args.through_hardware else "zenoh" if args.through_zenoh else "lockstep",
        shapes=args.shape or None,
        out_dir=args.out,
        progress=stderr,
        config_path=str(args.config) if args.config else None,
        locked=not args.no_locked,
        plant=default_plant(args),
    )
    print(json.dumps(result) if args.json else format_report(result))
    return 0


def cmd_experiment_payload(args: argparse.Namespace) -> int:
    from control.description import load_description
    from webapp.experiments.payload import format_report, max_payload

    description = load_description(args.config)
    stderr("bisecting the payload (each trial: 3 s simulated)…")
    result = max_payload(description, default_plant(args), progress=stderr)
    print(json.dumps(result) if args.json else format_report(result))
    return 0


def cmd_experiment_tasks(args: argparse.Namespace) -> int:
    from control.description import load_description
    from webapp.experiments.tasks import format_report, run_tasks

    description = load_description(args.config)
    if args.runs < 1:
        raise UsageError("--runs must be >= 1")
    stderr(f"pick tasks, {args.runs} runs each, through Zenoh in real time…")
    plant = default_plant(args)
    result = run_tasks(description, runs=args.runs, seed=args.seed, progress=stderr, plant=plant)
    print(json.dumps(result) if args.json else format_report(result))
    return 0


def cmd_experiment_lateral(args: argparse.Namespace) -> int:
    from control.description import load_description
    from webapp.experiments.lateral import format_report, run_lateral

    description = load_description(args.config)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
    result = run_lateral(description, out_dir=args.out, progress=stderr)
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
        progress=stderr,
        config_path=str(args.config) if args.config else None,
    )
    if args.json:
        print(json.dumps(result))
    else:
        print(f"wrote {result['report']}")
    for name in result["errors"]:
        stderr(f"sopra: error: experiment {name} failed (see the report)")
    return 1 if result["errors"] else 0


def register(sub: argparse._SubParsersAction) -> None:
    experiment = sub.add_parser("experiment", help="reproduce the paper's experiments (simulation)")
    experiment_sub = experiment.add_subparsers(dest="experiment", metavar="NAME", required=True)
    p = experiment_sub.add_parser(
        "tracking",
        help="helix, inclined circle and vertical line, with and without the prismatic joint",
        description="Tracks the paper's three trajectories against the simulated plant (default "
        "mismatch and noise) and prints mean and max tip error beside the paper's hardware "
        "figures; then again with the prismatic joint locked.",
    )
    add_common(p, json_output=True)
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="write a PNG per run")
    p.add_argument(
        "--through-zenoh",
        action="store_true",
        help="run through `sopra bridge sim` in real time instead of lockstep in one process",
    )
    p.add_argument(
        "--through-hardware",
        action="store_true",
        help="run through the real bridges against the hardware emulator in real time "
        "(sopra bridge festo → Modbus TCP → emulated terminal and plant → QTM RT → sopra "
        "bridge qualisys)",
    )
    p.add_argument(
        "--shape", action="append", choices=["helix", "circle", "line"], help="only these shapes"
    )
    p.add_argument(
        "--no-locked", action="store_true", help="skip the runs with the prismatic joint locked"
    )
    add_arm_model_flags(p)
    p.set_defaults(func=cmd_experiment_tracking)

    p = experiment_sub.add_parser(
        "payload",
        help="largest payload with which the prismatic joint still fully contracts",
        description="Bisects the tip payload in the simulated plant: the largest mass with which "
        "the PAMs at their pressure limit still pull the stage to the top of its stroke.",
    )
    add_common(p, json_output=True)
    add_arm_model_flags(p)
    p.set_defaults(func=cmd_experiment_payload)

    p = experiment_sub.add_parser(
        "tasks",
        help="the paper's pick tasks (table to table, roll to roll), with and without the joint",
        description="Runs the paper's two pick tasks through the task runner the REST API uses, "
        "against the simulated plant over Zenoh in real time; success is judged from the "
        "object's pose in the plant. Each run varies the object's start by a few mm (seeded). "
        "Then again with the prismatic joint locked contracted (expected to fail: unreachable).",
    )
    add_common(p, json_output=True)
    p.add_argument("--runs", type=int, default=10, metavar="N", help="runs per task (10)")
    p.add_argument("--seed", type=int, default=0, help="start-pose and noise seed (0)")
    add_arm_model_flags(p)
    p.set_defaults(func=cmd_experiment_tasks)

    p = experiment_sub.add_parser(
        "lateral",
        help="base motion while the tip tracks a circle, joint contracted and extended",
        description="Tracks a horizontal tip circle with the prismatic joint locked fully "
        "contracted and fully extended (lockstep simulation) and reports the stage's lateral "
        "motion and the lateral load the shaft carries (the paper's lateral-stiffness figure).",
    )
    add_common(p, json_output=True)
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="write lateral.png")
    p.set_defaults(func=cmd_experiment_lateral)

    p = experiment_sub.add_parser(
        "all",
        help="every experiment; writes DIR/report.md with its PNGs",
        description="Runs workspace (if available), tracking, payload, pick tasks and lateral "
        "and writes one Markdown report with each of the paper's numbers beside ours.",
    )
    add_common(p, json_output=True)
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="report directory")
    p.add_argument("--runs", type=int, default=None, metavar="N", help="task runs (10; quick 1)")
    p.add_argument("--seed", type=int, default=0, help="seed (0)")
    p.add_argument(
        "--quick",
        action="store_true",
        help="reduced sizes (one tracking shape, one task run, fewer samples) for a smoke run",
    )
    p.set_defaults(func=cmd_experiment_all)
