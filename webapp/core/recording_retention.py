"""Keeping a recordings directory within a size (`prune`): the oldest files go first.

An idle `sopra serve` records about 9 MB a minute (every frame, valve state and command as
JSON), so a server left running would fill its disk in days. As each new file opens (at
start and at each rotation) the recorder deletes the oldest `sopra-*.mcap` files until the
rest fit; never the file it writes or a newer one, nor one some process holds locked (a
second server writing into the same directory, or a recovery: webapp/core/recording.py,
`_File`).
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path
from typing import BinaryIO, NamedTuple

GB = 10**9
"""Bytes per GB, as the CLI's `--recordings-max-gb` counts them."""
DEFAULT_RECORDINGS_MAX_GB = 10.0
"""`sopra serve` keeps its recordings within this many GB: about 18 hours of an idle server,
the oldest deleted first."""


class Deleted(NamedTuple):
    path: Path
    size_bytes: int


def prune(directory: Path, max_bytes: int, keep: Path) -> list[Deleted]:
    """Delete the oldest `sopra-*.mcap` in `directory` (by name: their UTC start) until all of
    them together hold at most `max_bytes`. Only files named before `keep` (the file just
    opened) go, and none that an open file holds locked: another server's newest file may
    not hold its lock yet. Returns what was deleted, oldest first. A file that vanished or
    cannot be deleted is passed over."""
    files: list[tuple[Path, int]] = []
    for path in sorted(directory.glob("sopra-*.mcap")):
        try:
            files.append((path, path.stat().st_size))
        except OSError:  # deleted meanwhile
            continue
    total = sum(size for _, size in files)
    deleted: list[Deleted] = []
    for path, size in files:
        if total <= max_bytes:
            break
        if path >= keep:  # the file being written, or another writer's newer one
            break
        if not _delete_unless_locked(path):
            continue
        total -= size
        deleted.append(Deleted(path, size))
    return deleted


def _delete_unless_locked(path: Path) -> bool:
    """Unlink `path` while holding its lock (so nobody takes it meanwhile); False if another
    open file holds the lock, or the file cannot be opened or deleted."""
    try:
        with open(path, "rb") as f:
            return unlink_held(f, path)
    except OSError:
        return False


def unlink_held(f: BinaryIO, path: Path) -> bool:
    """Lock the open file `f` and unlink `path` if the name still names it; False if another
    open file holds the lock, or the name now names another file (a recovery's atomic rename
    between the open and the lock: webapp/core/recording_recovery.py). OSError as unlink's."""
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    held, named = os.fstat(f.fileno()), os.stat(path)
    if (held.st_dev, held.st_ino) != (named.st_dev, named.st_ino):
        return False
    path.unlink()
    return True
