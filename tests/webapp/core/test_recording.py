"""The recorder: MCAP files that round-trip, carry seq and both clocks, rotate, and stay
readable when the writer dies mid-file (kill -9)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from hw.messages import MocapBody, MocapFrame, TelemetryEvent, ValveCommand
from webapp.core.recording import (
    CHANNEL_TYPES,
    Recorder,
    as_client,
    channel_of,
    read_recording,
    recording_files,
    topic_of,
)

REPO = Path(__file__).resolve().parents[3]


def _cmd(seq: int) -> ValveCommand:
    return ValveCommand(
        seq=seq, t_ns=time.time_ns(), pressure_pa=[1000.0 * seq] * 8, gripper_closed=False
    )


def _frame(seq: int) -> MocapFrame:
    body = MocapBody(name="tip", position_m=[0.0, 0.0, -0.3], wxyz=[1.0, 0, 0, 0], valid=True)
    return MocapFrame(seq=seq, t_ns=time.time_ns(), bodies=[body])


def _contiguous(seqs: list[int]) -> bool:
    return seqs == list(range(1, len(seqs) + 1))


def test_round_trip(tmp_path: Path) -> None:
    """Every message comes back on its channel with gap-free seq, both clocks and its body."""
    rec = Recorder()
    rec.start(tmp_path)
    mono0 = time.monotonic_ns()
    for i in range(1, 301):
        rec.record("valves/cmd", _cmd(i))
        if i % 2 == 0:
            rec.record("mocap/frame", _frame(i // 2))
    with as_client("rest alice", 7):
        rec.command("set_target", position_m=[0.0, 0.01, -0.3])
    rec.command("estop")
    rec.record("telemetry/events", TelemetryEvent(t_ns=time.time_ns(), kind="mode", detail="x"))
    rec.close()
    (path,) = recording_files(tmp_path)
    messages = list(read_recording(path))
    by_channel: dict[str, list] = {}
    for m in messages:
        by_channel.setdefault(m.channel, []).append(m)
    assert {k: len(v) for k, v in by_channel.items()} == {
        "valves/cmd": 300,
        "mocap/frame": 150,
        "commands": 2,
        "telemetry/events": 1,
    }
    for msgs in by_channel.values():
        assert _contiguous([m.seq for m in msgs])
        assert [m.data["rec_seq"] for m in msgs] == [m.seq for m in msgs]
        for m in msgs:
            assert m.data["t_ns"] == m.log_time_ns
            assert m.data["monotonic_ns"] >= mono0
    cmds = by_channel["valves/cmd"]
    assert [m.data["msg"]["seq"] for m in cmds] == list(range(1, 301))
    assert cmds[5].data["msg"]["pressure_pa"] == [6000.0] * 8
    assert cmds[5].publish_time_ns == cmds[5].data["msg"]["t_ns"]
    first, second = (m.data["msg"] for m in by_channel["commands"])
    assert first == {
        "command": "set_target",
        "client": "rest alice",
        "client_seq": 7,
        "args": {"position_m": [0.0, 0.01, -0.3]},
    }
    assert second["client"] == "server" and second["client_seq"] is None


def test_finished_file_has_json_channels_and_schemas(tmp_path: Path) -> None:
    """A closed file has a summary: every channel JSON-encoded with a JSON schema, its topic
    the Zenoh key it travels on (`sopra/<robot>/…`)."""
    rec = Recorder()
    rec.start(tmp_path, {"robot": "keys"})
    rec.record("valves/cmd", _cmd(1))
    rec.close()
    with open(recording_files(tmp_path)[0], "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(topics) == {topic_of(channel, "keys") for channel in CHANNEL_TYPES}
    assert "sopra/keys/hw/valves/cmd" in topics and "sopra/keys/telemetry/state" in topics
    assert {channel_of(t) for t in topics} == set(CHANNEL_TYPES)
    for channel in topics.values():
        assert channel.message_encoding == "json"
        schema = summary.schemas[channel.schema_id]
        assert schema.encoding == "jsonschema"
        assert json.loads(schema.data)["required"] == ["rec_seq", "t_ns", "monotonic_ns", "msg"]


def test_copy_mid_write_loses_at_most_about_a_second(tmp_path: Path) -> None:
    """A file copied while being written (no summary, no footer) reads up to ~1 s ago."""
    rec = Recorder(flush_s=0.5)
    rec.start(tmp_path / "rec")
    t_end = time.monotonic() + 2.5
    i = 0
    while time.monotonic() < t_end:
        i += 1
        rec.record("valves/cmd", _cmd(i))
        time.sleep(0.002)
    copied_ns = time.time_ns()
    shutil.copy(recording_files(tmp_path / "rec")[0], tmp_path / "cut.mcap")
    rec.close()
    messages = list(read_recording(tmp_path / "cut.mcap"))
    assert _contiguous([m.seq for m in messages])
    assert (copied_ns - messages[-1].log_time_ns) * 1e-9 < 1.2
    assert len(list(read_recording(recording_files(tmp_path / "rec")[0]))) == i


def test_truncated_anywhere_reads_a_prefix(tmp_path: Path) -> None:
    """Cut at any byte, a file reads without error and yields a gap-free prefix."""
    rec = Recorder(flush_s=0.05)
    rec.start(tmp_path / "rec")
    for i in range(1, 201):
        rec.record("valves/cmd", _cmd(i))
        if i % 40 == 0:
            time.sleep(0.12)  # several chunks
    rec.close()
    data = recording_files(tmp_path / "rec")[0].read_bytes()
    counts = []
    for cut in range(0, len(data), max(1, len(data) // 300)):
        path = tmp_path / "cut.mcap"
        path.write_bytes(data[:cut])
        seqs = [m.seq for m in read_recording(path)]
        assert _contiguous(seqs)
        counts.append(len(seqs))
    assert counts == sorted(counts) and counts[-1] >= 160


_WRITER = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from hw.messages import ValveCommand
    from webapp.core.recording import Recorder
    rec = Recorder()
    rec.start(Path(sys.argv[1]))
    print("started", flush=True)
    seq = 0
    while True:
        seq += 1
        rec.record("valves/cmd", ValveCommand(
            seq=seq, t_ns=time.time_ns(), pressure_pa=[0.0] * 8, gripper_closed=False))
        time.sleep(0.002)
    """
)


