"""Keeping the recordings within a size: the oldest files go, never the one being written nor
one another open file holds locked; the recorder prunes at each new file and says what went."""

from __future__ import annotations

import fcntl
import os
import time
from pathlib import Path

import pytest

from control.description import load_description
from hw.messages import ValveCommand
from webapp.core.recording import Recorder, read_recording, recording_files
from webapp.core.recording_retention import Deleted, prune, unlink_if_named
from webapp.core.runtime import Runtime, ServeSettings


def _files(directory: Path, sizes: list[int]) -> list[Path]:
    """sopra-*.mcap files named in start order (long before any file a recorder opens now),
    of the given sizes [bytes]."""
    paths = []
    for i, size in enumerate(sizes):
        path = directory / f"sopra-20000101T1200{i:02d}.000Z.mcap"
        path.write_bytes(b"x" * size)
        paths.append(path)
    return paths


def test_the_oldest_files_go_until_the_rest_fit(tmp_path: Path) -> None:
    a, b, c, d = _files(tmp_path, [400, 300, 200, 100])
    other = tmp_path / "notes.txt"
    other.write_bytes(b"y" * 5000)
    assert prune(recording_files(tmp_path), 1000, keep=d) == []  # exactly the cap: nothing goes
    assert prune(recording_files(tmp_path), 350, keep=d) == [Deleted(a, 400), Deleted(b, 300)]
    assert set(tmp_path.iterdir()) == {c, d, other}  # other files are not recordings


def test_the_file_being_written_newer_and_locked_files_stay(tmp_path: Path) -> None:
    """Over the cap, the kept file, files named after it (another writer's newest) and one
    that an open file holds locked (a second server, a recovery) are passed over; a newer
    file goes instead."""
    a, b, c, d = _files(tmp_path, [100, 100, 100, 100])
    with open(a, "rb") as held:
        fcntl.flock(held.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert prune(recording_files(tmp_path), 0, keep=c) == [Deleted(b, 100)]
    assert sorted(tmp_path.iterdir()) == [a, c, d]
    assert prune(recording_files(tmp_path), 0, keep=c) == [Deleted(a, 100)]  # its lock released
    assert prune(recording_files(tmp_path), 0, keep=c) == [] and c.exists() and d.exists()


def test_a_name_that_now_names_another_file_is_not_deleted(tmp_path: Path) -> None:
    """A recovery renames its rewritten file over the original while holding the original's
    lock: whoever opened the name before the rename then locks the old file, so the new one
    must not go by its name."""
    (a,) = _files(tmp_path, [100])
    with open(a, "rb") as before_rename:
        fresh = tmp_path / "rewritten"
        fresh.write_bytes(b"z" * 100)
        os.replace(fresh, a)  # the name now names another inode
        assert not unlink_if_named(before_rename, a)
    assert a.read_bytes() == b"z" * 100
    with open(a, "rb") as f:
        assert unlink_if_named(f, a)  # the same file: it goes
    assert not a.exists()


def _cmd(seq: int) -> ValveCommand:
    return ValveCommand(seq=seq, t_ns=time.time_ns(), pressure_pa=[1e3] * 8, gripper_closed=False)


def test_the_recorder_prunes_at_each_new_file_and_says_what_went(tmp_path: Path) -> None:
    """Files rotating by size with a cap of about three of them: the oldest are deleted as new
    ones open, each reported; the directory stays within the cap plus the open file, the
    newest files read back whole, and `files` lists only what is left."""
    rec = Recorder(rotate_bytes=20_000, flush_s=0.05, max_bytes=60_000)
    went: list[Deleted] = []
    prunes: list[list[Deleted]] = []
    rec.on_pruned = prunes.append
    rec.start(tmp_path)
    deadline = time.monotonic() + 30.0
    seq = 0
    while len(rec.files) + sum(map(len, prunes)) < 8:
        assert time.monotonic() < deadline, "the recorder did not rotate 8 files in 30 s"
        for _ in range(50):
            seq += 1
            rec.record("valves/cmd", _cmd(seq))
        time.sleep(0.02)
    rec.close()
    went = [d for deleted in prunes for d in deleted]
    assert all(prunes)  # told only of prunes that deleted something
    left = recording_files(tmp_path)
    assert went and all(not d.path.exists() for d in went)
    assert [d.path for d in went] == sorted(d.path for d in went)  # oldest first
    assert max(d.path for d in went) < min(left)  # only older files than any kept
    assert rec.files == left
    assert sum(p.stat().st_size for p in left[:-1]) <= 60_000
    seqs = [m.seq for p in left for m in read_recording(p)]
    assert seqs == list(range(seqs[0], seq + 1))  # the kept ones are whole, to the last


def test_serve_settings_take_a_positive_size_or_none() -> None:
    description = load_description()
    assert ServeSettings().recordings_max_gb == 10.0
    assert Runtime(ServeSettings(recordings_max_gb=None), description).recorder.max_bytes is None
    runtime = Runtime(ServeSettings(recordings_max_gb=0.5), description)
    assert runtime.recorder.max_bytes == 500_000_000
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="--recordings-max-gb must be a positive size"):
            ServeSettings(recordings_max_gb=bad)


def test_the_server_starts_by_pruning_and_logs_each_file_it_deletes(tmp_path: Path) -> None:
    """A data directory over the cap when the server starts: its oldest recordings go as the
    first file opens, with one event (recorded in that file too) for the first prune of the
    server's life, and none for later ones, which would crowd the event log."""
    old = _files(tmp_path, [600_000, 600_000, 600_000, 600_000])
    runtime = Runtime(ServeSettings(recordings_max_gb=0.0015), load_description())
    runtime.recorder.start(tmp_path)
    try:
        assert [p.exists() for p in old] == [False, False, True, True]
        details = [ev.detail for ev in runtime.events if ev.kind == "recording"]
        assert details == [
            "recordings reached 0.0015 GB (--recordings-max-gb): deleted the 2 oldest "
            "(1.2 MB); from now on the oldest go as new ones open"
        ]
        runtime._recordings_pruned([Deleted(old[2], 600_000)])
        assert len([ev for ev in runtime.events if ev.kind == "recording"]) == 1
    finally:
        runtime.recorder.close()
    (first,) = recording_files(tmp_path)[-1:]
    events = [m.data["msg"]["detail"] for m in read_recording(first, {"telemetry/events"})]
    assert events == details
