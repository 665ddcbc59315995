"""The real-hardware chain on one machine: `sopra serve --bridges emulate` runs the hardware
emulator (Modbus TCP terminal, QTM RT server, simulated plant) and the real bridges
(`sopra bridge festo`, `sopra bridge qualisys`, their real client libraries); tracking and
pick-and-place go through serve → festo bridge → Modbus → plant → QTM RT → qualisys bridge →
serve. The emulator's mount stands off the capture origin and turned, so everything the
server shows is taken relative to the mount."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from sopra_test_support import REPO, free_port, process_running, wait_for

from control.description import DEFAULT_DESCRIPTION_PATH
from hw.festo.bridge import WATCHDOG_FAULT
from hw.qualisys.config import load_qualisys_settings
from webapp.core.control_loop import VALVE_BRIDGE_SAYS

ROOT = Path(__file__).resolve().parents[2]
ROBOT = "hwchain"
SCENE_BODIES = ("object", "tape_roll_1", "tape_roll_2", "table")
VENTED = VALVE_BRIDGE_SAYS + WATCHDOG_FAULT
ATTEMPTS = 3
"""Pick-and-place runs at most, while the bridge's watchdog vented the one before."""


def tracked_objects_config(tmp: Path) -> Path:
    """The default description with the scene objects tracked by (emulated) QTM too."""
    path = tmp / "sopra-tracked-objects.toml"
    text = DEFAULT_DESCRIPTION_PATH.read_text().rstrip()
    assert text.splitlines()[-1].startswith('"'), "[bridge.qualisys.bodies] is no longer last"
    path.write_text(text + "\n" + "".join(f'"{n}" = "{n}"\n' for n in SCENE_BODIES))
    assert set(SCENE_BODIES) <= set(load_qualisys_settings(path).bodies.values())
    return path


class Chain:
    def __init__(self, proc: subprocess.Popen[str], api: str, log: Path) -> None:
        self.proc, self.api, self.log = proc, api, log
        self.http = httpx.Client(base_url=api, timeout=10)

    def health(self) -> dict:
        return self.http.get("/api/health").json()

    def object_m(self) -> np.ndarray:
        """Where the emulated QTM sees the object [m]."""
        objects = {o["name"]: o for o in self.http.get("/api/scene").json()["objects"]}
        return np.array(objects["object"]["position_m"])

    def pick_place(self, pick_m: np.ndarray, place_m: np.ndarray) -> dict:
        """A pick-and-place posted over REST, waited for; its final status."""
        spec = {"kind": "pick_place", "pick_m": pick_m.tolist(), "place_m": place_m.tolist()}
        r = self.http.post("/api/tasks", json=spec)
        assert r.status_code == 202, r.text
        url = r.json()["url"]
        status: dict = {}

        def finished() -> bool:
            nonlocal status
            status = self.http.get(url).json()
            return status["status"] not in ("queued", "running")

        wait_for(finished, 180.0, "the pick-and-place task to finish")
        return status

    def vents_since(self, t_ns: int) -> list[str]:
        """The valve bridge's vents (its watchdog's fault events) since `t_ns` (wall clock)."""
        events = self.http.get("/api/telemetry/events", params={"limit": 200}).json()["events"]
        return [
            e["detail"]
            for e in events
            if e["t_ns"] >= t_ns and e["kind"] == "fault" and e["detail"].startswith(VENTED)
        ]


@pytest.fixture(scope="module")
def chain(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Chain]:
    tmp = tmp_path_factory.mktemp("chain")
    api_port = free_port()
    log = tmp / "serve.log"
    cmd = [sys.executable, "-m", "webapp.cli", "serve", "--bridges", "emulate"]
    cmd += ["--robot", ROBOT, "--api-port", str(api_port), "--viser-port", str(free_port())]
    cmd += ["--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--data-dir", str(tmp / "data")]
    cmd += ["--config", str(tracked_objects_config(tmp))]
    with log.open("w") as out:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, text=True)
    served = Chain(proc, f"http://127.0.0.1:{api_port}", log)

    def holding() -> bool:
        assert proc.poll() is None, log.read_text()
        try:
            health = served.health()
        except httpx.HTTPError:
            return False
        return health["missing_bridges"] == [] and health["mode"] in ("holding", "running")

    try:
        wait_for(holding, 90.0, f"the arm held through the emulated hardware ({log})")
        yield served
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _children() -> dict[str, bool]:
    """Which of the server's bridge children run (by their command line)."""
    found = {}
    for kind in ("emulate", "festo", "qualisys"):
        pids = subprocess.run(
            ["pgrep", "-f", f"bridge {kind} --robot {ROBOT}"], capture_output=True, text=True
        ).stdout.split()
        found[kind] = any(process_running(int(pid)) for pid in pids)
    return found


