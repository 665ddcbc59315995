"""`ControlLease` on a fake clock: one holder, heartbeats, expiry, implicit leases."""

from __future__ import annotations

import pytest

from webapp.core.lease import ControlLease, LeaseHeldError


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def lease(clock: Clock) -> ControlLease:
    return ControlLease(lease_s=5.0, implicit_s=1.0, clock=clock)


def test_one_holder_and_the_refusal_names_it(lease: ControlLease) -> None:
    """While alice holds the lease, bob can neither take it nor command; the error names
    alice and the time left."""
    first = lease.acquire("alice", "alice's laptop")
    assert lease.holder() == first and not first.implicit
    for attempt in (lease.acquire, lease.use, lease.release):
        with pytest.raises(LeaseHeldError) as info:
            attempt("bob")
        assert info.value.holder.client == "alice"
        assert "client 'alice' (alice's laptop) for 5.0 s more" in str(info.value)
    assert lease.holder() == first


def test_heartbeat_renews_and_silence_expires(lease: ControlLease, clock: Clock) -> None:
    """Heartbeats within `lease_s` keep the same lease; `lease_s` without one frees it."""
    first = lease.acquire("alice")
    for _ in range(10):
        clock.t += 4.0
        again = lease.acquire("alice")
        assert (again.lease_id, again.since_ns) == (first.lease_id, first.since_ns)
    clock.t += 4.999
    assert lease.holder() is not None
    clock.t += 0.002
    assert lease.holder() is None
    assert lease.acquire("bob").client == "bob"


def test_implicit_lease_is_short_and_commands_never_shorten_a_lease(
    lease: ControlLease, clock: Clock
) -> None:
    """A command on a free lease holds it for `implicit_s`; the holder's commands renew an
    explicit lease without making it implicit or shorter."""
    taken = lease.use("script")
    assert taken.implicit and lease.remaining_s(taken) == pytest.approx(1.0)
    with pytest.raises(LeaseHeldError):
        lease.use("bob")
    clock.t += 1.0
    assert lease.holder() is None
    lease.acquire("alice")
    clock.t += 1.0
    renewed = lease.use("alice")
    assert not renewed.implicit and lease.remaining_s(renewed) == pytest.approx(5.0)
    lease.release("alice")
    lease.use("script")
    promoted = lease.acquire("script")
    assert not promoted.implicit and lease.remaining_s(promoted) == pytest.approx(5.0)


def test_release(lease: ControlLease) -> None:
    """Only the holder releases; a free lease releases to False; a gone browser's lease is
    dropped without error."""
    assert lease.release("alice") is False
    lease.acquire("alice")
    assert lease.release("alice") is True and lease.holder() is None
    lease.acquire("viewer-3")
    lease.release_if_held("viewer-4")
    assert lease.holder() is not None
    lease.release_if_held("viewer-3")
    assert lease.holder() is None


def test_bad_arguments() -> None:
    """Lease times are positive; a client id is required."""
    with pytest.raises(ValueError):
        ControlLease(lease_s=0.0)
    with pytest.raises(ValueError):
        ControlLease().acquire("")
