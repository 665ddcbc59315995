"""`sopra bridge sim` as a real subprocess over real Zenoh on loopback: rates, actuation
through the wire, the valve watchdog, hostile payloads, liveliness and argument errors.

The test plays the server: it listens on a free port (a `hw.link.Link`, or a bare Zenoh
session where raw bytes must be published) and the bridge connects with `--zenoh-connect`.
Figures measured here are printed (`pytest -s` shows them).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import math
import os
import signal
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator
from typing import Any

import numpy as np
import pytest
import zenoh

from control.description import RobotDescription
from hw.keys import Keys
from hw.link import Link
from hw.messages import (
    MessageError,
    MocapFrame,
    ValveCommand,
    ValveState,
    decode_mocap_frame,
    decode_valve_command,
    decode_valve_state,
)
from hw.session import ZenohSettings, open_session
from hw.sim.bridge import WATCHDOG_FAULT

KEYS = Keys()
N = 8
PISTON, PAM = 6, 7
MOCAP_RATE_HZ = 200.0
BODIES = {"mount", "stage", "seg1", "tip", "object", "tape_roll_1", "tape_roll_2", "table"}


Bridge = Any
"""conftest.BridgeProcess: .proc (Popen), .pid, .alive(), .stderr(), .stop()."""
SpawnBridge = Callable[..., Bridge]


async def wait_until(pred: Callable[[], bool], what: str, timeout_s: float = 5.0) -> float:
    """Poll `pred` every 2 ms on the loop; return the monotonic time [s] it first held."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.002)
    return time.monotonic()


class Recorder:
    """Everything a Link delivers, with arrival times [ns] (monotonic, this process)."""

    def __init__(self) -> None:
        self.frames: list[tuple[MocapFrame, int]] = []
        self.states: list[tuple[ValveState, int]] = []
        self.alive: list[tuple[str, bool, int]] = []

    def link(self, endpoint: str) -> Link:
        return Link(
            ZenohSettings.server(endpoint),
            KEYS,
            N,
            asyncio.get_running_loop(),
            on_mocap=lambda f, t: self.frames.append((f, t)),
            on_valve_state=lambda s, t: self.states.append((s, t)),
            on_alive=lambda name, alive: self.alive.append((name, alive, time.monotonic_ns())),
        )


@contextlib.asynccontextmanager
async def commanding(
    link: Link, setpoint: list[float], period_s: float = 0.01
) -> AsyncIterator[list[int]]:
    """Send `setpoint` (mutable: change it in place) every `period_s` with increasing seq.

    Yields a list whose last element is the monotonic send time [ns] of the newest command.
    """
    sent: list[int] = []
    stop = asyncio.Event()

    async def send() -> None:
        seq = 1
        while not stop.is_set():
            t = time.monotonic_ns()
            link.publish_valve_command(
                ValveCommand(
                    seq=seq, t_ns=time.time_ns(), pressure_pa=list(setpoint), gripper_closed=False
                )
            )
            sent.append(t)
            seq += 1
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), period_s)

    task = asyncio.create_task(send())
    try:
        yield sent
    finally:
        stop.set()
        await task


def body(frame: MocapFrame, name: str) -> np.ndarray:
    (b,) = [b for b in frame.bodies if b.name == name]
    return np.array(b.position_m)


def mean_position(rec: Recorder, name: str, since_ns: int) -> np.ndarray:
    """Mean mocap position of a body over the frames that arrived after `since_ns`."""
    got = [body(f, name) for f, t in rec.frames if t >= since_ns]
    assert got, f"no frames since {since_ns}"
    return np.mean(got, axis=0)


