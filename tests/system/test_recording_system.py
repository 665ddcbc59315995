"""Nothing lost: `sopra serve --data-dir` records commands, valve commands and mocap frames
to MCAP and stores tasks in SQLite; after `kill -9` the last recording reads up to about the
last second, and the restarted server lists the running task as interrupted and holds."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np

from webapp.core.recording import read_recording, recording_files

ROOT = Path(__file__).resolve().parents[2]
CLIENT = {"X-Sopra-Client": "systest"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


class Server:
    """`sopra serve` on fresh ports; `kill9()` kills it and its simulated plant at once."""

    def __init__(self, data_dir: Path) -> None:
        self.api_port = _free_port()
        cmd = [sys.executable, "-m", "webapp.cli", "serve", "--robot", "rectest"]
        cmd += ["--api-port", str(self.api_port), "--viser-port", str(_free_port())]
        cmd += ["--zenoh-listen", f"tcp/127.0.0.1:{_free_port()}", "--data-dir", str(data_dir)]
        self.proc = subprocess.Popen(
            cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        self.api = f"http://127.0.0.1:{self.api_port}"
        self.client = httpx.Client(base_url=self.api, timeout=10, headers=CLIENT)

    def wait_live(self, timeout_s: float = 90.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, "sopra serve exited"
            try:
                health = self.client.get("/api/health").json()
                if health.get("mocap_alive") and health.get("mode") in ("holding", "running"):
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.3)
        raise AssertionError(f"sopra serve did not come up with a live arm in {timeout_s} s")

    def kill9(self) -> int:
        """SIGKILL the server and its children; the wall time of the kill [ns]."""
        children = _children(self.proc.pid)
        killed_ns = time.time_ns()
        self.proc.send_signal(signal.SIGKILL)
        for child in children:
            with contextlib.suppress(ProcessLookupError):
                os.kill(child, signal.SIGKILL)
        self.proc.wait(10)
        return killed_ns

    def stop(self) -> None:
        self.client.close()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.kill9()


def test_kill9_loses_at_most_a_second_and_restart_interrupts(tmp_path: Path) -> None:
    """Commands, gap-free valve commands and mocap frames survive kill -9 (up to ~1 s before
    it); after a restart the task that was running is interrupted and the arm holds."""
    data_dir = tmp_path / "data"
    first = Server(data_dir)
    try:
        first.wait_live()
        tip = np.array(first.client.get("/api/state").json()["tip_position_m"])
        target = (tip + np.array([0.0, 0.0, 0.005])).tolist()  # up: the idle arm hangs low
        r = first.client.put(
            "/api/target", json={"position_m": target}, headers={"X-Client-Seq": "1"}
        )
        assert r.status_code == 200, r.text
        time.sleep(0.5)
        r = first.client.post(
            "/api/tasks",
            json={"kind": "trajectory", "shape": "circle"},
            headers={"X-Client-Seq": "2"},
        )
        assert r.status_code == 202, r.text
        task_id = r.json()["id"]
        deadline = time.monotonic() + 20
        while first.client.get(f"/api/tasks/{task_id}").json()["status"] != "running":
            assert time.monotonic() < deadline, "the task never started"
            time.sleep(0.05)
        time.sleep(2.0)  # the commands above are flushed by now
        killed_ns = first.kill9()
    finally:
        first.stop()

    files = recording_files(data_dir / "recordings")
    assert files
    messages = list(read_recording(files[-1]))
    by_channel: dict[str, list] = {}
    for m in messages:
        by_channel.setdefault(m.channel, []).append(m)

    lost_s = (killed_ns - max(m.log_time_ns for m in messages)) * 1e-9
    assert lost_s < 1.5, f"the last {lost_s:.2f} s before kill -9 are lost"

    commands = [m.data["msg"] for m in by_channel["commands"]]
    mine = [c for c in commands if c["client"] == "rest systest"]
    assert [(c["command"], c["client_seq"]) for c in mine] == [
        ("set_target", 1),
        ("task_submit", 2),
    ]
    assert mine[0]["args"]["position_m"] == target
    assert mine[1]["args"]["spec"]["shape"] == "circle"
    requests = [m.data["msg"] for m in by_channel["api/requests"]]
    assert [(q["method"], q["path"], q["status"]) for q in requests] == [
        ("PUT", "/api/target", 200),
        ("POST", "/api/tasks", 202),
    ]

    cmds = by_channel["valves/cmd"]
    seqs = [m.data["msg"]["seq"] for m in cmds]
    assert len(seqs) > 200
    assert np.all(np.diff(seqs) == 1), "valves/cmd seq has gaps or repeats"
    assert [m.seq for m in cmds] == list(range(1, len(cmds) + 1))
    frames = by_channel["mocap/frame"]
    assert len(frames) > 100
    assert {b["name"] for b in frames[-1].data["msg"]["bodies"]} >= {"mount", "stage", "tip"}
    for m in cmds[:50] + frames[:50]:
        assert m.data["t_ns"] == m.log_time_ns and m.data["monotonic_ns"] > 0
    events = [m.data["msg"]["detail"] for m in by_channel["telemetry/events"]]
    assert f"task {task_id} running" in events

    second = Server(data_dir)
    try:
        second.wait_live()
        tasks = second.client.get("/api/tasks").json()["tasks"]
        (task,) = [t for t in tasks if t["id"] == task_id]
        assert task["status"] == "interrupted"
        assert task["error"] == "server restarted"
        assert not [t for t in tasks if t["status"] in ("queued", "running")]
        time.sleep(1.0)
        samples = []
        for _ in range(20):
            state = second.client.get("/api/state").json()
            samples.append(state)
            time.sleep(0.1)
        # Holding; on a heavily loaded machine a mocap gap may latch the safe state (the
        # watchdog, vented), which is not moving either. Never "running": nothing resumed.
        for state in samples:
            assert state["mode"] == "holding" or (state["mode"] == "safe" and state["faults"])
        targets = np.array([s["target_position_m"] for s in samples])
        assert np.ptp(targets, axis=0).max() < 1e-9, "the target moved without a command"
        for state in samples:
            if state["mode"] == "holding":  # near the held point (a loaded machine jitters)
                assert state["tip_error_m"] < 0.03, state
        tasks = second.client.get("/api/tasks").json()["tasks"]
        assert not [t for t in tasks if t["status"] in ("queued", "running")]
        time.sleep(1.2)  # flushed
        newest = recording_files(data_dir / "recordings")[-1]
        events = [m.data["msg"]["detail"] for m in read_recording(newest, {"telemetry/events"})]
        assert f"task {task_id} interrupted: server restarted" in events
        assert not [e for e in events if e.endswith(" running")], "a task was resumed"
        assert len(recording_files(data_dir / "recordings")) == len(files) + 1
    finally:
        second.stop()
