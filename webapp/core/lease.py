"""`ControlLease`: one commanding client at a time, with a heartbeat that expires.

A client is a string id: a REST client names itself with the `X-Sopra-Client` header (or is
`anonymous@<address>` without it), a browser of the 3D view is `viewer-<n>` (viser's client
id). The rules, shared by REST and the viewer:

- `acquire(client)` takes the lease when it is free (or expired) or renews it when `client`
  holds it already (that is the heartbeat); it raises `LeaseHeldError` naming the holder
  when another client holds it. A lease lapses `lease_s` after its last heartbeat.
- `use(client)` is what every command does: a free lease is taken as an *implicit* lease of
  `implicit_s` (so a script that never asks still has the arm for the moment it commands);
  the holder renews its own lease; anyone else gets `LeaseHeldError`.
- `release(client)` gives it back (only the holder can; releasing a free lease is a no-op).

The lease coordinates operators who share the operator token; it is not authentication (a
client id is not a secret). The e-stop ignores the lease. Thread-safe: REST handlers call it
on the main loop, the viewer on viser's threads.
"""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Callable
from typing import NamedTuple

LEASE_S = 5.0
"""An explicit lease lapses this long after its last heartbeat [s]."""
IMPLICIT_LEASE_S = 1.0
"""A lease taken by a command without `acquire` lapses this long after the command [s]."""


class Lease(NamedTuple):
    """Who holds the control lease."""

    lease_id: str
    client: str
    label: str
    """What the client said it is (free text, shown to other operators)."""
    since_ns: int
    """Wall time the lease was taken [ns]."""
    expires_s: float
    """Monotonic time it lapses without a heartbeat [s]."""
    implicit: bool
    """Taken by a command rather than by `acquire`."""


class LeaseHeldError(Exception):
    """Another client holds the lease (REST: 409)."""

    def __init__(self, holder: Lease, remaining_s: float) -> None:
        self.holder = holder
        self.remaining_s = remaining_s
        super().__init__(f"control lease held by {describe(holder)} for {remaining_s:.1f} s more")


def describe(lease: Lease) -> str:
    """`client 'alice' (label)` for messages."""
    label = f" ({lease.label})" if lease.label and lease.label != lease.client else ""
    return f"client {lease.client!r}{label}"


class ControlLease:
    """The one control lease of a runtime.

    Args:
        lease_s: Lifetime of an explicit lease after its last heartbeat [s].
        implicit_s: Lifetime of a lease a command takes implicitly [s].
        clock: Monotonic clock [s] (tests pass a fake one).
    """

    def __init__(
        self,
        lease_s: float = LEASE_S,
        implicit_s: float = IMPLICIT_LEASE_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (lease_s > 0.0 and implicit_s > 0.0):
            raise ValueError(f"lease times must be positive, got {lease_s} and {implicit_s}")
        self.lease_s = lease_s
        self.implicit_s = implicit_s
        self._clock = clock
        self._lock = threading.Lock()
        self._lease: Lease | None = None

    def _current(self, now: float) -> Lease | None:
        if self._lease is not None and now >= self._lease.expires_s:
            self._lease = None
        return self._lease

    def holder(self) -> Lease | None:
        """The current lease, or None when nobody holds it."""
        with self._lock:
            return self._current(self._clock())

    def remaining_s(self, lease: Lease) -> float:
        """Time until `lease` lapses without a heartbeat [s] (0 when it has)."""
        return max(0.0, lease.expires_s - self._clock())

    def acquire(self, client: str, label: str = "") -> Lease:
        """Take or renew the lease for `client` (a heartbeat); raises LeaseHeldError."""
        return self._take(client, label, implicit=False)

    def use(self, client: str, label: str = "") -> Lease:
        """A command from `client`: renew its lease or take an implicit one when free."""
        return self._take(client, label, implicit=True)

    def _take(self, client: str, label: str, implicit: bool) -> Lease:
        if not client:
            raise ValueError("a client id is required")
        with self._lock:
            now = self._clock()
            held = self._current(now)
            if held is not None and held.client != client:
                raise LeaseHeldError(held, held.expires_s - now)
            if held is None:
                lease_id, since_ns, label = secrets.token_hex(8), time.time_ns(), label or client
            else:
                lease_id, since_ns, label = held.lease_id, held.since_ns, label or held.label
                # A command by the holder of an explicit lease keeps it explicit.
                implicit = implicit and held.implicit
            life = self.implicit_s if implicit else self.lease_s
            expires = now + life
            if held is not None:
                expires = max(expires, held.expires_s)  # a command never shortens a lease
            self._lease = Lease(lease_id, client, label, since_ns, expires, implicit)
            return self._lease

    def release(self, client: str) -> bool:
        """Give the lease back; False when it was free. Raises LeaseHeldError when another
        client holds it."""
        with self._lock:
            now = self._clock()
            held = self._current(now)
            if held is None:
                return False
            if held.client != client:
                raise LeaseHeldError(held, held.expires_s - now)
            self._lease = None
            return True

    def release_if_held(self, client: str) -> None:
        """Drop `client`'s lease if it holds one (a browser that disconnected)."""
        with self._lock:
            if self._lease is not None and self._lease.client == client:
                self._lease = None