def run_with_bridge(
    endpoint: str,
    spawn_bridge: SpawnBridge,
    test: Callable[[Link, Recorder, Bridge], Awaitable[None]],
    *args: str,
) -> None:
    """Start a Link on `endpoint`, a bridge connecting to it, wait for both streams, run test."""

    async def main() -> None:
        rec = Recorder()
        link = rec.link(endpoint)
        link.start()
        try:
            proc = spawn_bridge("--zenoh-connect", endpoint, *args)
            try:
                await wait_until(
                    lambda: bool(rec.frames) and bool(rec.states), "first frame and state", 10.0
                )
            except AssertionError:
                raise AssertionError(f"bridge never spoke; stderr:\n{proc.stderr()}") from None
            await test(link, rec, proc)
            assert proc.alive(), f"bridge died; stderr:\n{proc.stderr()}"
        finally:
            link.close()

    asyncio.run(main())


# --- rates and content ------------------------------------------------------------------------


def test_frames_and_valve_state_arrive_at_their_rates(
    endpoint: str, spawn_bridge: SpawnBridge
) -> None:
    """Mocap frames at --mocap-rate ±15 %, strictly increasing seq, all bodies; state ≥ 50 Hz."""

    async def test(link: Link, rec: Recorder, proc: Bridge) -> None:
        await asyncio.sleep(0.3)  # let the route settle
        f0, s0 = len(rec.frames), len(rec.states)
        await asyncio.sleep(2.0)
        frames, states = rec.frames[f0:], rec.states[s0:]
        span_s = (frames[-1][1] - frames[0][1]) * 1e-9
        rate = (len(frames) - 1) / span_s
        stamped_rate = (len(frames) - 1) / ((frames[-1][0].t_ns - frames[0][0].t_ns) * 1e-9)
        state_rate = (len(states) - 1) / ((states[-1][1] - states[0][1]) * 1e-9)
        print(
            f"\nmocap {rate:.1f} Hz by arrival, {stamped_rate:.1f} Hz by t_ns "
            f"(asked {MOCAP_RATE_HZ:g}); valve state {state_rate:.1f} Hz"
        )
        assert abs(rate / MOCAP_RATE_HZ - 1) < 0.15
        assert abs(stamped_rate / MOCAP_RATE_HZ - 1) < 0.15
        assert state_rate >= 50.0
        seqs = [f.seq for f, _ in rec.frames]
        assert all(b > a for a, b in itertools.pairwise(seqs)), "seq not increasing"
        for f, _ in frames:
            assert {b.name for b in f.bodies} == BODIES
            assert all(b.valid for b in f.bodies)
        mount = body(frames[-1][0], "mount")
        np.testing.assert_array_equal(mount, [0.0, 0.0, 0.0])
        # No command yet: the watchdog holds the valves vented.
        assert all(s.fault == WATCHDOG_FAULT for s, _ in states)
        assert all(p == 0.0 for s, _ in states for p in s.pressure_pa)

    run_with_bridge(endpoint, spawn_bridge, test, "--mocap-rate", f"{MOCAP_RATE_HZ:g}")


# --- actuation through the wire ---------------------------------------------------------------


