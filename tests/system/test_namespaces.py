"""Three machines made of network namespaces this test creates (veth pairs, addresses in
10.213.0.0/16 inside them only): A runs `sopra serve` with its simulated plant and an
operator token, B runs `sopra router`, C runs `sopra monitor --json` and a plain Zenoh
subscriber. A and C reach each other only through B (B forwards IP for the REST call; Zenoh
goes through the router). Skipped, with the reason, where namespaces cannot be made."""

from __future__ import annotations

import json
import subprocess
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from sopra_test_support import REPO

from webapp.bench.netns import A_IP, B_A_IP, B_C_IP, Namespaces, unavailable
from webapp.core.bridges import stop_children

TOKEN = "lab-network-test-token"
ROUTER = f"tcp/{B_A_IP}:7447"


class Lab(Namespaces):
    """The namespaces, with their processes' output in files."""

    def popen_logged(self, n: str, args: list[str], log: Path) -> subprocess.Popen[bytes]:
        with log.open("wb") as out:
            return self.popen(n, args, out, cwd=REPO)

    def run(self, n: str, args: list[str], timeout_s: float) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            self.command(n, args), cwd=REPO, capture_output=True, text=True, timeout=timeout_s
        )


@pytest.fixture
def lab() -> Iterator[Lab]:
    reason = unavailable()
    if reason is not None:
        pytest.skip(reason)
    with Lab() as lab:
        yield lab


