"""`sopra recording list|info|recover` on a data directory with a recording cut by `kill -9`
(written by a real Recorder process) and one finished normally."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from webapp.core.recording import Recorder, recording_files
from webapp.core.recording_recovery import is_complete

ROOT = Path(__file__).resolve().parents[3]
CUT = (
    "import os, signal; from pathlib import Path; from webapp.core.recording import Recorder; "
    "r = Recorder(); r.start(Path({d!r}), {{'robot': 'cli'}}); "
    "[r.record('telemetry/events', {{'n': i}}) for i in range(500)]; "
    "import time; time.sleep(1.5); os.kill(os.getpid(), signal.SIGKILL)"
)


def sopra(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "webapp.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )


def data_dir_with_a_cut_and_a_finished_recording(tmp_path: Path) -> tuple[Path, Path, Path]:
    recordings = tmp_path / "recordings"
    finished = Recorder()
    finished.start(recordings, {"robot": "cli"})
    finished.record("telemetry/events", {"n": 0})
    finished.close()
    subprocess.run([sys.executable, "-c", CUT.format(d=str(recordings))], cwd=ROOT, timeout=60)
    done, cut = recording_files(recordings)
    assert is_complete(done) and not is_complete(cut)
    return tmp_path, done, cut


def test_list_info_and_recover(tmp_path: Path) -> None:
    data, done, cut = data_dir_with_a_cut_and_a_finished_recording(tmp_path)
    listed = sopra("recording", "list", "--data-dir", str(data))
    assert listed.returncode == 0, listed.stderr
    assert f"{done.name}  complete" in listed.stdout and f"{cut.name}  unfinished" in listed.stdout
    assert "sopra recording recover FILE" in listed.stdout
    doc = json.loads(sopra("recording", "list", "--data-dir", str(data), "--json").stdout)
    assert [d["state"] for d in doc] == ["complete", "unfinished"]
    assert (
        doc[1]["channels"]["sopra/cli/telemetry/events"] >= 1
        and doc[1]["metadata"]["robot"] == "cli"
    )

    recovered = sopra("recording", "recover", str(done), str(cut))
    assert recovered.returncode == 0, recovered.stderr
    assert f"{done.name}: complete already" in recovered.stdout
    assert f"{cut.name}: recovered" in recovered.stdout and "indexed" in recovered.stdout
    assert is_complete(cut)

    info = sopra("recording", "info", str(cut))
    assert (
        info.returncode == 0
        and "complete" in info.stdout
        and "sopra/cli/telemetry/events" in info.stdout
    )
    assert "robot: cli" in info.stdout


def test_a_missing_file_is_a_usage_error(tmp_path: Path) -> None:
    for action in ("info", "recover"):
        result = sopra("recording", action, str(tmp_path / "nope.mcap"))
        assert result.returncode == 2
        assert result.stderr.strip() == f"sopra: error: no such recording: {tmp_path / 'nope.mcap'}"
    empty = sopra("recording", "list", "--data-dir", str(tmp_path))
    assert empty.returncode == 0 and "no recordings in" in empty.stderr


def test_replay_of_nothing_is_a_usage_error(tmp_path: Path) -> None:
    """`sopra replay` with a missing file, or a directory without recordings, exits 2."""
    missing = sopra("replay", str(tmp_path / "nope.mcap"))
    assert missing.returncode == 2 and "no such recording" in missing.stderr
    empty = sopra("replay", str(tmp_path))
    assert empty.returncode == 2 and "no recordings" in empty.stderr
