"""The simulator's wake-ups (hw/sim/bridge.py): it wakes for what is due on the wire, a
frame's release and a valve state, not for a frame's capture, and still releases each frame
on time, before any later plant step. In process: the bridge's loop on a thread, its link a
real Zenoh session listening on loopback (multicast scouting off); its sleeps, plant steps,
captures and publications are counted as they pass."""

from __future__ import annotations

import statistics
import threading
import time

from control.description import RobotDescription
from hw.keys import Keys
from hw.messages import MocapFrame, ValveState
from hw.session import ZenohSettings
from hw.sim.bridge import BridgeSettings, SimBridge

WINDOW_S = 2.0


class CountingBridge(SimBridge):
    """The real bridge; each sleep between wake-ups is counted (one per wake-up)."""

    sleeps = 0

    def _sleep_until_due(self, start_ns: int, sim_t: float, dt: float, next_s: float) -> None:
        self.sleeps += 1
        super()._sleep_until_due(start_ns, sim_t, dt, next_s)


def test_the_simulator_wakes_to_release_frames_and_state_not_to_capture(
    endpoint: str, description: RobotDescription
) -> None:
    """Over 2 s at 200 Hz mocap and 100 Hz valve state: frames and states at their rates
    (±10 %); at most 1.1 wake-ups per frame or state (a wake-up at each capture as well would
    be 400/s); frames no later past their due time (stamp + latency, p50)
    than the valve states, which have wake-ups of their own, past their stamps + 1 ms; and
    at least 3 in 4 frames out with no plant step run between their capture and their
    publication (a wake-up that stepped on to its end before sending would run 4; a late
    wake-up of a loaded machine may run one)."""
    settings = BridgeSettings(mocap_rate_hz=200.0, valve_rate_hz=100.0)
    bridge = CountingBridge(
        description, ZenohSettings(listen=(endpoint,)), Keys("wakes"), settings=settings
    )
    latency_ns = round(bridge.plant_config.mocap_latency_s * 1e9)
    frames: list[tuple[MocapFrame, int]] = []
    states: list[tuple[ValveState, int]] = []
    steps = [0]
    step_at_capture: list[int] = []  # by seq: a frame's seq counts captures from 0
    steps_after_capture: list[int] = []  # by frame published
    plant_step, capture = bridge.plant.step, bridge.mocap.capture

    def counted_step() -> None:
        plant_step()
        steps[0] += 1

    def counted_capture(t_ns: int) -> None:
        step_at_capture.append(steps[0])
        capture(t_ns)

    publish_frame, publish_state = bridge.link.publish_mocap_frame, bridge.link.publish_valve_state

    def frame_out(frame: MocapFrame) -> None:
        frames.append((frame, time.time_ns()))
        steps_after_capture.append(steps[0] - step_at_capture[frame.seq])
        publish_frame(frame)

    def state_out(state: ValveState) -> None:
        states.append((state, time.time_ns()))
        publish_state(state)

    bridge.plant.step = counted_step  # type: ignore[method-assign]
    bridge.mocap.capture = counted_capture  # type: ignore[method-assign]
    bridge.link.publish_mocap_frame = frame_out  # type: ignore[method-assign]
    bridge.link.publish_valve_state = state_out  # type: ignore[method-assign]
    thread = threading.Thread(target=bridge.run, name="sim", daemon=True)
    thread.start()
    try:
        time.sleep(0.5)  # started and settled
        f0, s0, w0, t0 = len(frames), len(states), bridge.sleeps, time.monotonic()
        time.sleep(WINDOW_S)
        f1, s1, w1, t1 = len(frames), len(states), bridge.sleeps, time.monotonic()
    finally:
        bridge.stop()
        thread.join(5.0)
    assert not thread.is_alive(), "the bridge did not stop"

    span_s = t1 - t0
    n_frames, n_states, wakes = f1 - f0, s1 - s0, w1 - w0
    frame_lag_ms = [(out - f.t_ns - latency_ns) / 1e6 for f, out in frames[f0:f1]]
    state_lag_ms = [(out - s.t_ns) / 1e6 for s, out in states[s0:s1]]
    after = steps_after_capture[f0:f1]
    right_after = sum(1 for n in after if n == 0) / len(after)
    print(
        f"\nsimulator: {wakes / span_s:.0f} wake-ups/s for {n_frames / span_s:.0f} frames/s "
        f"and {n_states / span_s:.0f} valve states/s; past their due time (p50/max): frames "
        f"{statistics.median(frame_lag_ms):.2f}/{max(frame_lag_ms):.2f} ms, valve states "
        f"{statistics.median(state_lag_ms):.2f}/{max(state_lag_ms):.2f} ms; frames out with "
        f"no plant step after their capture {right_after:.0%} (most steps after one: {max(after)})"
    )
    assert abs(n_frames / span_s / settings.mocap_rate_hz - 1.0) <= 0.10
    assert abs(n_states / span_s / settings.valve_rate_hz - 1.0) <= 0.10
    assert wakes <= 1.1 * (n_frames + n_states), (wakes, n_frames, n_states)
    assert statistics.median(frame_lag_ms) <= statistics.median(state_lag_ms) + 1.0
    assert right_after >= 0.75, sorted(after)[-10:]
