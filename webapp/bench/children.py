"""Ending the benches' helper processes (emulators, echo peers, baseline servers): light,
so the child processes that import the bench modules stay quick to start."""

from __future__ import annotations

import subprocess


def end_by_stdin(proc: subprocess.Popen[bytes] | subprocess.Popen[str], timeout_s: float) -> None:
    """Close the stdin a helper serves until, wait `timeout_s` [s] for it, then kill it."""
    if proc.stdin is not None:
        proc.stdin.close()
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout_s)
