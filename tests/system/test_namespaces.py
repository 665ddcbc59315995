"""Three machines made of network namespaces this test creates (veth pairs, addresses in
10.213.0.0/16 inside them only): A runs `sopra serve` with its simulated plant and an
operator token, B runs `sopra router`, C runs `sopra monitor --json` and a plain Zenoh
subscriber. A and C reach each other only through B (B forwards IP for the REST call; Zenoh
goes through the router). Skipped, with the reason, where namespaces cannot be made."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from sopra_test_support import REPO

TOKEN = "lab-network-test-token"
A_IP, B_A_IP, C_IP, B_C_IP = "10.213.1.1", "10.213.1.2", "10.213.2.1", "10.213.2.2"
ROUTER = f"tcp/{B_A_IP}:7447"


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=30)


class Namespaces:
    """A, B, C: A ─veth─ B ─veth─ C, B forwarding IPv4."""

    def __init__(self) -> None:
        tag = uuid.uuid4().hex[:6]
        self.names = {n: f"sopra{n}{tag}" for n in "ABC"}
        self.created: list[str] = []

    def ns(self, n: str) -> str:
        return self.names[n]

    def up(self) -> None:
        a, b, c = (self.names[n] for n in "ABC")
        for name in (a, b, c):
            _ip("netns", "add", name)
            self.created.append(name)
            _ip("-n", name, "link", "set", "lo", "up")
        tag = a[-6:]
        for left, right, left_ip, right_ip in ((a, b, A_IP, B_A_IP), (c, b, C_IP, B_C_IP)):
            l_if, r_if = f"v{left[5]}{tag}", f"v{left[5]}b{tag}"
            _ip("link", "add", l_if, "type", "veth", "peer", "name", r_if)
            _ip("link", "set", l_if, "netns", left)
            _ip("link", "set", r_if, "netns", right)
            _ip("-n", left, "addr", "add", f"{left_ip}/24", "dev", l_if)
            _ip("-n", right, "addr", "add", f"{right_ip}/24", "dev", r_if)
            _ip("-n", left, "link", "set", l_if, "up")
            _ip("-n", right, "link", "set", r_if, "up")
            _ip("-n", left, "route", "add", "default", "via", right_ip)
        subprocess.run(
            ["ip", "netns", "exec", b, "sysctl", "-qw", "net.ipv4.ip_forward=1"],
            check=True,
            timeout=30,
        )

    def down(self) -> None:
        for name in reversed(self.created):  # deleting a namespace deletes its veth ends
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=30)

    def popen(self, n: str, args: list[str], log: Path) -> subprocess.Popen[bytes]:
        with log.open("wb") as out:
            return subprocess.Popen(
                ["ip", "netns", "exec", self.names[n], sys.executable, *args],
                cwd=REPO,
                stdout=out,
                stderr=subprocess.STDOUT,
            )

    def run(self, n: str, args: list[str], timeout_s: float) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            ["ip", "netns", "exec", self.names[n], sys.executable, *args],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )


def namespaces_unavailable() -> str | None:
    """Why this machine cannot make the namespaces, or None."""
    if not sys.platform.startswith("linux"):
        return "network namespaces are Linux's"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    probe = f"sopraprobe{os.getpid()}"
    done = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if done.returncode != 0:
        return f"cannot create a network namespace here: {done.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


@pytest.fixture
def lab() -> Iterator[Namespaces]:
    reason = namespaces_unavailable()
    if reason is not None:
        pytest.skip(reason)
    lab = Namespaces()
    try:
        lab.up()
        yield lab
    finally:
        lab.down()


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
    target = [home[0] + 0.03, home[1], home[2]]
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

# Inside C: a plain Zenoh subscriber on arm0's telemetry through the router, for 3 s.
SUBSCRIBER_IN_C = textwrap.dedent(
    f"""
    import json, time, zenoh
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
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
def test_a_lab_of_three_machines_through_the_router(lab: Namespaces, tmp_path: Path) -> None:
    router = lab.popen(
        "B", ["-m", "webapp.cli", "router", "--listen", "tcp/0.0.0.0:7447"], tmp_path / "router.log"
    )
    serve = lab.popen(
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
        assert result["without_token"] == 401 and result["with_token"] == 200, result
        assert (
            sum((a - b) ** 2 for a, b in zip(result["tip"], result["target"], strict=True)) ** 0.5
            < 0.005
        )
    finally:
        for proc in (serve, router):
            proc.terminate()
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
