"""Real-time scheduling for the control loop's thread, where the OS allows it.

On a 2-core machine the loop shares the CPUs with the bridge, Zenoh's threads and (in
`sopra serve`) the API and viewer. Under SCHED_FIFO the kernel runs the loop's thread as
soon as its sleep ends, ahead of every normal thread, instead of letting it queue behind
them; without the privilege (CAP_SYS_NICE, or root) it stays under SCHED_OTHER and says so.
The loop sleeps until its next tick after every step (a miss moves that tick past the
step's end), so it yields the CPU every period; only a step that takes nearly a whole period
keeps it busy, and then the kernel's real-time throttling (95 % per CPU) still leaves the
rest to normal threads. The loop's policy is not inherited (SCHED_RESET_ON_FORK): threads
and processes it starts run normally.

Waking on time is not running on time: the woken thread also needs the GIL, and Python asks
its holder to let go only after the switch interval; the loop's run shortens it
(`quick_gil_hand_over`).

The bridges (`sopra bridge sim|emulate|festo|qualisys`) run under SCHED_FIFO `BRIDGE_PRIORITY`,
the whole process, unless `--no-realtime`: they are the hardware's side of the wire, whose
ticks and frames must not queue behind normal processes either.

The Zenoh threads of the loop's process get SCHED_FIFO too, below the loop: their callbacks
take the GIL to decode mocap and valve state, and a normal thread preempted while holding it
(by the bridge process, say) would stall the loop behind it — priority inversion through the
GIL. Threads inherit the policy of the thread that creates them, so the link's session is
opened inside `spawning_at(LINK_PRIORITY)`. Zenoh's thread pools belong to the process and
start with its first session: if another session opened earlier, they keep its policy. The
API, viewer and planner threads stay normal and still share the GIL with the loop.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
from collections.abc import Callable, Iterator

NOT_ASKED = "SCHED_OTHER (real-time scheduling not asked for)"
"""The label of a loop run with `realtime=False`."""
CONTROL_PRIORITY = 49
"""SCHED_FIFO priority of the control thread (1–99): just below threaded IRQs (50), so the
network interrupts that bring mocap in can still preempt it."""
LINK_PRIORITY = 10
"""SCHED_FIFO priority of the Zenoh threads in the loop's process (below the loop)."""
BRIDGE_PRIORITY = 5
"""SCHED_FIFO priority of a bridge process, all its threads (`sopra bridge …`): ahead of every
normal process, so a valve bridge keeps its tick and a mocap bridge relays frames on a
loaded machine, yet below the server's loop and link on a machine that runs both. A bridge
sleeps between ticks and frames; the kernel's real-time throttling bounds a runaway one."""
GIL_SWITCH_INTERVAL_S = 1e-4
"""How long a thread that wants the GIL waits before the holder is asked to let go [s]. The
kernel wakes the loop's thread on time; Python's default (5 ms) would then keep it waiting
for the GIL behind a planner, viewer, API or recorder thread for up to a whole 200 Hz
period."""


@contextlib.contextmanager
def quick_gil_hand_over(enabled: bool = True) -> Iterator[None]:
    """The process's GIL switch interval at `GIL_SWITCH_INTERVAL_S` inside (restored after)."""
    if not enabled:
        yield
        return
    previous = sys.getswitchinterval()
    sys.setswitchinterval(min(previous, GIL_SWITCH_INTERVAL_S))
    try:
        yield
    finally:
        sys.setswitchinterval(previous)


def raise_thread_priority(
    priority: int = CONTROL_PRIORITY, inherited: bool = False
) -> tuple[str, Callable[[], None]]:
    """Put the calling thread under SCHED_FIFO `priority` if permitted; threads and processes
    it creates inherit that only if `inherited` (else SCHED_RESET_ON_FORK).

    Returns a label for reports ("SCHED_FIFO 49", or "SCHED_OTHER (…why…)") and a function
    that restores the thread's previous policy (a no-op when nothing changed).
    """
    if not hasattr(os, "sched_setscheduler"):
        return "SCHED_OTHER (no real-time scheduling on this OS)", lambda: None
    previous = (os.sched_getscheduler(0), os.sched_getparam(0))
    try:
        policy = os.SCHED_FIFO if inherited else os.SCHED_FIFO | os.SCHED_RESET_ON_FORK
        os.sched_setscheduler(0, policy, os.sched_param(priority))
    except OSError as exc:  # EPERM without CAP_SYS_NICE, or a container that forbids it
        return f"SCHED_OTHER (SCHED_FIFO refused: {exc.strerror})", lambda: None

    def restore() -> None:
        # Failing, the thread keeps FIFO: it is ending, or sleeping every tick anyway.
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, *previous)

    return f"SCHED_FIFO {priority}", restore