@pytest.mark.parametrize("plant", ["pcc", "rod"])
def test_pressure_steps_move_the_reported_arm(
    endpoint: str, spawn_bridge: SpawnBridge, plant: str
) -> None:
    """PAM step lifts the stage, a chamber step moves the tip away from it, the piston lowers;
    on either arm model (`--plant`)."""

    async def settle(seconds: float) -> int:
        """Wait `seconds`, then 0.1 s more; return the time the averaging window opened."""
        await asyncio.sleep(seconds)
        t = time.monotonic_ns()
        await asyncio.sleep(0.1)
        return t

    async def test(link: Link, rec: Recorder, proc: Bridge) -> None:
        setpoint = [0.0] * N
        async with commanding(link, setpoint) as sent:
            await wait_until(lambda: rec.states[-1][0].fault is None, "the fault to clear")
            stage0 = mean_position(rec, "stage", await settle(0.3))[2]

            # At rest the stage's weight presses the tip onto the table; lift it clear first.
            setpoint[PAM] = 1.9e5
            t = await settle(0.6)
            stage_up, tip0 = mean_position(rec, "stage", t)[2], mean_position(rec, "tip", t)
            print(f"\nPAM step: stage z {stage0 * 1e3:.1f} → {stage_up * 1e3:.1f} mm")
            assert stage_up > stage0 + 0.03

            k = 1  # segment 1, chamber 2 at 120° from +x
            setpoint[k] = 40000.0
            moved = (mean_position(rec, "tip", await settle(0.8)) - tip0)[:2]
            u = np.array([math.cos(2 * math.pi / 3), math.sin(2 * math.pi / 3)])
            print(f"chamber 2 step: tip moved {np.round(moved * 1e3, 1)} mm")
            assert np.linalg.norm(moved) > 0.03
            assert -moved @ u > 0.98 * np.linalg.norm(moved)
            state = rec.states[-1][0]
            assert state.fault is None and state.seq > 1
            assert state.pressure_pa[k] == pytest.approx(40000.0, rel=0.01)
            assert state.pressure_pa[PAM] == pytest.approx(1.9e5, rel=0.01)

            setpoint[k], setpoint[PAM], setpoint[PISTON] = 0.0, 0.0, 0.5e5
            stage_down = mean_position(rec, "stage", await settle(0.6))[2]
            print(f"piston step: stage z {stage_up * 1e3:.1f} → {stage_down * 1e3:.1f} mm")
            assert stage_down < stage_up - 0.03
            # Valve state echoes the newest command applied (sent every 10 ms).
            assert rec.states[-1][0].seq >= len(sent) - 5
            said = {"pcc": "; pcc plant ", "rod": "; rod (10 links/segment) plant "}[plant]
            assert said in proc.stderr()

    run_with_bridge(endpoint, spawn_bridge, test, "--plant", plant)


# --- watchdog ---------------------------------------------------------------------------------


def test_watchdog_vents_within_150_ms_of_the_last_command(
    endpoint: str, spawn_bridge: SpawnBridge
) -> None:
    """Commands stop: within 150 ms the state shows a fault and every pressure is < 1 kPa."""

    async def test(link: Link, rec: Recorder, proc: Bridge) -> None:
        # 30 kPa vents below 1 kPa in ~26 ms (τ = 8 ms): 100 ms watchdog + that + one 10 ms
        # state period fits in 150 ms. (From 2 bar the valves alone need ~49 ms.)
        setpoint = [30000.0, 0.0, 20000.0, 0.0, 30000.0, 0.0, 0.0, 30000.0]
        async with commanding(link, setpoint) as sent:
            await wait_until(
                lambda: (
                    rec.states[-1][0].fault is None and rec.states[-1][0].pressure_pa[0] > 29000.0
                ),
                "pressurized and healthy",
            )
        last_ns = sent[-1]
        n_before = len(rec.states)
        await asyncio.sleep(0.4)
        after = [(s, t) for s, t in rec.states[n_before:] if t > last_ns]
        fault_ns = next(t for s, t in after if s.fault is not None)
        vented_ns = next(t for s, t in after if s.fault is not None and max(s.pressure_pa) < 1000.0)
        fault_ms, vented_ms = (fault_ns - last_ns) * 1e-6, (vented_ns - last_ns) * 1e-6
        print(f"\nwatchdog: fault after {fault_ms:.1f} ms, all < 1 kPa after {vented_ms:.1f} ms")
        assert fault_ms < 150.0
        assert vented_ms < 150.0
        assert all(s.fault == WATCHDOG_FAULT for s, t in after if t >= vented_ns)
        # Before the timeout the bridge still holds the last setpoint.
        early = [s for s, t in after if t - last_ns < 80e6]
        assert early and all(s.fault is None for s in early)

        # The next valid command clears the fault.
        async with commanding(link, [0.0] * N):
            await wait_until(lambda: rec.states[-1][0].fault is None, "the fault to clear", 2.0)

    run_with_bridge(endpoint, spawn_bridge, test)


# --- hostile payloads (raw Zenoh session as the server) ---------------------------------------


