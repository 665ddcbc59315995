"""The `sopra` command line.

Exit codes: 0 success, 2 bad arguments or robot description, 1 anything else.
Long work reports progress on stderr; `--json` prints one JSON document on stdout.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from control.description import DEFAULT_DESCRIPTION_PATH, DescriptionError

DEFAULT_URDF_PATH = DEFAULT_DESCRIPTION_PATH.parent / "sopra.urdf"


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _common(parser: argparse.ArgumentParser) -> None:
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
    from webapp.bench import run_bench

    robot = load_robot(args.config)
    result = run_bench(robot, progress=_stderr)
    if args.json:
        print(json.dumps(result))
    else:
        mu = result["model_update_us"]
        print(f"robot {result['robot']}: nq = {result['nq']}, chain joints {result['chain_joints']}")
        print(f"model_update_us   p50 {mu['p50']:8.1f}   p99 {mu['p99']:8.1f}")
        print(f"fk_batch_per_s    {result['fk_batch_per_s']:,.0f}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sopra",
        description="Teleoperation and visualization server for the SoPrA soft arm on its "
        "soft prismatic base (simulated plant by default).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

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

    p = sub.add_parser("bench", help="measure model and loop speed on this machine")
    _common(p)
    p.add_argument("--json", action="store_true", help="print one JSON document on stdout")
    p.add_argument(
        "--seconds", type=float, default=5.0, metavar="S", help="control loop run length"
    )
    p.set_defaults(func=cmd_bench)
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
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
