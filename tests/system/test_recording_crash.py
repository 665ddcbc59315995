"""`sopra serve` killed by `kill -9` mid-recording, then started again on the same data
directory: it recovers the cut recording at start-up (webapp/core/recording_recovery.py),
says so in its event log, and every file then opens in the `mcap` library's seeking reader."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import httpx
import pytest
from mcap.reader import make_reader
from sopra_test_support import ServeProcess

from webapp.core.recording import read_recording, recording_files
from webapp.core.recording_recovery import is_complete


@pytest.mark.system
@pytest.mark.timeout(600)  # two server start-ups on a machine that may be slow
def test_a_crashed_servers_recording_is_recovered_at_the_next_start(tmp_path: Path) -> None:
    data = tmp_path / "data"
    first = ServeProcess(data, "crash0", tmp_path / "serve1.log")
    try:
        first.wait_live()
        time.sleep(3.0)  # a few flushes of every channel
    finally:
        first.stop(signal.SIGKILL)
    recordings = data / "recordings"
    files = recording_files(recordings)
    cut = [p for p in files if not is_complete(p)]
    assert cut, "kill -9 left no unfinished recording"
    linear = sum(1 for p in files for _ in read_recording(p))
    assert linear > 0

    second = ServeProcess(data, "crash0", tmp_path / "serve2.log")
    try:
        second.wait_live()
        events = httpx.get(f"{second.api}/api/telemetry/events", timeout=10).json()["events"]
        notes = [e["detail"] for e in events if e["kind"] == "recording"]
        assert [n for n in notes if n.startswith(f"recovered unfinished recording {cut[0].name}")]
        assert f"recovered unfinished recording {cut[0].name}" in second.output()
        # Every file of the first run now opens in the seeking reader, with ≥ 99 % of what
        # the linear reader found before recovery (the second run's own file is still open).
        seeking = 0
        for path in files:
            assert is_complete(path), path
            with open(path, "rb") as f:
                seeking += sum(1 for _ in make_reader(f).iter_messages())
        print(f"\nlinear reader {linear} messages before recovery, seeking reader {seeking} after")
        assert seeking >= 0.99 * linear
    finally:
        second.stop()
    for path in recording_files(recordings):  # the second run ended cleanly: all complete
        assert is_complete(path), path
