"""Fault injection against the served system: each fault, its asserted reaction and the
time bound it meets. Reaction times are printed (`pytest -s`).

Mocap faults and the killed bridge run against an in-process `Runtime` + `TaskRunner` (as
`sopra serve` composes them, without the web parts) and a `sopra bridge sim
--fault-injection` child; faults are requested on `sopra/<robot>/sim/fault`
(hw/sim/faults.py). The killed and restarted server are `sopra serve --no-sim` processes
with the bridge as a separate process that outlives them.

At 200 Hz mocap the hold threshold is 3 periods = 15 ms, the safe latch 500 ms.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import sopra_test_support
import zenoh
from sopra_test_support import REPO, BridgeProcess, ServerThread, free_port

from hw.keys import Keys
from hw.messages import ValveState, decode_valve_state
from hw.session import ZenohSettings, open_session
from hw.sim.bridge import WATCHDOG_FAULT
from webapp.core.runtime import VALVES_LOST, ServeSettings
from webapp.core.task_runner import TaskStatus

ROBOT = f"faults{os.getpid()}"
KEYS = Keys(ROBOT)
HOLD = "holding pressures"
LATCHED = "latched until POST /api/reset"
wait_for = functools.partial(sopra_test_support.wait_for, every=0.01)


class Bridge(BridgeProcess):
    """`sopra bridge sim --fault-injection` listening on its own port (so injectors and
    observers reach it directly) and connecting to the server."""

    def __init__(self, server_endpoint: str, stderr_path: Path) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        super().__init__(
            [
                *["--robot", ROBOT, "--zenoh-connect", server_endpoint],
                *["--zenoh-listen", self.endpoint, "--fault-injection"],
            ],
            stderr_path,
        )
        self.session: zenoh.Session | None = None

    def connect(self) -> None:
        """A session of the test's, connected to the bridge, to inject faults and watch."""
        self.session = open_session(ZenohSettings(connect=(self.endpoint,)))

    def inject(self, **fault: float) -> int:
        """Publish a fault request; returns time.monotonic_ns() just before."""
        assert self.session is not None
        t = time.monotonic_ns()
        self.session.put(KEYS.sim_fault, json.dumps(fault).encode())
        return t

    def kill(self) -> int:
        t = time.monotonic_ns()
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(5)
        return t

    def stop(self) -> int:
        if self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()
            self.session = None
        return super().stop()

    def stderr(self) -> str:
        return super().stderr()[-3000:]


class Served(ServerThread):
    """Runtime + TaskRunner on an asyncio loop in a thread (the server), bridges as children."""

    def __init__(self, tmp_path: Path) -> None:
        self.tmp_path = tmp_path
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        super().__init__(
            ServeSettings(
                zenoh_listen=(self.endpoint,),
                robot=ROBOT,
                data_dir=tmp_path / "data",
                workspace_samples=2000,
            )
        )
        self.bridges: list[Bridge] = []

    def stop(self) -> None:
        for bridge in self.bridges:
            bridge.stop()
        super().stop()

    @property
    def control(self) -> Any:
        assert self.runtime is not None and self.runtime.control is not None
        return self.runtime.control

    def start_bridge(self) -> Bridge:
        bridge = Bridge(self.endpoint, self.tmp_path / f"bridge{len(self.bridges)}.stderr")
        self.bridges.append(bridge)
        bridge.connect()
        try:
            wait_for(
                lambda: self.control.mode == "holding" and not self.control.faults,
                30,
                "the arm to hold",
            )
        except AssertionError:
            raise AssertionError(f"arm not live; bridge stderr:\n{bridge.stderr()}") from None
        time.sleep(1.0)  # frames steady, period measured, the fault subscription matched
        return bridge

    def faults_since(self, t_ns: int) -> list[tuple[float, str, bool]]:
        """Fault transitions after t_ns: (seconds after t_ns, fault, raised)."""
        log = self.call(lambda: list(self.control.fault_log))
        return [((t - t_ns) * 1e-9, text, raised) for t, text, raised in log if t >= t_ns]


@pytest.fixture
def served(tmp_path: Path) -> Iterator[Served]:
    s = Served(tmp_path)
    s.start()
    try:
        yield s
    finally:
        s.stop()


