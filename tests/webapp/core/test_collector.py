"""The collector's pauses while a loop runs (webapp/core/collector.py): the heap that existed
on entry is out of a collection's walk, and back once the last entry has left."""

from __future__ import annotations

import argparse
import gc
import time
import weakref

from webapp.cli.common import bridge_scheduling
from webapp.core.collector import startup_heap_frozen


def collection_s() -> float:
    """How long one full collection takes now [s]."""
    t0 = time.perf_counter()
    gc.collect()
    return time.perf_counter() - t0


def test_a_collection_inside_does_not_walk_the_heap_from_before() -> None:
    heap = [[i] for i in range(300_000)]  # tracked objects, as a served process holds
    assert gc.get_freeze_count() == 0
    outside_s = min(collection_s() for _ in range(3))
    with startup_heap_frozen():
        assert gc.get_freeze_count() >= len(heap)
        inside_s = min(collection_s() for _ in range(3))
    assert gc.get_freeze_count() == 0
    print(f"\nfull collection {outside_s * 1e3:.1f} ms, inside {inside_s * 1e3:.2f} ms")
    # The machine's own baseline in the same test: walking 300 000 objects is the pause avoided.
    assert inside_s < 0.2 * outside_s, (inside_s, outside_s)


def test_the_heap_stays_frozen_until_the_last_of_nested_entries_leaves() -> None:
    outer = startup_heap_frozen()
    outer.__enter__()
    with startup_heap_frozen():
        assert gc.get_freeze_count() > 0
    assert gc.get_freeze_count() > 0  # the outer run still goes on
    made_inside = [[]]
    outer.__exit__(None, None, None)
    assert gc.get_freeze_count() == 0
    assert any(o is made_inside for o in gc.get_objects())  # collected as usual again


class Node:
    """A reference cycle's member that a weak reference can watch."""

    def __init__(self) -> None:
        self.me = self


def test_garbage_from_before_is_collected_after_the_last_entry() -> None:
    cycle = Node()
    alive = weakref.ref(cycle)
    with startup_heap_frozen():
        del cycle
        gc.collect()
        assert alive() is not None  # frozen: not walked, not freed
    gc.collect()
    assert alive() is None  # unfrozen: freed


def test_a_bridge_freezes_its_heap_with_its_scheduling() -> None:
    assert gc.get_freeze_count() == 0
    try:
        label = bridge_scheduling(argparse.Namespace(no_realtime=True), "test bridge")
        assert "SCHED_OTHER" in label
        assert gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()
