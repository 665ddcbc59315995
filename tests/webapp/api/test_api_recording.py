"""What the live server records: the wire's messages at the moment they arrived."""

from __future__ import annotations

import time
from pathlib import Path

from sopra_api_harness import LiveServer

from webapp.core.recording import read_recording, recording_files


def test_frames_and_valve_states_are_recorded_at_their_arrival(
    live: LiveServer, tmp_path: Path
) -> None:
    """A mocap frame or valve state waits in the link's inbox for the loop's next tick (up to
    a period); its recorded clocks are those of its arrival on the Zenoh thread, the same
    `arrival_ns` the loop's watchdogs use, not the tick's."""
    runtime = live.runtime
    assert runtime is not None and runtime.link is not None
    link = runtime.link
    live.call(lambda: runtime.recorder.start(tmp_path))
    try:
        arrivals: dict[tuple[str, int, int], int] = {}  # (channel, seq, t_ns) → arrival_ns
        deadline = time.monotonic() + 10.0  # 1 s here; more on a loaded machine
        while len(arrivals) < 200 and time.monotonic() < deadline:
            for name, latest in (
                ("mocap/frame", link.latest_mocap),
                ("valves/state", link.latest_valve_state),
            ):
                if latest is not None:
                    arrivals[(name, latest[0].seq, latest[0].t_ns)] = latest[1]
            time.sleep(0.002)
    finally:
        live.call(runtime.recorder.close)
    recorded = {
        (m.channel, m.data["msg"]["seq"], m.data["msg"]["t_ns"]): m.data["monotonic_ns"]
        for path in recording_files(tmp_path)
        for m in read_recording(path, {"mocap/frame", "valves/state"})
    }
    seen = [key for key in arrivals if key in recorded]
    assert {key[0] for key in seen} == {"mocap/frame", "valves/state"}, arrivals
    # All but a few, taken from the link as the recorder started or closed, are recorded.
    assert len(seen) >= max(150, len(arrivals) - 4), f"{len(seen)} of {len(arrivals)} recorded"
    wrong = {key: recorded[key] - arrivals[key] for key in seen if recorded[key] != arrivals[key]}
    assert not wrong, f"recorded later than their arrival by [ns]: {wrong}"
