"""Recordings cut short by `kill -9` made whole (webapp/core/recording_recovery.py): the
writer is a real process killed mid-recording; the seeking reader of the `mcap` library
(what Foxglove-like tools use) must open every file afterwards."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from webapp.core.recording import channel_of, read_recording, recording_files
from webapp.core.recording_recovery import (
    RECOVERING_SUFFIX,
    Recovery,
    is_complete,
    recover,
    recover_directory,
    summarize,
)

ROOT = Path(__file__).resolve().parents[3]
# Messages at about the served rates (valve commands at 200 Hz, events beside them), files
# rotating every `rotate_s`, until killed.
WRITER = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from hw.messages import ValveCommand
    from webapp.core.recording import Recorder
    rec = Recorder(rotate_s=float(sys.argv[2]), flush_s=0.2)
    rec.start(Path(sys.argv[1]), {"robot": "crash"})
    print("recording", flush=True)
    seq = 0
    while True:
        seq += 1
        rec.record("valves/cmd", ValveCommand(
            seq=seq, t_ns=time.time_ns(), pressure_pa=[100.0 * (seq % 600)] * 8,
            gripper_closed=False))
        rec.record("telemetry/events", {"seq": seq})
        time.sleep(0.005)
    """
)


def start_writer(directory: Path, rotate_s: float) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(directory), str(rotate_s)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == "recording"
    return proc


def crashed_recording(directory: Path, seconds: float, rotate_s: float = 60.0) -> list[Path]:
    """Record for `seconds` in a writer process, then `kill -9` it; its files."""
    proc = start_writer(directory, rotate_s)
    time.sleep(seconds)
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    return recording_files(directory)


