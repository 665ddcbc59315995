"""`sopra replay`: a recording in the 3D view, with a timeline; no control path."""

from __future__ import annotations

import argparse
import signal
import threading
from pathlib import Path

from webapp.cli.common import UsageError, add_common, stderr


def cmd_replay(args: argparse.Namespace) -> int:
    from control.description import load_description
    from control.model import channel_names
    from webapp.core.recording import recording_files
    from webapp.replay import Replay, load_timeline

    files: list[Path] = []
    for path in args.file:
        if path.is_dir():
            files += recording_files(path)
        elif path.is_file():
            files.append(path)
        else:
            raise UsageError(f"no such recording: {path}")
    if not files:
        raise UsageError(f"no recordings (sopra-*.mcap) in {', '.join(map(str, args.file))}")
    description = load_description(args.config)
    stderr(f"reading {len(files)} file(s)…")
    try:
        timeline = load_timeline(files)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if timeline.skipped:
        stderr(
            f"skipped {len(timeline.skipped)} file(s) deleted after they were listed "
            f"(a server's retention?): {', '.join(timeline.skipped)}"
        )
    replay = Replay(timeline, description, args.host, args.viser_port, channel_names(description))
    replay.start()
    host = "localhost" if args.host in ("127.0.0.1", "0.0.0.0", "::") else args.host
    print(
        f"sopra replay: {len(timeline.states)} states over {timeline.duration_s:.1f} s "
        f"(no control: nothing here reaches the arm)\n  3D view   http://{host}:{replay.port}/\n"
        "  Ctrl-C stops it.",
        flush=True,
    )
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        stop.wait()
    finally:
        replay.stop()
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay",
        help="play a recording back in the 3D view (timeline, play/pause, speed; no control)",
        description="Serves the same 3D view as sopra serve from recorded telemetry: the arm, "
        "target, tip trace, objects and the pressure and tip-error plots, with a timeline "
        "slider, play/pause and speed. It opens no Zenoh session: nothing reaches a valve. "
        "Give files, or a recordings directory (its files play as one timeline).",
    )
    add_common(p)
    p.add_argument("file", type=Path, nargs="+", metavar="FILE_OR_DIR")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--viser-port", type=int, default=8080, metavar="PORT", help="default 8080")
    p.set_defaults(func=cmd_replay)