def hold_episodes(log: list[tuple[float, str, bool]]) -> list[tuple[float, float | None]]:
    """(raised at, cleared at) of each 'holding pressures' fault in a transition log [s]."""
    out: list[tuple[float, float | None]] = []
    for t, text, raised in log:
        if HOLD not in text:
            continue
        if raised:
            out.append((t, None))
        elif out and out[-1][1] is None:
            out[-1] = (out[-1][0], t)
    return out


def latched(log: list[tuple[float, str, bool]]) -> list[tuple[float, str]]:
    return [(t, text) for t, text, raised in log if raised and LATCHED in text]


def report(name: str, log: list[tuple[float, str, bool]]) -> None:
    episodes = ", ".join(
        f"{a * 1e3:.0f}→{b * 1e3:.0f} ms" if b is not None else f"{a * 1e3:.0f} ms→"
        for a, b in hold_episodes(log)
    )
    print(f"\n{name}: holds [{episodes or 'none'}]; latched {latched(log) or 'none'}")


def baseline_holds(served: Served, seconds: float = 1.0) -> int:
    """Hold episodes without any injected fault (scheduling jitter on a loaded machine)."""
    t0 = time.monotonic_ns()
    time.sleep(seconds)
    return len(hold_episodes(served.faults_since(t0)))


# --- mocap faults ---------------------------------------------------------------------------


Log = list[tuple[float, str, bool]]
ATTEMPTS = 3
"""Each scenario is tried up to this often: on a loaded machine a stall of the bridge or
the server (seen as holds in the baseline, or a latch nobody injected) can spoil one run;
a wrong reaction fails every attempt."""


def test_mocap_drops_delays_and_freezes(served: Served) -> None:
    """Dropped, delayed and frozen frames: each with its reaction and bound (one bridge)."""
    bridge = served.start_bridge()
    runtime = served.runtime
    assert runtime is not None
    noise = baseline_holds(served)
    print(f"\nbaseline: {noise} hold episodes in 1 s without faults")

    def rearm() -> None:
        wait_for(lambda: served.call(runtime.reset), 5.0, "re-arm")
        wait_for(lambda: served.control.mode == "holding", 1.0, "holding after reset")

    def scenario(name: str, settle_s: float, check: Callable[[Log], None], **fault: float) -> None:
        for attempt in range(1, ATTEMPTS + 1):
            if served.control.mode != "holding":
                rearm()  # a stall latched it since the last attempt
                time.sleep(0.5)
            t0 = bridge.inject(**fault)
            time.sleep(settle_s)
            log = served.faults_since(t0)
            report(f"{name} (attempt {attempt})", log)
            try:
                assert served.control.mode == "holding", f"{name}: mode {served.control.mode}"
                assert not latched(log), f"{name}: latched {latched(log)}"
                check(log)
                return
            except AssertionError:
                if attempt == ATTEMPTS:
                    raise
                time.sleep(1.0)

    def first_hold(log: Log) -> tuple[float, float]:
        episodes = hold_episodes(log)
        assert episodes and episodes[0][1] is not None, f"no complete hold: {episodes}"
        raised, cleared = episodes[0]
        assert cleared is not None
        return raised, cleared

    # 1 frame lost: a 10 ms gap, under the 15 ms threshold: no fault.
    scenario("drop 1", 0.5, lambda log: _no_holds(log), drop_frames=1)

    # 5 frames (30 ms gap): hold flagged ~15 ms after the last frame, cleared when frames
    # return, within 80 ms of the injection.
    def drop5(log: Log) -> None:
        raised, cleared = first_hold(log)
        assert raised < 0.04 and cleared < 0.08 and 0.005 <= cleared - raised <= 0.04

    scenario("drop 5", 0.5, drop5, drop_frames=5)

    # 20 frames (105 ms gap): a hold of ~90 ms, not the safe state.
    def drop20(log: Log) -> None:
        raised, cleared = first_hold(log)
        assert raised < 0.04 and 0.06 <= cleared - raised <= 0.14 and cleared < 0.16

    scenario("drop 20", 0.6, drop20, drop_frames=20)

    # Frames 50 ms late for 1 s: one hold of ~35 ms when the delay starts, then frames flow
    # (late but fresh); at its end the queued frames follow in a burst (no gap).
    def delay50(log: Log) -> None:
        raised, cleared = first_hold(log)
        assert raised < 0.04 and 0.015 <= cleared - raised <= 0.07
        assert sum(b - a for a, b in hold_episodes(log) if b is not None) < 0.15

    scenario("delay 50 ms", 1.5, delay50, delay_ms=50, for_s=1.0)

    # 200 ms late: a ~185 ms hold, still under the 500 ms safe latch.
    def delay200(log: Log) -> None:
        raised, cleared = first_hold(log)
        assert raised < 0.04 and 0.15 <= cleared - raised <= 0.25

    scenario("delay 200 ms", 1.5, delay200, delay_ms=200, for_s=1.0)

    # Frozen frames (same seq re-sent at the rate) are stale although they keep arriving.
    def freeze(log: Log) -> None:
        raised, cleared = first_hold(log)
        assert raised < 0.04 and 0.25 <= cleared - raised <= 0.35

    scenario("freeze 0.3 s", 0.8, freeze, freeze_s=0.3)

    # Frozen for 1 s: vented and latched after 500 ms; stays latched when frames return,
    # until reset, which then holds the pose measured now.
    for attempt in range(1, ATTEMPTS + 1):
        if served.control.mode != "holding":
            rearm()
            time.sleep(0.5)
        t0 = bridge.inject(freeze_s=1.0)
        wait_for(lambda: served.control.mode == "safe", 1.5, "the safe state")
        t_safe = (time.monotonic_ns() - t0) * 1e-9
        time.sleep(1.2)
        log = served.faults_since(t0)
        report(f"freeze 1 s (attempt {attempt})", log)
        t_latch, text = latched(log)[0]
        print(f"freeze 1 s: safe {t_latch * 1e3:.0f} ms after injection (seen {t_safe * 1e3:.0f})")
        # Safe and vented, on every attempt.
        assert text.startswith("mocap stale")
        assert served.control.mode == "safe"
        assert served.control.last_command.pressure_pa == [0.0] * 8
        try:
            # Age counts from the last fresh frame, which arrived up to a frame period (5 ms)
            # before the injection: the latch comes 0.5 s after it, so ≥ 0.495 s after t0
            # (a bridge stall just before the injection moves that frame earlier: retried).
            assert 0.495 <= t_latch <= 0.65, t_latch
            break
        except AssertionError:
            if attempt == ATTEMPTS:
                raise
            time.sleep(1.0)
    rearm()
    assert served.control.faults == []