def seeking_count(path: Path) -> int:
    with open(path, "rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages())


def test_a_killed_recording_opens_in_a_seeking_reader_after_recovery(tmp_path: Path) -> None:
    """kill -9 mid-recording (files rotating every second): the newest file has no index
    and the seeking reader refuses it; after `recover_directory` every file opens in the
    seeking reader with ≥ 99 % of the messages the linear reader found before, in order,
    with statistics and chunk indexes (if it holds any message), and nothing was written
    twice."""
    files = crashed_recording(tmp_path, 3.5, rotate_s=1.0)
    assert len(files) >= 3
    linear = {p: [(m.channel, m.seq) for m in read_recording(p)] for p in files}
    cut = [p for p in files if not is_complete(p)]
    assert cut == [files[-1]] and all(summarize(p)["state"] == "unfinished" for p in cut)
    with pytest.raises(Exception):  # noqa: B017 (whatever the reader raises: it cannot open it)
        seeking_count(cut[0])

    done = recover_directory(tmp_path)
    assert [d.path for d in done if isinstance(d, Recovery)] == cut
    total_linear = sum(len(v) for v in linear.values())
    total_seeking = 0
    for path in files:
        assert is_complete(path)
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            assert summary is not None and summary.statistics is not None
            # A file the kill cut before its first chunk holds no message, so no index.
            assert summary.chunk_indexes or not linear[path], path
            messages = reader.iter_messages(log_time_order=False)
            got = [(channel_of(c.topic), m.sequence) for _s, c, m in messages]
            assert summary.statistics.message_count == len(got)
        assert got == linear[path][: len(got)]
        total_seeking += len(got)
    print(f"\nlinear reader {total_linear} messages, seeking reader after recovery {total_seeking}")
    assert total_seeking >= 0.99 * total_linear
    assert recover_directory(tmp_path) == []  # complete now: nothing to do


def test_a_recording_being_written_is_left_alone(tmp_path: Path) -> None:
    """While its writer lives, an open recording is incomplete but not unfinished, from the
    moment it is opened (before its first flush too): neither `recover_directory` nor
    `sopra recording recover` touches it."""
    proc = start_writer(tmp_path, 60.0)
    try:
        (path,) = recording_files(tmp_path)  # at once: the writer has just opened it
        assert summarize(path)["state"] == "being written" and recover_directory(tmp_path) == []
        time.sleep(1.0)
        size = path.stat().st_size
        assert not is_complete(path) and summarize(path)["state"] == "being written"
        assert summarize(path)["state"] == "being written"
        assert recover_directory(tmp_path) == []
        cli = subprocess.run(
            [sys.executable, "-m", "webapp.cli", "recording", "recover", str(path)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert cli.returncode == 1 and "being written" in cli.stderr
        assert (
            path.stat().st_size >= size
            and not path.with_name(path.name + RECOVERING_SUFFIX).exists()
        )
    finally:
        proc.kill()
        proc.wait(10)


def test_an_empty_file_and_a_cut_recovery_are_handled(tmp_path: Path) -> None:
    """A file cut before its header reached the disk becomes an empty valid MCAP; the
    leftover of a recovery that was itself interrupted is removed and its original kept."""
    empty = tmp_path / "sopra-20260101T000000.000Z.mcap"
    empty.write_bytes(b"")
    (original,) = crashed_recording(tmp_path / "cut", 1.0)
    original = original.rename(tmp_path / original.name)
    before = original.read_bytes()
    leftover = tmp_path / f"{original.name}{RECOVERING_SUFFIX}"
    leftover.write_bytes(b"half a rewrite")
    done = recover_directory(tmp_path)
    assert not leftover.exists()
    assert [d.path for d in done if isinstance(d, Recovery)] == [empty, original]
    assert seeking_count(empty) == 0 and is_complete(empty)
    assert seeking_count(original) == sum(1 for _ in read_recording_bytes(before, tmp_path))


def test_a_file_gone_since_the_listing_is_passed_over(tmp_path: Path) -> None:
    """A file listed and then deleted (another server's retention in a shared directory)
    is nothing to recover and no failure: it stands here as a link to a file that is not
    there, which the listing shows and opening cannot find; the other files are recovered."""
    (cut,) = crashed_recording(tmp_path / "cut", 0.5)
    cut = cut.rename(tmp_path / cut.name)
    (tmp_path / "sopra-20260101T000000.000Z.mcap").symlink_to(tmp_path / "deleted.mcap")
    done = recover_directory(tmp_path)
    assert [d.path for d in done if isinstance(d, Recovery)] == [cut]
    assert [d for d in done if not isinstance(d, Recovery)] == []


def read_recording_bytes(data: bytes, tmp: Path) -> list[object]:
    copy = tmp / "copy.bin"
    copy.write_bytes(data)
    return list(read_recording(copy))


def test_a_corrupt_chunk_is_the_end_of_the_readable_data(tmp_path: Path) -> None:
    """Garbage over the middle of a cut file (a power loss): recovery keeps what precedes it,
    the file opens in the seeking reader, and nothing raises (sopra serve starts)."""
    (path,) = crashed_recording(tmp_path, 2.0)
    size = path.stat().st_size
    with open(path, "r+b") as f:
        f.seek(size // 2)
        f.write(bytes(range(256)) * 4)
    done = recover_directory(tmp_path)
    assert len(done) == 1 and isinstance(done[0], Recovery), done
    assert 0 < seeking_count(path) == done[0].messages


def test_recover_keeps_the_files_metadata_schemas_and_clocks(tmp_path: Path) -> None:
    """The rewrite holds the same schemas (JSON schema per channel), channels, `sopra`
    metadata and each message's log time, publish time, sequence and bytes."""
    (path,) = crashed_recording(tmp_path, 1.5)
    before = [
        (m.channel, m.seq, m.log_time_ns, m.publish_time_ns, m.data) for m in read_recording(path)
    ]
    result = recover(path)
    assert result.messages == len(before) and result.bytes_after > 0
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        (meta,) = [m for m in reader.iter_metadata() if m.name == "sopra"]
        assert meta.metadata["robot"] == "crash"
    after = [
        (m.channel, m.seq, m.log_time_ns, m.publish_time_ns, m.data) for m in read_recording(path)
    ]
    assert after == before
    info = summarize(path)
    assert info["state"] == "complete" and info["messages"] == len(before)
    # Topics are the Zenoh keys the messages travel on.
    assert info["channels"]["sopra/crash/hw/valves/cmd"] > 0
    assert info["channels"]["sopra/crash/telemetry/events"] > 0
    assert info["metadata"]["robot"] == "crash"
