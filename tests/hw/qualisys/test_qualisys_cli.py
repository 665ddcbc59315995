"""`sopra bridge qualisys` as a process: streaming and SIGTERM, and exit 2 with one line for
a missing body, a bad flag or a bad description."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from typing import Any

import numpy as np
from sopra_qualisys_helpers import (
    DESCRIPTION,
    LAB,
    ServerThread,
    Wire,
    arm_poses,
    estimator_bodies,
)
from sopra_test_support import REPO

from control.estimator import configuration_from_bodies

SOPRA = [sys.executable, "-m", "webapp.cli"]
"""`sopra`, run by this interpreter."""


def test_cli_exits_2_naming_the_missing_body(wire: Wire) -> None:
    """`sopra bridge qualisys` without QTM body "3": exit 2, one line naming it and QTM's bodies."""
    with ServerThread(["0", "1", "2"]) as server:
        cmd = [*SOPRA, "bridge", "qualisys", "--host", "127.0.0.1"]
        cmd += ["--port", str(server.port), "--zenoh-connect", wire.endpoint]
        result = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if "does not offer" in line]
    assert lines == [
        "sopra bridge qualisys: QTM does not offer configured body '3' (tip); QTM offers "
        "'0', '1', '2'"
    ], result.stderr


def test_cli_streams_and_stops_on_sigterm(wire: Wire, tmp_path: Any) -> None:
    """`sopra bridge qualisys` streams q to 1e-6; SIGTERM: exit 0 and the token gone."""
    q = np.array([0.02, 0.2, 0.1, -0.1, 0.3])
    with ServerThread(list(LAB), frame_source=lambda: arm_poses(q), rate_hz=100.0) as server:
        cmd = [*SOPRA, "bridge", "qualisys", "--host", "127.0.0.1", "--port", str(server.port)]
        with (tmp_path / "stderr").open("w+") as err:
            proc = subprocess.Popen([*cmd, "--zenoh-connect", wire.endpoint], cwd=REPO, stderr=err)
            try:
                deadline = time.monotonic() + 60
                while wire.count() < 20 and time.monotonic() < deadline and proc.poll() is None:
                    time.sleep(0.05)
                assert wire.count() >= 20 and wire.alive
                q_est = configuration_from_bodies(DESCRIPTION, estimator_bodies(wire.frames[-1]))
                np.testing.assert_allclose(q_est, q, atol=1e-6, rtol=0)
                proc.send_signal(signal.SIGTERM)
                assert proc.wait(timeout=20) == 0
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
            err.seek(0)
            log = err.read()
    assert "streaming from QTM at 127.0.0.1" in log and log.rstrip().endswith("stopped"), log
    deadline = time.monotonic() + 20
    while wire.alive and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not wire.alive


def test_cli_bad_flags_and_description_exit_2(tmp_path: Any) -> None:
    """A bad --port or a bad [bridge.qualisys] value exits 2 with one line naming it."""
    base = [*SOPRA, "bridge", "qualisys"]
    bad_port = subprocess.run(
        [*base, "--port", "0"], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert bad_port.returncode == 2 and "--port" in bad_port.stderr
    robot = tmp_path / "robot.toml"
    robot.write_text(
        (REPO / "urdf" / "sopra.toml").read_text().replace("port = 22223", "port = -1")
    )
    bad_toml = subprocess.run(
        [*base, "--config", str(robot)], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert bad_toml.returncode == 2
    assert "bridge.qualisys.port: must be an integer" in bad_toml.stderr
    assert len(bad_toml.stderr.strip().splitlines()) == 1, bad_toml.stderr