def _no_holds(log: Log) -> None:
    assert hold_episodes(log) == [], hold_episodes(log)


# --- the bridge dies -----------------------------------------------------------------------


_TOKEN_HOLDER = """
import sys, time, zenoh
config = zenoh.Config()
config.insert_json5("mode", '"peer"')
config.insert_json5("scouting/multicast/enabled", "false")
config.insert_json5("connect/endpoints", '["' + sys.argv[1] + '"]')
session = zenoh.open(config)
token = session.liveliness().declare_token(sys.argv[2])
print("ready", flush=True)
time.sleep(600)
"""


class TokenHolder:
    """A bare Zenoh process holding one liveliness token, connected to the server's endpoint,
    and the test's own liveliness subscriber to it: Zenoh's own time to see a killed process's
    token gone on this machine, at this moment (the baseline of the bridge-lost bound)."""

    def __init__(self, endpoint: str) -> None:
        self.key = f"{KEYS.prefix}/baseline/token"
        self.gone_ns: int | None = None
        self.session = open_session(ZenohSettings(connect=(endpoint,)))
        self._present = threading.Event()

        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.gone_ns = time.monotonic_ns()
            else:
                self._present.set()

        self.subscriber = self.session.liveliness().declare_subscriber(self.key, on_token)
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _TOKEN_HOLDER, endpoint, self.key],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout is not None and self.proc.stdout.readline() == "ready\n"
        assert self._present.wait(30), "the baseline token never appeared"

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self.subscriber.undeclare()
        self.session.close()


