"""webapp.core.scheduling: SCHED_FIFO for the calling thread when permitted, a clear label when not,
and the previous policy back afterwards."""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from typing import TypeVar

import pytest

from webapp.core.scheduling import NOT_ASKED, raise_thread_priority, spawning_at

T = TypeVar("T")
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
