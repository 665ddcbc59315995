"""`sopra serve` as a user runs it: a subprocess with its simulated plant, a real browser
loading the 3D view, and a pick-and-place scripted over REST."""

from __future__ import annotations

import io
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from headless_chromium import CHROMIUM, NO_CHROMIUM, HeadlessChromium
from sopra_test_support import ServeProcess, process_running, wait_for

ROOT = Path(__file__).resolve().parents[2]
SCENE_WAIT_S = 400.0
"""How long the browser test waits for the scene to show [s]."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


class Served:
    def __init__(self, proc: subprocess.Popen[str], api: str, viewer: str, ports: list[int]):
        self.proc, self.api, self.viewer, self.ports = proc, api, viewer, ports


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    api_port, viser_port, zenoh_port = _free_port(), _free_port(), _free_port()
    data = tmp_path_factory.mktemp("data")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "webapp.cli",
            "serve",
            "--robot",
            "systest",
            "--api-port",
            str(api_port),
            "--viser-port",
            str(viser_port),
            "--zenoh-listen",
            f"tcp/127.0.0.1:{zenoh_port}",
            "--data-dir",
            str(data),
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    api = f"http://127.0.0.1:{api_port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            if proc.poll() is not None:
                raise AssertionError(
                    f"sopra serve exited: {proc.stdout.read() if proc.stdout else ''}"
                )
            try:
                health = httpx.get(f"{api}/api/health", timeout=2).json()
                if health.get("mocap_alive") and health.get("mode") in ("holding", "running"):
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise AssertionError("sopra serve did not come up with a live arm in 60 s")
            time.sleep(0.3)
        yield Served(proc, api, f"http://127.0.0.1:{viser_port}/", [api_port, viser_port])
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@pytest.mark.browser
@pytest.mark.timeout(700)  # a starved machine's software GL may take minutes to draw
@pytest.mark.skipif(CHROMIUM is None, reason=NO_CHROMIUM)
def test_headless_chromium_renders_the_viewer(served: Served, tmp_path: Path) -> None:
    """The 3D view loads in headless Chromium and its screenshot is not blank."""
    from PIL import Image

    # The 3D view left of the panel and below the software-GL notice, where the camera
    # frames the arm on its table. Drawn, it had ~5 000 colours and std ~63 here; before the
    # scene came (the panel alone) 143 and 3.9; while viser faded it in (~30 s beside two CPU
    # hogs) 2 500 and 27. Screenshots are taken until the scene shows, for as long as a user
    # would wait at a page on a starved machine.
    with HeadlessChromium(served.viewer) as browser:
        deadline = time.monotonic() + SCENE_WAIT_S
        shots = 0
        while True:
            png = browser.screenshot_png()
            shots += 1
            image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=float)
            h, w, _ = image.shape
            view = image[h // 4 : h * 9 // 10, w // 4 : w * 18 // 25]
            colours = len(np.unique(view.reshape(-1, 3).astype(int), axis=0))
            std = float(view.std())
            if (colours > 1000 and std > 40.0) or time.monotonic() > deadline:
                break
            time.sleep(1.0)
    (tmp_path / "viewer.png").write_bytes(png)
    print(f"\nviewer screenshot {shots}: the 3D view has {colours} colours, std {std:.1f}")
    assert colours > 1000, f"{colours} colours after {SCENE_WAIT_S} s: the 3D view looks blank"
    assert std > 40.0, f"contrast {std:.1f} after {SCENE_WAIT_S} s: the scene looks empty"


@pytest.mark.timeout(400)  # idle ~15 s; a starved machine runs the motion slower
def test_rest_pick_and_place_moves_the_object(served: Served) -> None:
    """A pick-and-place posted over REST succeeds and the object ends at the place point."""
    client = httpx.Client(base_url=served.api, timeout=10)
    objects = {o["name"]: o for o in client.get("/api/scene").json()["objects"]}
    start = np.array(objects["object"]["position_m"])
    place = start + np.array([-0.05, 0.04, 0.0])
    response = client.post(
        "/api/tasks",
        json={"kind": "pick_place", "pick_m": start.tolist(), "place_m": place.tolist()},
    )
    assert response.status_code == 202, response.text
    task_id = response.json()["id"]
    deadline = time.monotonic() + 300
    status = {}
    while time.monotonic() < deadline:
        status = client.get(f"/api/tasks/{task_id}").json()
        if status["status"] not in ("queued", "running"):
            break
        time.sleep(0.5)
    assert status.get("status") == "succeeded", status
    time.sleep(0.5)
    objects = {o["name"]: o for o in client.get("/api/scene").json()["objects"]}
    end = np.array(objects["object"]["position_m"])
    assert math.dist(end[:2], place[:2]) < 0.02, f"object at {end}, wanted {place}"


def test_sigterm_stops_everything_and_frees_the_ports(served: Served) -> None:
    """SIGTERM ends the server (and its simulated bridge) within a few seconds; ports free."""
    served.proc.send_signal(signal.SIGTERM)
    served.proc.wait(10)
    assert served.proc.returncode == 0
    time.sleep(0.5)
    for port in served.ports:
        assert _port_free(port), f"port {port} still bound"
    leftover = subprocess.run(
        ["pgrep", "-f", "bridge sim --robot systest"], capture_output=True, text=True
    )
    assert leftover.stdout.strip() == "", "the simulated bridge child is still running"


def test_busy_api_port_is_one_clear_error() -> None:
    """A port already in use: exit 1 with one line that names it and the flag to change."""
    with socket.socket() as blocker:
        blocker.bind(("127.0.0.1", 0))
        blocker.listen()
        busy = blocker.getsockname()[1]
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "webapp.cli",
                "serve",
                "--api-port",
                str(busy),
                "--viser-port",
                str(_free_port()),
                "--zenoh-listen",
                f"tcp/127.0.0.1:{_free_port()}",
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert f"127.0.0.1:{busy}" in lines[0] and "--api-port" in lines[0]


def _children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(c) for c in path.read_text().split()] if path.exists() else []


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_kill9_of_the_server_ends_its_simulator_too() -> None:
    """After kill -9 of `sopra serve` its `sopra bridge sim` child does not live on (an
    orphaned simulator would keep publishing mocap beside the next server's)."""
    ports = [_free_port() for _ in range(3)]
    proc = subprocess.Popen(
        [
            *[sys.executable, "-m", "webapp.cli", "serve", "--robot", "orphantest"],
            *["--api-port", str(ports[0]), "--viser-port", str(ports[1])],
            *["--zenoh-listen", f"tcp/127.0.0.1:{ports[2]}"],
            *["--data-dir", tempfile.mkdtemp()],
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    bridge = None
    try:
        deadline = time.monotonic() + 60
        while not (kids := _children(proc.pid)):
            assert proc.poll() is None and time.monotonic() < deadline, "no simulator started"
            time.sleep(0.1)
        bridge = kids[0]
        time.sleep(1.0)  # the simulator is past its start-up
        assert process_running(bridge)
        proc.kill()
        proc.wait(10)
        deadline = time.monotonic() + 5.0
        while process_running(bridge) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not process_running(bridge), "the simulator lives on after its server was killed"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if bridge is not None and process_running(bridge):
            os.kill(bridge, signal.SIGKILL)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc for the child")
@pytest.mark.timeout(400)
def test_a_simulator_that_dies_is_started_again_and_the_arm_stays_vented_until_reset(
    tmp_path: Path,
) -> None:
    """kill -9 of `sopra serve`'s simulator: the server starts another, says so in its event
    log and on its console, keeps every channel vented while the valve bridge's loss is
    latched, and holds the arm again after POST /api/reset."""
    served = ServeProcess(tmp_path / "data", "restarttest", tmp_path / "serve.log")
    client = httpx.Client(base_url=served.api, timeout=10)
    try:
        served.wait_live()
        (first,) = _children(served.proc.pid)
        os.kill(first, signal.SIGKILL)

        def restarted() -> list[str]:
            events = client.get("/api/telemetry/events").json()["events"]
            return [e["detail"] for e in events if "started it again" in e["detail"]]

        (line,) = wait_for(restarted, 60, "the simulator's restart in the event log", 0.5)
        (second,) = _children(served.proc.pid)
        assert second != first
        assert line == (
            f"sopra bridge sim exited (code -9); started it again (restart 1, pid {second})"
        )
        assert f"sopra serve: {line}" in served.output()

        def vented_with_mocap() -> dict[str, object] | None:
            state = client.get("/api/state").json()
            health = client.get("/api/health").json()
            return state if health["mocap_alive"] and not health["missing_bridges"] else None

        state = wait_for(vented_with_mocap, 120, "the new simulator's mocap and valves", 0.5)
        assert state["mode"] == "safe"
        assert any(f.startswith("valve bridge lost") for f in state["faults"])
        assert state["pressure_pa"] and all(p == 0.0 for p in state["pressure_pa"])
        assert client.post("/api/reset").status_code == 200
        served.wait_live(60)
        assert client.get("/api/state").json()["mode"] == "holding"
    finally:
        client.close()
        served.stop()


def _cpus(tid_path: str) -> set[int]:
    return os.sched_getaffinity(int(tid_path.rsplit("/", 1)[-1]))


@pytest.mark.skipif(
    len(os.sched_getaffinity(0)) < 2 or not os.access("/dev/cpu_dma_latency", os.W_OK),
    reason="--isolate-cpu needs two CPUs and root",
)
@pytest.mark.timeout(300)
def test_isolate_cpu_gives_the_loop_a_cpu_of_its_own(tmp_path: Path) -> None:
    """`sopra serve --isolate-cpu N`: the control thread runs on CPU N alone and says so in
    `GET /api/state`; every other thread of the server, and its simulator, keeps off N; the
    arm is held as without it."""
    cpu = max(os.sched_getaffinity(0))
    others = os.sched_getaffinity(0) - {cpu}
    served = ServeProcess(
        tmp_path / "data", "isolatetest", tmp_path / "serve.log", "--isolate-cpu", str(cpu)
    )
    try:
        served.wait_live()
        loop = httpx.get(f"{served.api}/api/state", timeout=10).json()["loop"]
        assert loop["scheduling"].endswith(f"on CPU {cpu} alone, idle CPUs kept polling"), loop
        assert f"the control loop runs on CPU {cpu} alone" in served.output()
        tasks = [
            f"/proc/{served.proc.pid}/task/{t}" for t in os.listdir(f"/proc/{served.proc.pid}/task")
        ]
        masks = {t: _cpus(t) for t in tasks}
        assert list(masks.values()).count({cpu}) == 1, masks  # the control thread
        assert all(m == others for m in masks.values() if m != {cpu}), masks
        (sim,) = _children(served.proc.pid)
        assert all(_cpus(t) == others for t in os.listdir(f"/proc/{sim}/task")), sim
    finally:
        served.stop()
