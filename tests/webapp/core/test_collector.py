"""Freezing the imported heap (webapp/core/collector.py), in fresh interpreters: the
process's first call freezes, a second does not, nor does a process with another thread or
one that froze already."""

from __future__ import annotations

import subprocess
import sys

PROBE = """
import gc, sys, threading
import numpy, pinocchio  # a heap worth freezing
from webapp.core.collector import freeze_imported_heap
if sys.argv[1] == "frozen":
    gc.freeze()  # as the test runner does after collecting (tests/conftest.py)
if sys.argv[1] == "thread":
    stop = threading.Event()
    threading.Thread(target=stop.wait, daemon=True).start()
first = freeze_imported_heap()
frozen = gc.get_freeze_count()
tracked = len(gc.get_objects())
print(first, frozen, tracked, freeze_imported_heap())
"""


def probe(mode: str) -> tuple[bool, int, int, bool]:
    out = subprocess.run(
        [sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True
    ).stdout.split()
    return out[0] == "True", int(out[1]), int(out[2]), out[3] == "True"


def test_the_only_thread_freezes_its_imports_once() -> None:
    first, frozen, tracked, second = probe("alone")
    assert first and not second
    # numpy and pinocchio's modules, classes and functions: tens of thousands of objects,
    # and only the handful the probe made after the freeze are still walked
    assert frozen > 20_000 and tracked < 1_000, (frozen, tracked)


def test_a_process_with_another_thread_is_left_alone() -> None:
    first, frozen, _, second = probe("thread")
    assert not first and not second and frozen == 0


def test_a_process_that_froze_already_is_left_alone() -> None:
    first, _, _, second = probe("frozen")
    assert not first and not second
