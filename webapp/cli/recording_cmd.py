"""`sopra recording list|info|recover`: the recordings `sopra serve` writes (MCAP)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from webapp.cli.common import UsageError, add_common, add_data_dir_flag, stderr


def _existing(paths: list[Path]) -> list[Path]:
    for path in paths:
        if not path.is_file():
            raise UsageError(f"no such recording: {path}")
    return paths


def _line(info: dict) -> str:
    return (
        f"{Path(info['file']).name}  {info['state']:13}  {info['duration_s']:7.1f} s  "
        f"{info['messages']:8d} messages  {info['bytes'] / 1e6:7.2f} MB"
    )


def cmd_list(args: argparse.Namespace) -> int:
    from webapp.core.recording import recording_files
    from webapp.core.recording_recovery import summarize

    directory = args.data_dir / "recordings"
    infos = []
    for path in recording_files(directory):
        try:
            infos.append(summarize(path))
        except FileNotFoundError:  # deleted meanwhile (a server keeping --recordings-max-gb)
            continue
    if args.json:
        print(json.dumps(infos))
    elif not infos:
        stderr(f"no recordings in {directory}/")
    else:
        print("\n".join(_line(info) for info in infos))
        if any(info["state"] == "unfinished" for info in infos):
            print(
                "unfinished: cut short by a crash; `sopra recording recover FILE` (or the next "
                "`sopra serve`) makes them whole"
            )
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from webapp.core.recording_recovery import summarize

    infos = [summarize(p) for p in _existing(args.file)]
    if args.json:
        print(json.dumps(infos))
        return 0
    for info in infos:
        print(_line(info))
        for key, value in sorted(info["metadata"].items()):
            print(f"  {key}: {value}")
        for channel, n in info["channels"].items():
            print(f"  {channel:18} {n:8d}")
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    from webapp.core.recording_recovery import RecordingBusyError, is_complete, recover

    failed = 0
    for path in _existing(args.file):
        if is_complete(path):
            print(f"{path.name}: complete already")
            continue
        try:
            done = recover(path)
        except RecordingBusyError as exc:
            stderr(f"sopra: error: {exc}; not touched")
            failed += 1
            continue
        except Exception as exc:  # a file this cannot read: say so, go on with the others
            stderr(f"sopra: error: {path.name}: {exc}")
            failed += 1
            continue
        print(
            f"{path.name}: recovered {done.messages} messages in {done.seconds:.2f} s "
            f"({done.bytes_before / 1e6:.2f} → {done.bytes_after / 1e6:.2f} MB, indexed)"
        )
    return 1 if failed else 0


def register(sub: argparse._SubParsersAction) -> None:
    recording = sub.add_parser(
        "recording",
        help="list, inspect and recover the MCAP recordings of sopra serve",
        description="Recordings are MCAP files (JSON messages with JSON schemas, one channel per "
        "wire topic) under <data-dir>/recordings/; Foxglove and the mcap library open them. A "
        "recording cut short by a crash has no index: `recover` rewrites it as a complete, "
        "indexed file (sopra serve does so at start-up).",
    )
    recording_sub = recording.add_subparsers(dest="recording", metavar="ACTION", required=True)
    p = recording_sub.add_parser("list", help="the recordings of a data directory")
    add_common(p, json_output=True)
    add_data_dir_flag(p)
    p.set_defaults(func=cmd_list)
    p = recording_sub.add_parser("info", help="channels, message counts, time span, metadata")
    add_common(p, json_output=True)
    p.add_argument("file", type=Path, nargs="+", metavar="FILE")
    p.set_defaults(func=cmd_info)
    p = recording_sub.add_parser("recover", help="rewrite unfinished recordings as indexed MCAP")
    add_common(p)
    p.add_argument("file", type=Path, nargs="+", metavar="FILE")
    p.set_defaults(func=cmd_recover)
