"""Keeping a recordings directory within a size (`prune`): the oldest files go first.

An idle `sopra serve` records about 9 MB a minute (every frame, valve state and command as
JSON), so a server left running would fill its disk in days. As each new file opens (at
start and at each rotation) the recorder deletes the oldest `sopra-*.mcap` files until the
rest fit; never the file it writes or a newer one, nor one some process holds locked (a
second server writing into the same directory, or a recovery: webapp/core/recording.py,
`_File`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import BinaryIO, NamedTuple

from webapp.core.recording_recovery import RecordingBusyError, exclusive

GB = 10**9
"""Bytes per GB, as the CLI's `--recordings-max-gb` counts them."""
DEFAULT_RECORDINGS_MAX_GB = 10.0
"""`sopra serve` keeps its recordings within this many GB: about 18 hours of an idle server,
the oldest deleted first."""


class Deleted(NamedTuple):
    path: Path
    size_bytes: int


def prune(files: list[Path], max_bytes: int, keep: Path) -> list[Deleted]:
    """Delete the oldest of a directory's recordings (`files`, oldest first, as
    `webapp.core.recording.recording_files` lists them) until all of them together hold at
    most `max_bytes`. Only files named before `keep` (the file just opened) go, and none a
    process holds locked: another server's newest file may not hold its lock yet. Returns
    what was deleted, oldest first. A file that vanished or cannot be deleted is passed
    over."""
    sized: list[tuple[Path, int]] = []
    for path in files:
        try:
            sized.append((path, path.stat().st_size))
        except OSError:  # deleted meanwhile
            continue
    total = sum(size for _, size in sized)
    deleted: list[Deleted] = []
    for path, size in sized:
        if total <= max_bytes or path >= keep:  # fits, or the new file or a newer one
            break
        try:
            with exclusive(path) as f:
                if not unlink_if_named(f, path):
                    continue
        except (RecordingBusyError, OSError):
            continue
        total -= size
        deleted.append(Deleted(path, size))
    return deleted


def unlink_if_named(f: BinaryIO, path: Path) -> bool:
    """Unlink `path` if it still names the open file `f`; False if it now names another file
    (a recovery's atomic rename between the open and the lock:
    webapp/core/recording_recovery.py). OSError as unlink's."""
    held, named = os.fstat(f.fileno()), os.stat(path)
    if (held.st_dev, held.st_ino) != (named.st_dev, named.st_ino):
        return False
    path.unlink()
    return True
