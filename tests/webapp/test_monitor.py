"""`sopra monitor` sees the bridge's frames and valve state, and the server's telemetry."""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

from sopra_test_support import resting_state

from hw.keys import Keys
from hw.link import Link
from hw.session import ZenohSettings

ROOT = Path(__file__).resolve().parents[2]
ROBOT = "montest"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_monitor_reports_rates_of_bridge_and_server() -> None:
    """With a bridge and a telemetry publisher up, the monitor's JSON lines show all three
    streams at their rates (the bridge reached directly by gossip, not forwarded)."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"

    async def scenario() -> dict:
        loop = asyncio.get_running_loop()
        link = Link(ZenohSettings(listen=(endpoint,)), Keys(ROBOT), 8, loop)
        link.start()
        bridge = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "webapp.cli",
                "bridge",
                "sim",
                "--robot",
                ROBOT,
                "--zenoh-connect",
                endpoint,
            ],
            cwd=ROOT,
            stderr=subprocess.DEVNULL,
        )
        monitor = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "webapp.cli",
            "monitor",
            "--robot",
            ROBOT,
            "--zenoh-connect",
            endpoint,
            "--seconds",
            "3",
            "--json",
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        try:
            # Published until the monitor ends: its start-up alone can take seconds on a
            # loaded machine, and its 3 s window starts after that.
            t0 = time.monotonic()
            while time.monotonic() - t0 < 90:  # under the 120 s cap
                link.publish_telemetry(resting_state(time.time_ns(), mode="holding"))
                await asyncio.sleep(0.02)
                if monitor.returncode is not None:
                    break
            out, err = await asyncio.wait_for(monitor.communicate(), 10)
            assert monitor.returncode == 0, err.decode()
            lines = out.decode().strip().splitlines()
            assert len(lines) >= 2  # one line per second, the last at --seconds
            doc = json.loads(lines[-1])
            assert list(doc["robots"]) == [ROBOT]
            return doc["robots"][ROBOT]
        finally:
            bridge.terminate()
            bridge.wait(5)
            link.close()

    snap = asyncio.run(scenario())
    assert 150 < snap["mocap"]["rate_hz"] < 250, snap["mocap"]
    assert 70 < snap["valves"]["rate_hz"] < 130, snap["valves"]
    assert snap["telemetry"]["rate_hz"] > 20 and snap["telemetry"]["mode"] == "holding"
    assert {"tip", "stage", "object"} <= set(snap["mocap"]["bodies"])