def test_writer_killed_with_sigkill(tmp_path: Path) -> None:
    """After SIGKILL of a recording process, its file reads up to about a second before."""
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(tmp_path)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == b"started"
        time.sleep(3.3)
        killed_ns = time.time_ns()
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    (path,) = recording_files(tmp_path)
    messages = list(read_recording(path))
    assert len(messages) > 500
    assert _contiguous([m.seq for m in messages])
    assert [m.data["msg"]["seq"] for m in messages] == [m.seq for m in messages]
    lost_s = (killed_ns - messages[-1].log_time_ns) * 1e-9
    assert lost_s < 1.3, f"lost the last {lost_s:.2f} s"


def test_rotation_keeps_seq_across_files(tmp_path: Path) -> None:
    """Files rotate by age; each one is complete and seq runs on across them."""
    rec = Recorder(rotate_s=0.3, flush_s=0.1)
    rec.start(tmp_path)
    for i in range(1, 401):
        rec.record("valves/cmd", _cmd(i))
        time.sleep(0.0025)
    rec.close()
    files = recording_files(tmp_path)
    # ≥ 1 s of recording at rotate_s 0.3: it rotated (how often depends on when the writer
    # thread got to run on a busy machine).
    assert len(files) >= 2
    assert files == rec.files
    seqs = [m.seq for f in files for m in read_recording(f)]
    assert _contiguous(seqs) and len(seqs) == 400
    for f in files:
        with open(f, "rb") as stream:
            assert make_reader(stream).get_summary() is not None  # finished properly


def test_files_opened_in_one_millisecond_are_listed_in_the_order_opened(
    tmp_path: Path,
) -> None:
    """A recorder that opens a second file in the same millisecond names it `…Z-1.mcap`,
    then `…Z-2.mcap`: listed (and so pruned and replayed) after `…Z.mcap`, and `-10` after
    `-2`, though by name alone '-' sorts before '.'; a name no recorder gives goes among
    the others by name."""
    opened = [
        "sopra-20261224T101500.120Z.mcap",
        "sopra-20261224T101500.120Z-1.mcap",
        "sopra-20261224T101500.120Z-2.mcap",
        "sopra-20261224T101500.120Z-10.mcap",
        "sopra-20261224T101500.121Z.mcap",
        "sopra-20261224T101600.000Z.mcap",
    ]
    for name in [*reversed(opened), "sopra-copy.mcap", "notes.txt"]:
        (tmp_path / name).write_bytes(b"")
    assert [p.name for p in recording_files(tmp_path)] == [*opened, "sopra-copy.mcap"]


def test_idle_and_unknown_channel() -> None:
    """record() before start is a no-op; an unknown channel is a KeyError."""
    rec = Recorder()
    rec.record("valves/cmd", _cmd(1))
    assert rec.stats.recorded == 0 and not rec.active
    rec.close()


def test_unknown_channel_raises(tmp_path: Path) -> None:
    """Recording on a channel the files don't declare is refused."""
    rec = Recorder()
    rec.start(tmp_path)
    try:
        with pytest.raises(KeyError):
            rec.record("nope", {})
    finally:
        rec.close()


def test_numpy_values_are_recorded(tmp_path: Path) -> None:
    """Command arguments may be numpy arrays and scalars."""
    np = pytest.importorskip("numpy")
    rec = Recorder()
    rec.start(tmp_path)
    rec.command("set_target", position_m=np.array([0.0, 0.1, -0.3]), gain=np.float64(2.0))
    rec.close()
    (msg,) = read_recording(recording_files(tmp_path)[0])
    assert msg.data["msg"]["args"] == {"position_m": [0.0, 0.1, -0.3], "gain": 2.0}


def test_a_message_is_stamped_when_it_happened_if_told(tmp_path: Path) -> None:
    """`record(..., monotonic_ns=t)`: a message that arrived earlier (on a Zenoh thread, before
    the loop took it) carries that moment on both clocks; without it, the moment of the call."""
    rec = Recorder()
    rec.start(tmp_path)
    wall_before, mono_before = time.time_ns(), time.monotonic_ns()
    arrived_ns = mono_before - 4_000_000  # 4 ms ago
    rec.record("mocap/frame", _frame(1), monotonic_ns=arrived_ns)
    rec.record("mocap/frame", _frame(2))
    wall_after = time.time_ns()
    rec.close()
    early, now = read_recording(recording_files(tmp_path)[0])
    assert early.data["monotonic_ns"] == arrived_ns
    # The wall clock of that moment: 4 ms before `wall_before` (within the clocks' reads).
    assert abs(early.log_time_ns - (wall_before - 4_000_000)) < 200_000
    assert early.data["t_ns"] == early.log_time_ns
    assert now.data["monotonic_ns"] >= mono_before
    assert wall_before <= now.log_time_ns <= wall_after
