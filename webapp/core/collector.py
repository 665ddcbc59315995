"""The cyclic garbage collector's pauses, kept short while the control loop runs.

CPython's collector stops every thread of the process while it runs: a collection that
starts on any thread (the API's, the viewer's) holds the GIL until it ends, and the loop's
thread waits for it. A full collection walks every tracked object; a served process holds
~180 000 after start-up (numba, Pinocchio, viser, FastAPI), and walking them took 115–135 ms
on a 2-vCPU VM (seconds in a test process ten times larger, on a loaded one): longer than a
bridge's 100 ms watchdog. Nearly all of those objects live as long as the process, so the
loop's run moves them out of the collector's sight (`gc.freeze`): later collections walk only
what was made since, and stay short. Nothing is collected at the freeze (a collection is the
pause avoided here); garbage already there is kept until the last loop ends
(`gc.unfreeze`), then collected as usual.

Why: docs/architecture.md, "Control loop".
"""

from __future__ import annotations

import contextlib
import gc
import threading
from collections.abc import Iterator

_lock = threading.Lock()
_runs = 0
"""Loops inside `startup_heap_frozen` now: the process's heap is frozen while any runs."""


@contextlib.contextmanager
def startup_heap_frozen() -> Iterator[None]:
    """Inside, the objects that existed on entry are out of the collector's sight; they come
    back when the last of nested or concurrent entries has left (the freeze is the
    process's, as is the GIL switch interval)."""
    global _runs
    with _lock:
        if _runs == 0:
            gc.freeze()
        _runs += 1
    try:
        yield
    finally:
        with _lock:
            _runs -= 1
            if _runs == 0:
                gc.unfreeze()


def freeze_imported_heap() -> None:
    """For a bridge process, once imported and set up: what exists now (most of what it will
    ever hold) is never walked by a collection again, so its plant and relay loops don't
    stop for one."""
    gc.freeze()
