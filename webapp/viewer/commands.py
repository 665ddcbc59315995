"""The viewer's requests to the runtime, handed to its asyncio loop from viser's threads.

Nothing here touches controller state: plain methods go through `Runtime.call`
(call_soon_threadsafe), coroutines through `asyncio.run_coroutine_threadsafe`. Each request
has a key ("target", "prismatic", …); the time it was applied on the loop is remembered, so
the viewer only re-syncs a widget from telemetry that was produced after its own request
took effect (no flicker back to the old value while the request is on its way).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import viser
from numpy.typing import NDArray

from webapp.core.recording import as_client
from webapp.core.runtime import Runtime
from webapp.viewer.viewer_access import lease_client

log = logging.getLogger(__name__)
VIEWER_CLIENT = "viewer"
"""The recorder's label of commands from the 3D view when the browser is not known."""


def recorded_as(client: viser.ClientHandle | None) -> str:
    """The recorder's label of a browser's commands: its lease client `viewer-<n>`."""
    return VIEWER_CLIENT if client is None else lease_client(client.client_id)


class Commands:
    """Requests to one `Runtime` from any thread; thread-safe."""

    def __init__(self, runtime: Runtime) -> None:
        self.runtime = runtime
        self._lock = threading.Lock()
        self._in_flight: dict[str, int] = {}
        self._applied_ns: dict[str, int] = {}

    # --- bookkeeping ------------------------------------------------------------------------
    def _begin(self, key: str) -> None:
        with self._lock:
            self._in_flight[key] = self._in_flight.get(key, 0) + 1

    def _end(self, key: str) -> None:
        with self._lock:
            self._in_flight[key] = max(0, self._in_flight.get(key, 0) - 1)
            self._applied_ns[key] = time.time_ns()

    def in_flight(self, key: str) -> int:
        """Requests of `key` sent but not yet applied on the loop."""
        with self._lock:
            return self._in_flight.get(key, 0)

    def settled(self, key: str, state_t_ns: int) -> bool:
        """Whether telemetry stamped `state_t_ns` [ns] already reflects every `key` request."""
        with self._lock:
            return self._in_flight.get(key, 0) == 0 and state_t_ns > self._applied_ns.get(key, 0)

    # --- requests ---------------------------------------------------------------------------
    def call(
        self, key: str, fn: Callable[..., Any], *args: Any, client: str = VIEWER_CLIENT
    ) -> bool:
        """Run `fn(*args)` on the loop (errors become runtime events), recorded as sent by
        `client`; False if the loop is gone."""
        self._begin(key)

        def job() -> None:
            try:
                with as_client(client):
                    fn(*args)
            finally:
                self._end(key)

        try:
            self.runtime.call(job)
        except (AssertionError, RuntimeError) as exc:  # loop not started or already closed
            self._end(key)
            log.warning("viewer request %s dropped: %s", key, exc)
            return False
        return True

    def set_target(
        self,
        position_m: NDArray[np.float64],
        on_done: Callable[[concurrent.futures.Future[None]], None],
        client: str = VIEWER_CLIENT,
    ) -> bool:
        """Ask for a new tip target [m] (reachability checked); `on_done(future)` runs on the
        loop thread once the runtime accepted or refused it. False if it could not be sent."""
        loop = self.runtime.loop
        if loop is None or loop.is_closed():
            return False
        self._begin("target")
        target = np.array(position_m, dtype=float)

        async def labelled() -> None:
            with as_client(client):
                await self.runtime.set_target(target)

        try:
            future = asyncio.run_coroutine_threadsafe(labelled(), loop)
        except RuntimeError as exc:
            self._end("target")
            log.warning("viewer target request dropped: %s", exc)
            return False

        def done(f: concurrent.futures.Future[None]) -> None:
            self._end("target")
            on_done(f)

        future.add_done_callback(done)
        return True
