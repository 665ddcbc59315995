"""viser's own thread race, recognised where the viewer writes to viser off viser's loop.

viser 1.1 sets its message buffer's asyncio.Event from the writing thread as well as through
the event loop, and the first, from another thread, now and then meets the loop thread
changing the event's waiters (RuntimeError: deque mutated during iteration, seen under two
CPU hogs). By then the message is buffered, and the next write wakes the sender: the write
happened; only what the caller would have done after it is lost.
"""

from __future__ import annotations

import traceback
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")
RACE_ATTEMPTS = 3
"""Writes of one call before its race is passed on (each race is one unlucky hand-over)."""


def is_viser_event_race(exc: BaseException) -> bool:
    """`exc` is viser's race: a RuntimeError raised in `Event.set`, called from viser's
    message buffer."""
    if not isinstance(exc, RuntimeError):
        return False
    frames = traceback.extract_tb(exc.__traceback__)
    return (
        len(frames) >= 2
        and frames[-1].name == "set"
        and Path(frames[-2].filename).name == "_async_message_buffer.py"
    )


def through_viser_race(write: Callable[[], T]) -> T:
    """`write()`'s result, written again when viser's race cut it short (a write to viser
    replaces what it wrote before: the same node or property, the same value), at most
    `RACE_ATTEMPTS` times in all."""
    for _attempt in range(RACE_ATTEMPTS - 1):
        try:
            return write()
        except RuntimeError as exc:
            if not is_viser_event_race(exc):
                raise
    return write()  # the last attempt: its race is passed on