def wait_for_line(log: Path, text: str, proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while text not in log.read_text(errors="replace"):
        assert proc.poll() is None, log.read_text(errors="replace")[-3000:]
        assert time.monotonic() < deadline, f"no {text!r} in {log.name} in {timeout_s} s"
        time.sleep(0.2)


# Inside C: REST against A's API (a token-less command is refused, the state is readable
# without it, the tokened target moves the tip), printed as one JSON document.
REST_FROM_C = textwrap.dedent(
    f"""
    import json, sys, time
    import httpx
    api = "http://{A_IP}:{{port}}"
    out = {{}}
    state = httpx.get(api + "/api/state", timeout=10).json()
    home = state["tip_position_m"]
    target = [0.03, 0.0, -0.31]  # reachable from the arm's rest
    out["viewer_page"] = httpx.get("http://{A_IP}:8080/", timeout=10).status_code
    out["without_token"] = httpx.put(api + "/api/target", json={{"position_m": target}},
                                     timeout=10).status_code
    out["with_token"] = httpx.put(api + "/api/target", json={{"position_m": target}},
                                  headers={{"Authorization": "Bearer {TOKEN}"}},
                                  timeout=10).status_code
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        tip = httpx.get(api + "/api/state", timeout=10).json()["tip_position_m"]
        if sum((a - b) ** 2 for a, b in zip(tip, target)) ** 0.5 < 0.005:
            break
        time.sleep(0.2)
    out["home"], out["target"], out["tip"] = home, target, tip
    print(json.dumps(out))
    """
)

# Inside C: a plain Zenoh subscriber on arm0's telemetry through the router, for 3 s (a
# client: a peer behind a router gets only what reaches it directly).
SUBSCRIBER_IN_C = textwrap.dedent(
    f"""
    import json, time, zenoh
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps(["tcp/{B_C_IP}:7447"]))
    config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("scouting/multicast/enabled", "false")
    got = []
    with zenoh.open(config) as session:
        sub = session.declare_subscriber("sopra/arm0/telemetry/state",
                                         lambda s: got.append(time.monotonic()))
        time.sleep(3.0)
    print(json.dumps({{"samples": len(got)}}))
    """
)


@pytest.mark.system
@pytest.mark.timeout(600)
def test_a_lab_of_three_machines_through_the_router(lab: Lab, tmp_path: Path) -> None:
    router = lab.popen_logged(
        "B", ["-m", "webapp.cli", "router", "--listen", "tcp/0.0.0.0:7447"], tmp_path / "router.log"
    )
    serve = lab.popen_logged(
        "A",
        [
            *["-m", "webapp.cli", "serve", "--robot", "arm0", "--host", A_IP, "--token", TOKEN],
            *["--api-port", "8000", "--viser-port", "8080", "--zenoh-connect", ROUTER],
            *["--data-dir", str(tmp_path / "data")],
        ],
        tmp_path / "serve.log",
    )
    try:
        wait_for_line(tmp_path / "router.log", "listening on", router, 30)
        wait_for_line(tmp_path / "serve.log", "Ctrl-C stops everything", serve, 120)
        monitor = lab.run(
            "C",
            [
                *["-m", "webapp.cli", "monitor", "--zenoh-connect", f"tcp/{B_C_IP}:7447"],
                *["--json", "--seconds", "4"],
            ],
            60,
        )
        assert monitor.returncode == 0, monitor.stderr
        lines = [json.loads(line) for line in monitor.stdout.strip().splitlines()]
        assert len(lines) >= 3  # one state per line
        arm0 = lines[-1]["robots"]["arm0"]
        print(
            f"\nmonitor in C: arm0 telemetry {arm0['telemetry']['rate_hz']:.0f} Hz "
            "through the router"
        )
        assert arm0["telemetry"]["rate_hz"] > 5 and "server" in arm0["alive"]

        subscriber = lab.run("C", ["-c", SUBSCRIBER_IN_C], 60)
        assert subscriber.returncode == 0, subscriber.stderr
        assert json.loads(subscriber.stdout)["samples"] > 15  # telemetry at ≥ 10 Hz for 3 s

        rest = lab.run("C", ["-c", REST_FROM_C.replace("{port}", "8000")], 120)
        assert rest.returncode == 0, rest.stderr
        result = json.loads(rest.stdout)
        assert result["viewer_page"] == 200  # the 3D view's page, from the other machine
        assert result["without_token"] == 401 and result["with_token"] == 200, result
        assert (
            sum((a - b) ** 2 for a, b in zip(result["tip"], result["target"], strict=True)) ** 0.5
            < 0.005
        )
    finally:
        stop_children([router, serve])


@pytest.mark.system
@pytest.mark.timeout(600)
def test_bridges_on_another_machine_find_the_server_through_the_router(
    lab: Lab, tmp_path: Path
) -> None:
    """The README's layout: the bridges' machine (C, here the simulated plant) and the
    control PC (A, `sopra serve --bridges none` listening on its address) both connect to
    the router (B) only; the bridges find the server through it and the arm comes alive."""
    router = lab.popen_logged(
        "B", ["-m", "webapp.cli", "router", "--listen", "tcp/0.0.0.0:7447"], tmp_path / "router.log"
    )
    serve = bridge = None
    try:
        wait_for_line(tmp_path / "router.log", "listening on", router, 30)
        serve = lab.popen_logged(
            "A",
            [
                *["-m", "webapp.cli", "serve", "--robot", "arm0", "--bridges", "none"],
                *["--host", A_IP, "--token", TOKEN, "--zenoh-listen", "tcp/0.0.0.0:7447"],
                *["--zenoh-connect", ROUTER, "--data-dir", str(tmp_path / "data")],
            ],
            tmp_path / "serve.log",
        )
        bridge = lab.popen_logged(
            "C",
            [
                "-m",
                "webapp.cli",
                "bridge",
                "sim",
                "--robot",
                "arm0",
                "--zenoh-connect",
                f"tcp/{B_C_IP}:7447",
            ],
            tmp_path / "bridge.log",
        )
        wait_for_line(tmp_path / "serve.log", "Ctrl-C stops everything", serve, 120)
        probe = (
            "import httpx, time\n"
            f"api = 'http://{A_IP}:8000/api/health'\n"
            "deadline = time.monotonic() + 60\n"
            "while time.monotonic() < deadline:\n"
            "    h = httpx.get(api, timeout=5).json()\n"
            "    if h['valves_alive'] and h['mocap_alive'] and h['mode'] == 'holding': break\n"
            "    time.sleep(0.3)\n"
            "print(h)\n"
        )
        health = lab.run("C", ["-c", probe], 120)
        assert health.returncode == 0, health.stderr
        assert "'mode': 'holding'" in health.stdout and "'missing_bridges': []" in health.stdout
    finally:
        stop_children([p for p in (router, serve, bridge) if p is not None])