def test_the_chain_runs_the_emulator_and_both_real_bridges(chain: Chain) -> None:
    """--bridges emulate starts three children; the server sees a valve and a mocap bridge."""
    assert _children() == {"emulate": True, "festo": True, "qualisys": True}
    health = chain.health()
    assert health["valves_alive"] and health["mocap_alive"]
    log = chain.log.read_text()
    assert "sopra bridge festo: terminal answering: alive token declared" in log
    assert "sopra bridge qualisys: streaming from QTM" in log


def test_poses_are_in_the_mount_frame(chain: Chain) -> None:
    """The emulator's mount stands at (0.8, −0.5, 1.6) m turned 30°; the server still shows
    the hanging arm's tip straight below the mount and the objects where the scene puts them."""
    state = chain.http.get("/api/state").json()
    x, y, z = state["tip_position_m"]
    assert math.hypot(x, y) < 0.03 and -0.40 < z < -0.25, state["tip_position_m"]
    objects = {o["name"]: o for o in chain.http.get("/api/scene").json()["objects"]}
    assert objects["table"]["position_m"][2] == pytest.approx(-0.395, abs=0.005)
    assert np.allclose(objects["tape_roll_1"]["position_m"][:2], [-0.06, 0.06], atol=0.005)


def test_rest_pick_and_place_through_the_hardware_chain(chain: Chain) -> None:
    """A pick-and-place posted over REST lands the object within 2 cm of the place point, as
    the emulated QTM sees it. A run that failed while the Festo bridge's watchdog vented the
    arm (the machine stalled for 100 ms) is repeated, at most `ATTEMPTS` runs in all."""
    place = chain.object_m() + np.array([-0.05, 0.04, 0.0])
    for attempt in range(1, ATTEMPTS + 1):
        status = chain.pick_place(chain.object_m(), place)
        vents = chain.vents_since(status["created_ns"])
        if status["status"] == "succeeded" or not vents:
            break
        # A stall of the machine longer than the bridge's watchdog (100 ms without a
        # command) vented the arm and dropped the object: what the bridge is for, and
        # not what this test is about. The object is picked again from where it fell.
        print(f"attempt {attempt}: {status['error']}; the bridge vented: {vents}")
        assert chain.http.put("/api/gripper", json={"closed": False}).status_code == 200
        time.sleep(1.0)  # whatever it still held is let go and lies still before the next run
    assert status["status"] == "succeeded", status

    def placed() -> bool:
        objects = {o["name"]: o for o in chain.http.get("/api/scene").json()["objects"]}
        return math.dist(objects["object"]["position_m"][:2], place[:2]) < 0.02

    wait_for(placed, 5.0, f"the object within 2 cm of {place}")


def test_a_lost_mocap_bridge_is_named(chain: Chain) -> None:
    """kill -9 of the Qualisys bridge: health lists "mocap" as missing and faults name it."""
    done = subprocess.run(["pkill", "-9", "-f", f"bridge qualisys --robot {ROBOT}"], check=False)
    assert done.returncode == 0

    def named() -> bool:
        health = chain.health()
        return health["missing_bridges"] == ["mocap"] and any(
            "mocap bridge not connected" in f for f in health["faults"]
        )

    wait_for(named, 10.0, "the missing mocap bridge in /api/health")


def test_sigterm_stops_the_server_and_every_child(chain: Chain) -> None:
    """SIGTERM: the server exits 0 and none of its bridge children is left."""
    chain.proc.send_signal(signal.SIGTERM)
    assert chain.proc.wait(30) == 0
    wait_for(lambda: not any(_children().values()), 10.0, "the children to end")


@pytest.mark.slow
@pytest.mark.timeout(900)  # 2 × 48 s of trajectories in real time, and their start-ups
def test_tracking_through_the_hardware_is_within_1_5x_of_zenoh() -> None:
    """Helix, circle and line through the real bridges track within 1.5× the mean tip error of
    the same runs through `sopra bridge sim` (SIMULATION, default mismatch and noise). Each
    runs as `sopra experiment tracking` runs for a user: its own process, whose loop and
    Zenoh threads get the scheduling `sopra serve`'s do."""
    shapes = ["helix", "circle", "line"]
    results = {}
    for path in ("zenoh", "hardware"):
        done = subprocess.run(
            [
                *[sys.executable, "-m", "webapp.cli", "experiment", "tracking"],
                *[f"--through-{path}", "--no-locked", "--json"],
            ],
            capture_output=True,
            text=True,
            timeout=420,
            cwd=REPO,
        )
        assert done.returncode == 0, done.stderr[-3000:]
        results[path] = json.loads(done.stdout)
    for name in shapes:
        zenoh, hardware = (results[p][name]["mean_tip_error_m"] for p in ("zenoh", "hardware"))
        print(
            f"{name}: through Zenoh {zenoh * 100:.2f} cm, through the hardware "
            f"{hardware * 100:.2f} cm (×{hardware / zenoh:.2f})"
        )
        assert results["hardware"][name]["samples"] > 100
        assert hardware <= 1.5 * zenoh, (name, zenoh, hardware)