def hostile_payloads() -> dict[str, bytes]:
    """Payloads a valve bridge must drop, by what is wrong with them."""
    ok = {"seq": 999, "t_ns": 1, "pressure_pa": [1000.0] * N, "gripper_closed": False}
    nan_json = json.dumps({**ok, "pressure_pa": [math.nan] * N})  # json.dumps writes NaN
    return {
        "garbage": b"\x00\xff\xfe not json \x80",
        "empty": b"",
        "nan": nan_json.encode(),
        "infinity": nan_json.replace("NaN", "Infinity").encode(),
        "overflow": json.dumps(ok).replace("1000.0", "1e999").encode(),
        "seven channels": json.dumps({**ok, "pressure_pa": [1000.0] * 7}).encode(),
        "nine channels": json.dumps({**ok, "pressure_pa": [1000.0] * 9}).encode(),
        "strings": json.dumps({**ok, "pressure_pa": ["1e5"] * N}).encode(),
        "negative seq": json.dumps({**ok, "seq": -1}).encode(),
        "no gripper": json.dumps({k: v for k, v in ok.items() if k != "gripper_closed"}).encode(),
        "a list": b"[1, 2, 3]",
    }


def valid_command(seq: int, value_pa: float) -> bytes:
    return json.dumps(
        {"seq": seq, "t_ns": time.time_ns(), "pressure_pa": [value_pa] * N, "gripper_closed": False}
    ).encode()


@pytest.fixture
def raw_server(endpoint: str) -> Iterator[tuple[zenoh.Session, zenoh.Publisher, dict[str, list]]]:
    """A bare Zenoh session listening on `endpoint`: a valves/cmd publisher and received
    (payload, arrival ns) lists for valves/state and mocap/frame."""
    session = open_session(ZenohSettings.server(endpoint))
    got: dict[str, list[tuple[bytes, int]]] = {"state": [], "frame": []}
    lock = threading.Lock()

    def keep(name: str) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            with lock:
                got[name].append((sample.payload.to_bytes(), time.monotonic_ns()))

        return on_sample

    entities = [
        session.declare_subscriber(KEYS.valves_state, keep("state")),
        session.declare_subscriber(KEYS.mocap_frame, keep("frame")),
    ]
    publisher = session.declare_publisher(KEYS.valves_cmd)
    entities.append(publisher)
    try:
        yield session, publisher, got
    finally:
        for entity in reversed(entities):
            entity.undeclare()
        session.close()


def test_hostile_payloads_neither_crash_the_bridge_nor_exceed_limits(
    endpoint: str,
    spawn_bridge: SpawnBridge,
    raw_server: tuple[zenoh.Session, zenoh.Publisher, dict[str, list]],
    description: RobotDescription,
) -> None:
    """Hostile valves/cmd payloads: the bridge lives on, stays vented, pressures stay ≤ limits.

    Garbage, NaN, wrong channel counts and the like never feed the watchdog; valid commands of
    ±1e7 Pa are applied clamped to [0, limit]; frames keep arriving throughout.
    """
    _, publisher, got = raw_server
    limits = list(description.pressure_limits_pa)
    proc = spawn_bridge("--zenoh-connect", endpoint)
    deadline = time.monotonic() + 10.0
    while not (got["frame"] and got["state"]):
        assert time.monotonic() < deadline, f"bridge never spoke:\n{proc.stderr()}"
        time.sleep(0.01)

    def states_since(t_ns: int) -> list[ValveState]:
        return [decode_valve_state(p, N) for p, t in list(got["state"]) if t >= t_ns]

    def frames_since(t_ns: int) -> int:
        return sum(1 for _, t in list(got["frame"]) if t >= t_ns)

    # Phase 1: hostile payloads only, 0.5 s. The watchdog keeps the valves vented.
    hostile = hostile_payloads()
    for name, payload in hostile.items():  # each one really is malformed
        with pytest.raises(MessageError):
            decode_valve_command(payload, N)
            pytest.fail(f"{name} decodes")
    t1 = time.monotonic_ns()
    for _ in range(25):
        for payload in hostile.values():
            publisher.put(payload)
        time.sleep(0.02)
    phase1 = states_since(t1)
    assert phase1 and all(s.fault == WATCHDOG_FAULT and max(s.pressure_pa) == 0 for s in phase1)
    assert all(s.seq != 999 for s in phase1), "a malformed command was applied"
    assert frames_since(t1) > 50 and proc.alive()

    # Phase 2: valid commands at 1e7 Pa on every channel, interleaved with the hostile ones.
    t2 = time.monotonic_ns()
    for seq in range(1, 60):
        publisher.put(valid_command(seq, 1e7))
        publisher.put(hostile["nan"])
        publisher.put(hostile["seven channels"])
        time.sleep(0.01)
    time.sleep(0.05)
    phase2 = states_since(t2)
    assert phase2[-1].fault is None, "valid over-limit commands are applied (clamped)"
    for s in phase2:
        assert all(0.0 <= p <= lim for p, lim in zip(s.pressure_pa, limits, strict=True)), s
    np.testing.assert_allclose(phase2[-1].pressure_pa, limits, rtol=0.01)

    # Phase 3: −1e7 Pa: clamped to 0, never negative.
    t3 = time.monotonic_ns()
    for seq in range(60, 100):
        publisher.put(valid_command(seq, -1e7))
        time.sleep(0.01)
    phase3 = states_since(t3)
    assert all(min(s.pressure_pa) >= 0.0 for s in phase3)
    assert max(phase3[-1].pressure_pa) < 1000.0

    t4 = time.monotonic_ns()
    time.sleep(0.2)
    assert proc.alive(), f"bridge died:\n{proc.stderr()}"
    assert frames_since(t4) > 20, "frames stopped arriving"
    for payload, _ in list(got["frame"])[-20:]:
        decode_mocap_frame(payload)  # still well-formed