def test_killed_bridge_latches_and_pauses_the_task(served: Served) -> None:
    """SIGKILL the bridge during a task: 'valve bridge lost' latched within 300 ms beyond the
    time Zenoh itself takes here to see a killed process's token gone (a bare token holder
    killed at the same moment), the arm vented, the task paused (status running, progress
    says why); a new bridge and a reset resume it; then it is cancelled."""
    bridge = served.start_bridge()
    runner = served.runner
    runtime = served.runtime
    assert runner is not None and runtime is not None
    holder = TokenHolder(served.endpoint)
    try:
        task = served.call(lambda: runner.submit("trajectory", {"shape": "circle"}))
        wait_for(lambda: task.status == TaskStatus.running and "moving" in task.progress, 30, "run")
        time.sleep(0.3)
        t_kill = time.monotonic_ns()
        holder.proc.send_signal(signal.SIGKILL)
        bridge.proc.send_signal(signal.SIGKILL)
        bridge.proc.wait(5)
        wait_for(lambda: VALVES_LOST in served.control.faults, 5.0, "the valve-lost fault")
        wait_for(lambda: task.progress.startswith("paused"), 1.0, "the task to pause")
        t_paused = (time.monotonic_ns() - t_kill) * 1e-9
        wait_for(lambda: holder.gone_ns is not None, 5.0, "the baseline token gone")
        assert holder.gone_ns is not None
        zenoh_s = (holder.gone_ns - t_kill) * 1e-9
    finally:
        holder.close()
    time.sleep(0.8)
    log = served.faults_since(t_kill)
    report("bridge killed", log)
    lost = [t for t, text, raised in log if raised and text == VALVES_LOST]
    print(
        f"bridge killed: valves lost {lost[0] * 1e3:.0f} ms, task paused ≤ {t_paused * 1e3:.0f} "
        f"ms; a bare token's loss seen after {zenoh_s * 1e3:.0f} ms"
    )
    # ~15 ms on an idle machine; under load Zenoh's own threads are what is slow.
    assert lost and lost[0] <= 0.3 + zenoh_s
    assert served.control.mode == "safe"
    assert served.control.last_command.pressure_pa == [0.0] * 8
    assert task.status == TaskStatus.running
    assert task.progress == f"paused: {VALVES_LOST} (POST /api/reset resumes)"
    assert not served.call(runtime.reset)  # no bridge, no fresh mocap: refused

    new = Bridge(served.endpoint, served.tmp_path / "bridge-new.stderr")
    served.bridges.append(new)
    wait_for(lambda: served.call(lambda: runtime.rearm_blocker()) is None, 30, "fresh mocap")
    assert served.control.mode == "safe"  # the new bridge alone re-arms nothing
    wait_for(lambda: served.call(runtime.reset), 5.0, "re-arm")  # mocap may be late a moment
    wait_for(lambda: not task.progress.startswith("paused"), 2.0, "the task to resume")
    assert task.status == TaskStatus.running
    served.call(lambda: runner.cancel(task.id))
    wait_for(lambda: task.status == TaskStatus.cancelled, 5.0, "cancelled")


# --- the server dies -------------------------------------------------------------------------


class ServeProcess:
    """`sopra serve --no-sim` on fixed ports (so a restart uses the same ones)."""

    def __init__(self, ports: dict[str, int], data_dir: Path, log_path: Path) -> None:
        self.api = f"http://127.0.0.1:{ports['api']}"
        with log_path.open("ab") as log:
            self.proc = subprocess.Popen(
                [
                    *[sys.executable, "-m", "webapp.cli", "serve", "--no-sim"],
                    *["--robot", ROBOT, "--api-port", str(ports["api"])],
                    *["--viser-port", str(ports["viser"]), "--data-dir", str(data_dir)],
                    *["--zenoh-listen", f"tcp/127.0.0.1:{ports['zenoh']}"],
                ],
                cwd=REPO,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=log,
            )

    def state(self) -> dict[str, Any] | None:
        try:
            return httpx.get(f"{self.api}/api/state", timeout=2).json()
        except (httpx.HTTPError, ValueError):
            return None

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


