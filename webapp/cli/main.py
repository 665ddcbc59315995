"""The `sopra` command line.

Exit codes: 0 success, 2 bad arguments or robot description, 1 anything else.
Long work reports progress on stderr; `--json` prints one JSON document on stdout.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence

from control.description import DescriptionError
from webapp.cli import (
    bench_cmd,
    bridge_cmd,
    experiment_cmd,
    monitor_cmd,
    recording_cmd,
    replay_cmd,
    router_cmd,
    serve_cmd,
    urdf_cmd,
    workspace_cmd,
)
from webapp.cli.common import UsageError, stderr


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sopra",
        description="Teleoperation and visualization server for the SoPrA soft arm on its "
        "soft prismatic base (simulated plant by default).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for command in (
        serve_cmd,
        urdf_cmd,
        workspace_cmd,
        bench_cmd,
        bridge_cmd,
        monitor_cmd,
        experiment_cmd,
        recording_cmd,
        replay_cmd,
        router_cmd,
    ):
        command.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except DescriptionError as exc:
        stderr(f"sopra: error: robot description: {exc}")
        return 2
    except UsageError as exc:
        stderr(f"sopra: error: {exc}")
        return 2
    except KeyboardInterrupt:
        return 130
