"""Keeping a recordings directory within a size (`prune`): the oldest files go first.

An idle `sopra serve` records about 9 MB a minute (every frame, valve state and command as
JSON), so a server left running would fill its disk in days. After each rotation the
recorder deletes the oldest `sopra-*.mcap` files until the rest fit; never the file it
writes, nor one another process holds (a second server writing into the same directory, or
a recovery), which keep their lock (webapp/core/recording.py, `_File`).
"""

from __future__ import annotations

import fcntl
from pathlib import Path
from typing import NamedTuple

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
    them together hold at most `max_bytes`; `keep` (the file being written) and files that
    another open file holds locked are never deleted. Returns what was deleted, oldest first.
    A file that vanished or cannot be deleted is passed over."""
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
        if path == keep or not _delete_unless_locked(path):
            continue
        total -= size
        deleted.append(Deleted(path, size))
    return deleted


def _delete_unless_locked(path: Path) -> bool:
    """Unlink `path` while holding its lock (so nobody takes it meanwhile); False if another
    open file holds the lock, or the file cannot be opened or deleted."""
    try:
        with open(path, "rb") as f:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return False
            path.unlink()
    except OSError:
        return False
    return True
