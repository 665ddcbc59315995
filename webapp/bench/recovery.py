"""How long `sopra serve` takes to make a crash-cut recording whole: a file of 60 s of the
served traffic (telemetry 50 Hz, valve commands and mocap frames 200 Hz, valve state
100 Hz, as real messages through the real `Recorder`), cut short as `kill -9` leaves it
(no summary or footer, the last chunk in half), then `recover`ed
(webapp/core/recording_recovery.py)."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from hw.messages import MocapBody, MocapFrame, TelemetryState, ValveCommand, ValveState
from webapp.core.recording import Recorder, recording_files
from webapp.core.recording_recovery import is_complete, recover

RECORDED_S = 60.0
BODIES = ("mount", "stage", "seg1", "tip", "object", "tape_roll_1", "tape_roll_2", "table")


def _served_traffic(recorder: Recorder, seconds: float) -> int:
    """Record `seconds` of the served streams (stamped as if live); messages recorded."""
    t0 = time.time_ns()
    n = 0
    rng = np.random.default_rng(0)  # varied values: they compress as live ones do
    for k in range(int(seconds * 200)):
        t_ns = t0 + k * 5_000_000
        p = rng.uniform(0.0, 6e4, 8).tolist()
        recorder.record(
            "valves/cmd", ValveCommand(seq=k, t_ns=t_ns, pressure_pa=p, gripper_closed=False)
        )
        bodies = [
            MocapBody(
                name=b, position_m=[0.01 * i, 0.0, -0.3], wxyz=[1.0, 0.0, 0.0, 0.0], valid=True
            )
            for i, b in enumerate(BODIES)
        ]
        recorder.record("mocap/frame", MocapFrame(seq=k, t_ns=t_ns, bodies=bodies))
        n += 2
        if k % 2 == 0:
            recorder.record("valves/state", ValveState(seq=k, t_ns=t_ns, pressure_pa=p))
            n += 1
        if k % 4 == 0:
            state = TelemetryState(
                t_ns=t_ns,
                q=[0.04, 0.1, -0.1, 0.05, 0.02],
                q_dot=[0.0] * 5,
                tip_position_m=[0.03, 0.0, -0.31],
                target_position_m=[0.03, 0.0, -0.31],
                tip_error_m=0.001,
                pressure_pa=p,
                measured_pressure_pa=p,
                mode="running",
                mocap_age_s=0.004,
                valve_state_age_s=0.006,
            )
            recorder.record("telemetry/state", state)
            n += 1
        while n - recorder.stats.recorded > 20_000:  # let the writer keep up (memory)
            time.sleep(0.05)
    return n


def bench_recovery(seconds: float = RECORDED_S) -> dict[str, Any]:
    """Write, cut and recover one recording of `seconds` of served traffic."""
    with tempfile.TemporaryDirectory() as tmp:
        recorder = Recorder(rotate_s=10 * seconds, rotate_bytes=2**40)
        recorder.start(Path(tmp), {"robot": "bench"})
        messages = _served_traffic(recorder, seconds)
        recorder.close(timeout_s=120.0)
        (path,) = recording_files(tmp)
        size = path.stat().st_size
        with open(path, "r+b") as f:  # as kill -9 leaves it: mid-chunk, no summary
            f.truncate(int(size * 0.98))
            os.fsync(f.fileno())
        assert not is_complete(path)
        done = recover(path)
        return {
            "recorded_s": seconds,
            "messages_written": messages,
            "messages_recovered": done.messages,
            "bytes": size,
            "seconds": done.seconds,
        }
