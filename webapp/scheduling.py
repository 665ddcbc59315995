"""Real-time scheduling for the control loop's thread, where the OS allows it.

On a 2-core machine the loop shares the CPUs with the bridge, Zenoh's threads and (in
`sopra serve`) the API and viewer. Under SCHED_FIFO the kernel runs the loop's thread as
soon as its sleep ends, ahead of every normal thread, instead of letting it queue behind
them; without the privilege (CAP_SYS_NICE, or root) it stays under SCHED_OTHER and says so.
The loop sleeps every tick (a miss moves the next tick past the step's end), so a FIFO
thread never holds a CPU for more than one step at a time.

The Zenoh threads of the loop's process get SCHED_FIFO too, below the loop: their callbacks
take the GIL to decode mocap and valve state, and a normal thread preempted while holding it
(by the bridge process, say) would stall the loop behind it — priority inversion through the
GIL. Threads inherit the policy of the thread that creates them, so the link's session is
opened inside `spawning_at(LINK_PRIORITY)`.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator

NOT_ASKED = "SCHED_OTHER (real-time scheduling not asked for)"
"""The label of a loop run with `realtime=False`."""
CONTROL_PRIORITY = 50
"""SCHED_FIFO priority of the control thread (1–99; threaded IRQs run at 50 too)."""
LINK_PRIORITY = 10
"""SCHED_FIFO priority of the Zenoh threads in the loop's process (below the loop)."""


def raise_thread_priority(priority: int = CONTROL_PRIORITY) -> tuple[str, Callable[[], None]]:
    """Put the calling thread under SCHED_FIFO `priority` if permitted.

    Returns a label for reports ("SCHED_FIFO 50", or "SCHED_OTHER (…why…)") and a function
    that restores the thread's previous policy (a no-op when nothing changed).
    """
    if not hasattr(os, "sched_setscheduler"):
        return "SCHED_OTHER (no real-time scheduling on this OS)", lambda: None
    previous = (os.sched_getscheduler(0), os.sched_getparam(0))
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:  # EPERM without CAP_SYS_NICE, or a container that forbids it
        return f"SCHED_OTHER (SCHED_FIFO refused: {exc.strerror})", lambda: None

    def restore() -> None:
        # Failing, the thread keeps FIFO: it is ending, or sleeping every tick anyway.
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, *previous)

    return f"SCHED_FIFO {priority}", restore


@contextlib.contextmanager
def spawning_at(priority: int = LINK_PRIORITY, enabled: bool = True) -> Iterator[str]:
    """Threads created inside (e.g. Zenoh's, when the first session opens) inherit SCHED_FIFO
    `priority`; the calling thread gets its policy back afterwards. Yields the label
    (`NOT_ASKED`, changing nothing, when not `enabled`)."""
    if not enabled:
        yield NOT_ASKED
        return
    label, restore = raise_thread_priority(priority)
    try:
        yield label
    finally:
        restore()
