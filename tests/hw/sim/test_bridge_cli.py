"""`sopra bridge sim` on the command line: bad flags exit 2 with one line, and the console
script behaves as `python -m webapp.cli`."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (["--mocap-rate", "0"], "mocap rate"),
        (["--zenoh-connect", "nonsense"], "nonsense"),
        (["--valve-timeout", "0"], "valve timeout"),
        (["--valve-rate", "49"], "valve rate must be in [50, 1000] Hz (the wire's minimum"),
        (["--plant", "rod", "--rod-links", "0"], "rod_links"),
    ],
    ids=["mocap-rate-0", "connect-nonsense", "valve-timeout-0", "valve-rate-49", "rod-links-0"],
)
def test_bad_arguments_exit_2_with_one_line(
    bridge_command: list[str], args: list[str], names: str
) -> None:
    """A bad flag value exits with code 2 and one stderr line naming what is wrong."""
    done = subprocess.run([*bridge_command, *args], capture_output=True, text=True, timeout=30)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, done.stderr
    assert len(lines) == 1 and lines[0].startswith("sopra: error:"), done.stderr
    assert names in lines[0]
    assert done.stdout == ""


def test_console_script_runs_the_same_command() -> None:
    """The installed `sopra` script rejects a bad bridge flag the same way (exit 2)."""
    script = Path(sys.executable).parent / "sopra"
    if not script.exists():
        pytest.skip(f"no console script at {script}")
    done = subprocess.run(
        [str(script), "bridge", "sim", "--mocap-rate", "0"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        "sopra: error: mocap rate must be in [1, 1000] Hz, got 0.0"
    ]
