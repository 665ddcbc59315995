"""webapp.core.scheduling: SCHED_FIFO for the calling thread when permitted, a clear label when not,
and the previous policy back afterwards."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import pytest

from webapp.core.scheduling import (
    NOT_ASKED,
    PM_QOS_DEVICE,
    check_isolated_cpu,
    isolated_cpu,
    raise_thread_priority,
    spawning_at,
)

T = TypeVar("T")
REPO = Path(__file__).resolve().parents[3]
pytestmark = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux only")


def _in_thread(fn: Callable[[], T]) -> T:
    out: list[T] = []
    t = threading.Thread(target=lambda: out.append(fn()))
    t.start()
    t.join(5)
    return out[0]


def _fifo_permitted() -> bool:
    def probe() -> bool:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        except PermissionError:
            return False
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return True

    return _in_thread(probe)


def test_fifo_for_this_thread_only_not_inherited_and_restored() -> None:
    def body() -> tuple[str, int, int, int]:
        label, restore = raise_thread_priority(20)
        during = os.sched_getscheduler(0)
        child = _in_thread(lambda: os.sched_getscheduler(0))  # e.g. a bridge started by a test
        restore()
        return label, during, child, os.sched_getscheduler(0)

    main_before = os.sched_getscheduler(0)
    label, during, child, after = _in_thread(body)
    if _fifo_permitted():
        assert label == "SCHED_FIFO 20"
        assert during == os.SCHED_FIFO | os.SCHED_RESET_ON_FORK
    else:
        assert label.startswith("SCHED_OTHER (SCHED_FIFO refused:")
        assert during == os.SCHED_OTHER
    assert child == os.SCHED_OTHER
    assert after == os.SCHED_OTHER
    assert os.sched_getscheduler(0) == main_before  # the calling thread only


def test_refusal_is_reported_and_changes_nothing() -> None:
    # Priority 100 is outside 1–99: the kernel refuses it whatever the privileges.
    def body() -> tuple[str, int]:
        label, restore = raise_thread_priority(100)
        restore()
        return label, os.sched_getscheduler(0)

    label, policy = _in_thread(body)
    assert label.startswith("SCHED_OTHER (SCHED_FIFO refused: ")
    assert "Invalid argument" in label
    assert policy == os.SCHED_OTHER


def test_threads_started_inside_spawning_at_inherit_its_policy() -> None:
    def body() -> tuple[str, int, int]:
        with spawning_at(priority=10) as label:
            child = _in_thread(lambda: os.sched_getscheduler(0))  # e.g. Zenoh's runtime
        return label, child, os.sched_getscheduler(0)

    label, child, after = _in_thread(body)
    if _fifo_permitted():
        assert (label, child) == ("SCHED_FIFO 10", os.SCHED_FIFO)
    else:
        assert child == os.SCHED_OTHER
    assert after == os.SCHED_OTHER  # the opener itself is back to normal


def test_spawning_at_disabled_changes_nothing() -> None:
    def body() -> tuple[str, int]:
        with spawning_at(enabled=False) as label:
            return label, _in_thread(lambda: os.sched_getscheduler(0))

    assert _in_thread(body) == (NOT_ASKED, os.SCHED_OTHER)


# --- a CPU of the loop's own ------------------------------------------------------------------

TWO_CPUS = len(os.sched_getaffinity(0)) >= 2
QOS_WRITABLE = os.access(PM_QOS_DEVICE, os.W_OK)


def _qos_target_us() -> int:
    """The CPU latency target now in force (what every holder of the device asked, least)."""
    with open(PM_QOS_DEVICE, "rb") as f:
        return int.from_bytes(f.read(4), sys.byteorder)


@pytest.mark.skipif(not (TWO_CPUS and QOS_WRITABLE), reason="needs 2 CPUs and root")
def test_isolated_cpu_pins_the_thread_and_keeps_the_cpus_polling_while_inside() -> None:
    """Inside `isolated_cpu(N)` the calling thread may run on CPU N only and the latency
    target is 0 (idle CPUs poll); afterwards both are as before. None changes nothing."""
    cpu = max(os.sched_getaffinity(0))
    before_us = _qos_target_us()

    def body() -> tuple[str, set[int], int, str]:
        previous = os.sched_getaffinity(0)
        with isolated_cpu(cpu) as label:
            inside, target_us = os.sched_getaffinity(0), _qos_target_us()
        assert os.sched_getaffinity(0) == previous
        with isolated_cpu(None) as unchanged:
            assert os.sched_getaffinity(0) == previous
        return label, inside, target_us, unchanged

    label, inside, target_us, unchanged = _in_thread(body)
    assert label == f"on CPU {cpu} alone, idle CPUs kept polling"
    assert inside == {cpu} and target_us == 0
    assert _qos_target_us() == before_us > 0  # released with the file
    assert unchanged == ""


def test_an_isolated_cpu_refused_by_the_os_is_said_and_changes_nothing() -> None:
    """A CPU the kernel will not give (offline, or taken by a cpuset since the check):
    the loop runs where it was, and the label says why."""

    def body() -> tuple[str, bool]:
        previous = os.sched_getaffinity(0)
        with isolated_cpu(4096) as label:
            unchanged = os.sched_getaffinity(0) == previous
        return label, unchanged and os.sched_getaffinity(0) == previous

    label, unchanged = _in_thread(body)
    assert label == "not on CPU 4096 (refused: Invalid argument)" and unchanged


def test_an_isolated_cpu_must_be_one_of_ours_with_another_left() -> None:
    """`check_isolated_cpu` refuses a CPU this process may not run on, and a process with
    a single CPU (nothing left for everything else), saying which."""
    allowed = sorted(os.sched_getaffinity(0))
    with pytest.raises(ValueError, match=r"may run on CPUs \[.*\] only"):
        check_isolated_cpu(max(allowed) + 1)

    def on_one_cpu() -> str:
        os.sched_setaffinity(0, {allowed[0]})  # this thread only
        try:
            check_isolated_cpu(allowed[0])
        except ValueError as exc:
            return str(exc)
        return "accepted"

    assert _in_thread(on_one_cpu).endswith("needs a second CPU for everything else")


@pytest.mark.skipif(not (TWO_CPUS and QOS_WRITABLE), reason="needs 2 CPUs and root")
def test_keep_off_cpu_moves_every_thread_and_what_they_start() -> None:
    """In a process of its own: a thread started before (as libraries start them at import),
    the calling thread, and a thread and a process started after all keep off CPU N."""
    cpu = max(os.sched_getaffinity(0))
    program = f"""
import os, subprocess, sys, threading, json
from webapp.core.scheduling import keep_off_cpu
stop = threading.Event()
early = threading.Thread(target=stop.wait); early.start()
keep_off_cpu({cpu})
later = threading.Thread(target=stop.wait); later.start()
child = subprocess.run([sys.executable, "-c", "import os; print(sorted(os.sched_getaffinity(0)))"],
                       capture_output=True, text=True).stdout
masks = {{t: sorted(os.sched_getaffinity(int(t))) for t in os.listdir("/proc/self/task")}}
stop.set()
print(json.dumps({{"threads": list(masks.values()), "child": json.loads(child)}}))
"""
    out = subprocess.run(
        [sys.executable, "-c", program], capture_output=True, text=True, cwd=REPO, timeout=60
    )
    assert out.returncode == 0, out.stderr
    seen = json.loads(out.stdout)
    others = sorted(os.sched_getaffinity(0) - {cpu})
    assert len(seen["threads"]) >= 3 and all(m == others for m in seen["threads"]), seen
    assert seen["child"] == others
