"""The garbage collector's pauses: a process freezes the heap its imports built, once, before
it starts a thread.

A full collection walks every tracked object with all threads stopped. `sopra serve` holds
~135 000 objects after its imports, and a full collection of them took 115–135 ms on the
2-vCPU VM; a bridge's watchdog vents after 100 ms without a command. The collector never
walks frozen objects, so later collections walk only what the running process made.
Reference counting still frees a frozen object; only a cycle among frozen objects would stay,
and right after a collection there is none. Why only before other threads exist:
docs/architecture.md, "Control loop".
"""

from __future__ import annotations

import gc
import threading


def freeze_imported_heap() -> bool:
    """Collect, then freeze every object left, when this is the process's only thread and
    nothing is frozen yet (a process that already froze, e.g. the test runner calling a
    command in-process, is left alone); True when it froze."""
    if threading.active_count() != 1 or gc.get_freeze_count() != 0:
        return False
    gc.collect()
    gc.freeze()
    return True