def test_killed_server_vents_and_restart_holds(tmp_path: Path) -> None:
    """kill -9 of the server: the bridge's watchdog vents within 100 ms (+ 150 ms margin: its
    100 Hz valve state and a loaded machine). Restarted on the same ports, the server finds
    the bridge again, holds the measured pose and nothing moves; no task runs."""
    ports = {"api": free_port(), "viser": free_port(), "zenoh": free_port()}
    log_path = tmp_path / "serve.log"
    server = ServeProcess(ports, tmp_path / "data", log_path)
    bridge = Bridge(f"tcp/127.0.0.1:{ports['zenoh']}", tmp_path / "bridge.stderr")
    states: list[tuple[int, ValveState]] = []
    lock = threading.Lock()

    def on_state(sample: zenoh.Sample) -> None:
        state = decode_valve_state(sample.payload.to_bytes(), 8)
        with lock:
            states.append((time.monotonic_ns(), state))

    commands: list[int] = []

    def on_command(sample: zenoh.Sample) -> None:
        with lock:
            commands.append(time.monotonic_ns())

    restarted: ServeProcess | None = None
    try:
        bridge.connect()
        assert bridge.session is not None
        sub = bridge.session.declare_subscriber(KEYS.valves_state, on_state)
        cmd_sub = bridge.session.declare_subscriber(KEYS.valves_cmd, on_command)
        wait_for(
            lambda: (s := server.state()) and s["mode"] == "holding" and not s["faults"],
            90,
            "the server to hold",
            every=0.2,
        )

        def watching() -> bool:
            with lock:
                return bool(states) and bool(commands)

        # The test's subscriptions reach the bridge over its own link: beside two CPU hogs
        # no valve state had arrived 0.5 s after the server held, once. Wait as a client
        # would, then look at the newest state.
        wait_for(watching, 30, "valve states and commands at the test's session")
        time.sleep(0.2)
        with lock:
            assert states[-1][1].fault is None, states[-1]
        t_kill = time.monotonic_ns()
        server.proc.send_signal(signal.SIGKILL)
        server.proc.wait(5)

        def vented() -> int | None:
            with lock:
                return next(
                    (t for t, s in states if t > t_kill and s.fault == WATCHDOG_FAULT), None
                )

        t_vent = wait_for(vented, 2.0, "the bridge to vent")
        with lock:
            t_last = max(t for t in commands if t <= t_vent)
        delay, silence = (t_vent - t_kill) * 1e-9, (t_vent - t_last) * 1e-9
        print(
            f"\nserver killed: bridge reports '{WATCHDOG_FAULT}' after {delay * 1e3:.0f} ms, "
            f"{silence * 1e3:.0f} ms after the last command seen"
        )
        # The watchdog counts from the last command, which a stalled server may have sent
        # well before the kill; the bridge's own loop starves when the machine is loaded.
        assert 0.08 <= silence <= 0.25 and 0.0 < delay <= 0.25
        time.sleep(1.5)  # the arm sags to the vented pose
        with lock:
            assert max(states[-1][1].pressure_pa) < 100.0

        t_restart = time.monotonic()
        restarted = ServeProcess(ports, tmp_path / "data", log_path)
        first = wait_for(
            lambda: (s := restarted.state()) and s["mode"] != "safe" and s,
            90,
            "the restarted server to hold",
            every=0.1,
        )
        up = time.monotonic() - t_restart
        print(f"restart: holding {up:.1f} s after the restart (incl. Python start-up)")
        assert first["mode"] == "holding"
        with lock:
            n0 = len(states)
        time.sleep(0.3)
        s0 = restarted.state()
        time.sleep(1.5)
        s1 = restarted.state()
        assert s0 is not None and s1 is not None
        moved = math.dist(s0["tip_position_m"], s1["tip_position_m"])
        error = s1["tip_error_m"]
        print(f"restart: tip moved {moved * 1e3:.1f} mm in 1.5 s, tip error {error * 1e3:.1f} mm")
        assert s1["mode"] != "running"
        if s1["mode"] != "holding":  # a stall of this loaded machine latched it (vented, still)
            assert s1["mode"] == "safe" and all(LATCHED in f for f in s1["faults"]), s1
        assert moved < 0.005
        assert s1["tip_error_m"] < 0.01  # the target is the measured pose, not an old one
        tasks = httpx.get(f"{restarted.api}/api/tasks", timeout=5).json()
        items = tasks if isinstance(tasks, list) else tasks.get("tasks", [])
        assert not [t for t in items if t.get("status") in ("running", "queued")]
        with lock:
            assert all(s.fault is None for _, s in states[n0:])  # commands flow again
        sub.undeclare()
        cmd_sub.undeclare()
    finally:
        for proc in (restarted, server):
            if proc is not None:
                proc.stop()
        bridge.stop()
