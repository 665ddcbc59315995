"""Several robots on one lab network through `sopra router`: two `sopra serve` processes
(arm0, arm1, each with its simulated plant) joined by a router on loopback never cross on
the wire, and `sopra monitor` without --robot lists both. (The same across machines, in
network namespaces: tests/system/test_namespaces.py.)"""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import httpx
import numpy as np
import pytest
import zenoh
from sopra_test_support import REPO, ServeProcess, free_port

from hw.messages import decode_valve_command
from hw.session import ZenohSettings, open_session

ROBOTS = ("arm0", "arm1")


def start_router(log_path: Path, listen: str) -> subprocess.Popen[bytes]:
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "webapp.cli", "router", "--listen", listen],
            cwd=REPO,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    deadline = time.monotonic() + 30
    while "listening on" not in log_path.read_text():
        assert proc.poll() is None, log_path.read_text()
        assert time.monotonic() < deadline, "the router did not start"
        time.sleep(0.1)
    return proc


def tip(api: str) -> np.ndarray:
    return np.array(httpx.get(f"{api}/api/state", timeout=5).json()["tip_position_m"])


@pytest.mark.system
@pytest.mark.timeout(600)
def test_two_robots_on_one_router_never_cross(tmp_path: Path) -> None:
    """arm0 is sent to a target 6 cm away; arm1 holds. On the wire (a plain Zenoh
    subscriber on the router): each robot's valve commands come from one sender only (its
    seq strictly increases) and arm1's keep its holding pressures (their mean); arm1's tip
    does not move. Each server's `GET /api/robots` lists both; `sopra monitor --json`
    through the router lists both robots with their telemetry."""
    router_endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(tmp_path / "router.log", router_endpoint)
    servers: dict[str, ServeProcess] = {}
    commands: dict[str, list[tuple[int, list[float]]]] = defaultdict(list)
    lock = threading.Lock()
    session = None
    try:
        for robot in ROBOTS:
            servers[robot] = ServeProcess(
                tmp_path / robot,
                robot,
                tmp_path / f"{robot}.log",
                "--zenoh-connect",
                router_endpoint,
            )
        for server in servers.values():
            server.wait_live()
        # A client of the router: it gets what the router forwards, nothing straight from
        # the servers.
        session = open_session(ZenohSettings(mode="client", connect=(router_endpoint,)))

        def on_command(sample: zenoh.Sample) -> None:
            robot = str(sample.key_expr).split("/")[1]
            cmd = decode_valve_command(sample.payload.to_bytes(), 8)
            with lock:
                commands[robot].append((cmd.seq, list(cmd.pressure_pa)))

        sub = session.declare_subscriber("sopra/*/hw/valves/cmd", on_command)
        time.sleep(1.0)
        home = {robot: tip(s.api) for robot, s in servers.items()}
        with lock:
            before = {robot: len(c) for robot, c in commands.items()}
        target = np.array([0.03, 0.0, -0.31])  # reachable from the arm's rest, 6 cm up
        put = httpx.put(
            f"{servers['arm0'].api}/api/target", json={"position_m": target.tolist()}, timeout=10
        )
        assert put.status_code == 200, put.text
        deadline = time.monotonic() + 60
        while np.linalg.norm(tip(servers["arm0"].api) - target) > 0.005:
            assert time.monotonic() < deadline, "arm0 did not reach its target"
            time.sleep(0.2)
        time.sleep(1.0)
        assert np.linalg.norm(tip(servers["arm1"].api) - home["arm1"]) < 0.005
        sub.undeclare()
        with lock:
            seen = {robot: list(c) for robot, c in commands.items()}
        assert set(seen) == set(ROBOTS)
        for robot, stream in seen.items():
            seqs = [seq for seq, _ in stream]
            assert all(b > a for a, b in itertools.pairwise(seqs)), f"{robot}: two senders"
            assert len(stream) > 200

        # Holding, a controller's command jitters with the mocap noise (over 15 kPa peak to
        # peak on one channel here), so each robot's mean command over its last 150 (0.75 s)
        # is compared with its mean over the 150 before arm0 was sent.
        def moved_pa(robot: str) -> float:
            n = min(150, before[robot])
            assert n >= 50, f"{robot}: {before[robot]} commands in the first second"
            pressures = np.array([p for _, p in seen[robot]])
            was = pressures[before[robot] - n : before[robot]].mean(axis=0)
            return float(np.abs(pressures[-n:].mean(axis=0) - was).max())

        arm0_moved, arm1_moved = moved_pa("arm0"), moved_pa("arm1")
        print(
            f"\narm0's mean command moved by up to {arm0_moved / 1e3:.1f} kPa, arm1's by "
            f"{arm1_moved / 1e3:.2f} kPa"
        )
        assert arm0_moved > 5000.0 and arm1_moved < 0.5 * arm0_moved

        # Each server's GET /api/robots lists both, with how to reach the other's page.
        listed = httpx.get(f"{servers['arm0'].api}/api/robots", timeout=10).json()["robots"]
        by_robot = {r["robot"]: r for r in listed}
        assert set(ROBOTS) <= set(by_robot), listed
        assert by_robot["arm0"]["this"] and not by_robot["arm1"]["this"]
        assert by_robot["arm1"]["viewer_port"] == servers["arm1"].viser_port
        assert by_robot["arm1"]["api_port"] == servers["arm1"].api_port
        assert by_robot["arm1"]["hosts"] == ["127.0.0.1"] and by_robot["arm1"]["same_machine"]

        monitor = subprocess.run(
            [
                *[sys.executable, "-m", "webapp.cli", "monitor", "--zenoh-connect"],
                *[router_endpoint, "--json", "--seconds", "3"],
            ],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert monitor.returncode == 0, monitor.stderr
        last = json.loads(monitor.stdout.strip().splitlines()[-1])
        assert set(ROBOTS) <= set(last["robots"])
        for robot in ROBOTS:
            snap = last["robots"][robot]
            assert "server" in snap["alive"] and snap["telemetry"]["rate_hz"] > 5, snap
    finally:
        if session is not None:
            session.close()
        for server in servers.values():
            server.stop()
        router.terminate()
        router.wait(10)