# --- liveliness -------------------------------------------------------------------------------


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_liveliness_follows_the_bridge_process(
    endpoint: str, spawn_bridge: SpawnBridge, sig: signal.Signals
) -> None:
    """valves_alive and mocap_alive turn True once the bridge runs, False within 3 s of its end."""

    async def main() -> None:
        rec = Recorder()
        link = rec.link(endpoint)
        link.start()
        try:
            assert not link.valves_alive and not link.mocap_alive
            t_spawn = time.monotonic()
            proc = spawn_bridge("--zenoh-connect", endpoint)
            t_up = await wait_until(
                lambda: link.valves_alive and link.mocap_alive, "bridge alive", 10.0
            )
            await asyncio.sleep(0.2)
            t_kill = time.monotonic()
            os.kill(proc.pid, sig)
            t_down = await wait_until(
                lambda: not link.valves_alive and not link.mocap_alive, "bridge gone", 5.0
            )
            rc = await asyncio.to_thread(proc.proc.wait, 5)
            print(
                f"\nliveliness: up {t_up - t_spawn:.2f} s after spawn, down "
                f"{(t_down - t_kill) * 1e3:.1f} ms after {sig.name}; exit {rc}"
            )
            assert t_down - t_kill < 3.0
            if sig == signal.SIGKILL:
                assert rc == -signal.SIGKILL
            else:
                assert rc == 0, proc.stderr()
                assert "stopped" in proc.stderr()
            names = [(name, alive) for name, alive, _ in rec.alive]
            assert set(names) == {
                ("valves", True),
                ("mocap", True),
                ("valves", False),
                ("mocap", False),
            }
        finally:
            link.close()

    asyncio.run(main())


def test_sigterm_stops_a_bridge_that_cannot_reach_its_server(
    spawn_bridge: SpawnBridge, endpoint: str
) -> None:
    """SIGTERM ends a bridge still retrying its connection, with exit code 0."""
    proc = spawn_bridge("--zenoh-connect", endpoint)  # nobody listens: it keeps retrying
    # Its start line follows its signal handlers (a loaded machine takes seconds to get there).
    deadline = time.monotonic() + 60.0
    while "sopra bridge sim: robot" not in proc.stderr():
        assert proc.alive() and time.monotonic() < deadline, proc.stderr()
        time.sleep(0.05)
    time.sleep(0.5)  # retrying by now
    assert proc.alive()
    assert proc.stop() == 0, proc.stderr()
    assert not proc.alive()
