"""`sopra bridge sim --parent-pid` (webapp/core/lifetime.py): the simulator ends with its parent
even while its main thread is blocked in native code."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from sopra_test_support import process_running

ROOT = Path(__file__).resolve().parents[3]

# A parent that starts the simulator toward `port` (its stderr into `log`), prints its pid,
# and exits when told to (a line on stdin).
PARENT = textwrap.dedent(
    """
    import os, subprocess, sys
    port, log = sys.argv[1], sys.argv[2]
    child = subprocess.Popen(
        [sys.executable, "-m", "webapp.cli", "bridge", "sim", "--robot", "lifetime",
         "--zenoh-connect", f"tcp/127.0.0.1:{port}", "--parent-pid", str(os.getpid())],
        stderr=open(log, "w"),
    )
    print(child.pid, flush=True)
    sys.stdin.readline()
    """
)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_the_simulator_ends_with_its_parent_while_blocked_in_a_zenoh_open(
    tmp_path: Path,
) -> None:
    """Toward a peer that accepts TCP and never answers, the simulator's Zenoh open blocks
    for seconds; its parent dying then still ends it at once (with a SIGTERM handler it
    lived on for ~7 s, until the open gave up)."""
    log = tmp_path / "bridge.stderr"
    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen(8)
        port = silent.getsockname()[1]
        parent = subprocess.Popen(
            [sys.executable, "-c", PARENT, str(port), str(log)],
            cwd=ROOT,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert parent.stdin is not None and parent.stdout is not None
        child = int(parent.stdout.readline())
        try:
            deadline = time.monotonic() + 30.0
            while "connecting to" not in log.read_text():  # printed just before the open
                assert process_running(child) and time.monotonic() < deadline, log.read_text()
                time.sleep(0.05)
            time.sleep(0.5)
            assert process_running(child) and "stopped" not in log.read_text()  # inside the open
            parent.stdin.write("end\n")
            parent.stdin.flush()
            parent.wait(10)
            t_end = time.monotonic()
            while process_running(child) and time.monotonic() - t_end < 5.0:
                time.sleep(0.02)
            gone_s = time.monotonic() - t_end
            assert not process_running(child), "the simulator outlived its parent by 5 s"
            print(f"\nsimulator gone {gone_s * 1e3:.0f} ms after its parent ended")
            assert gone_s < 1.0
        finally:
            if parent.poll() is None:
                parent.kill()
            if process_running(child):
                os.kill(child, signal.SIGKILL)
