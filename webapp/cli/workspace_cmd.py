"""`sopra workspace`: the workspace volume with and without the prismatic joint."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from webapp.cli.common import UsageError, add_common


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
            method=args.method,
        )
    print(json.dumps(result) if args.json else format_report(result))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "workspace",
        help="workspace volume with and without the prismatic joint (paper: +116 %%)",
        description="Monte Carlo samples of the tip with and without the prismatic joint, "
        "beside the paper's ×2.2. Two sample sets: fk, the paper's method (forward kinematics "
        "over each segment's bends within the range its chambers reach at their pressure limit "
        "against its stiffness, no gravity; figure: the paper's fitted shells), and statics "
        "(the configurations the pressure limits can hold against stiffness and gravity; "
        "figure: voxel occupancy). Both are measured; --method chooses whose figure is the "
        "result's ratio.",
    )
    p.add_argument(
        "--method",
        choices=("fk", "statics"),
        default="fk",
        help="whose figure is the ratio: fk (the paper's method, default) or statics",
    )
    add_common(p, json_output=True)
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