def raise_process_priority(priority: int = BRIDGE_PRIORITY) -> str:
    """Put every thread of this process under SCHED_FIFO `priority` if permitted, those it
    creates later too (inherited), including threads libraries started at import (numpy's
    BLAS pool); the label, as `raise_thread_priority`'s. For a process that runs to its end
    so (a bridge): nothing is restored."""
    label, _restore = raise_thread_priority(priority, inherited=True)
    if not label.startswith("SCHED_FIFO"):
        return label
    me = threading.get_native_id()
    for tid in _threads_of_this_process():
        if tid != me:
            with contextlib.suppress(OSError):  # a thread that ended meanwhile
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    return label


def _threads_of_this_process() -> list[int]:
    """The native ids of every thread of this process, those libraries started too."""
    return [int(t) for t in os.listdir("/proc/self/task")]


@contextlib.contextmanager
def spawning_at(priority: int = LINK_PRIORITY, enabled: bool = True) -> Iterator[str]:
    """Threads created inside (e.g. Zenoh's, when the first session opens) inherit SCHED_FIFO
    `priority`; the calling thread gets its policy back afterwards. Yields the label
    (`NOT_ASKED`, changing nothing, when not `enabled`)."""
    if not enabled:
        yield NOT_ASKED
        return
    label, restore = raise_thread_priority(priority, inherited=True)
    try:
        yield label
    finally:
        restore()


PM_QOS_DEVICE = "/dev/cpu_dma_latency"
"""Linux's CPU latency request: 0 held open keeps every idle CPU polling, never halted."""


def check_isolated_cpu(cpu: int) -> int:
    """`cpu` if the loop can have it to itself: one of this process's CPUs, with another
    left for everything else; else ValueError saying why."""
    allowed = sorted(os.sched_getaffinity(0))
    if cpu not in allowed:
        raise ValueError(f"--isolate-cpu {cpu}: this process may run on CPUs {allowed} only")
    if len(allowed) < 2:
        raise ValueError(f"--isolate-cpu {cpu}: needs a second CPU for everything else")
    if not os.access(PM_QOS_DEVICE, os.W_OK):
        # Pinned without it, the loop's core halts between ticks: its step got slower.
        raise ValueError(
            f"--isolate-cpu {cpu}: needs to write {PM_QOS_DEVICE} (root), to keep the "
            "idle CPUs from halting; without that a CPU of its own makes the loop slower"
        )
    return cpu


def keep_off_cpu(cpu: int) -> None:
    """Every thread of this process (those libraries started at import too), and every
    thread and process they start from now on, runs on this process's other CPUs; the
    loop's thread then takes `cpu` with `isolated_cpu`."""
    others = os.sched_getaffinity(0) - {check_isolated_cpu(cpu)}
    for tid in _threads_of_this_process():  # the calling thread among them
        with contextlib.suppress(OSError):  # a thread that ended meanwhile
            os.sched_setaffinity(tid, others)


@contextlib.contextmanager
def isolated_cpu(cpu: int | None) -> Iterator[str]:
    """Inside, the calling thread runs on `cpu` alone, and every idle CPU polls instead of
    halting (the latency request held at 0); yields a label for reports ("" for None).

    Why both: after a halt, or after other threads ran on its core, a step costs several
    times its warm cost (docs/architecture.md, "Control loop"); one alone gains nothing,
    together they keep the loop's core warm. The request is released with the file, so
    also when the process dies; without the permission it says so and the pin stays."""
    if cpu is None:
        yield ""
        return
    previous = os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError as exc:  # the CPU went offline, or a cpuset took it, since the check
        yield f"not on CPU {cpu} (refused: {exc.strerror})"
        return
    try:
        fd = os.open(PM_QOS_DEVICE, os.O_WRONLY)
        os.write(fd, (0).to_bytes(4, sys.byteorder))
    except OSError as exc:
        fd, label = None, f"on CPU {cpu} alone (idle CPUs not kept polling: {exc.strerror})"
    else:
        label = f"on CPU {cpu} alone, idle CPUs kept polling"
    try:
        yield label
    finally:
        if fd is not None:
            os.close(fd)
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, previous)
