"""`sopra urdf`: write the augmented-rigid-body URDF generated from the description."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from control.description import DEFAULT_DESCRIPTION_PATH
from webapp.cli.common import add_common, stderr

DEFAULT_URDF_PATH = DEFAULT_DESCRIPTION_PATH.parent / "sopra.urdf"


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
        stderr(f"wrote {args.out} ({description.n_segments} segments)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "urdf", help="write the augmented-rigid-body URDF generated from the description"
    )
    add_common(p)
    p.add_argument(
        "--out",
        type=Path,
        default=DEFAULT_URDF_PATH,
        metavar="PATH",
        help=f"output file, '-' for stdout (default: {DEFAULT_URDF_PATH})",
    )
    p.set_defaults(func=cmd_urdf)
