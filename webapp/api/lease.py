"""`/api/lease`: the control lease, one commanding client at a time (`webapp.core.lease`).

`POST` takes or renews it (the heartbeat: repeat it well within `lease_s`), `DELETE` gives
it back, `GET` says who holds it. Commands from a client that does not hold it while
another one does answer 409 naming the holder. A client names itself with the
`X-Sopra-Client` header on commands (the `client` field here); without a name it is
`anonymous@<address>`, and a command on a free lease takes it implicitly for
`implicit_lease_s`. The 3D view's browsers take the same lease as `viewer-<n>`.
"""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, status

from webapp.api.deps import ClientDep, RuntimeDep, TokenDep, lease_conflict
from webapp.api.schemas import UNAUTHORIZED, ErrorPublic, LeaseAcquire, LeasePublic
from webapp.core.lease import ControlLease, LeaseHeldError

router = APIRouter(prefix="/lease", tags=["lease"])
_HELD = {409: {"model": ErrorPublic, "description": "another client holds the lease"}}


def lease_public(lease: ControlLease) -> LeasePublic:
    held = lease.holder()
    if held is None:
        return LeasePublic(held=False, lease_s=lease.lease_s)
    return LeasePublic(
        held=True,
        client=held.client,
        label=held.label,
        lease_id=held.lease_id,
        since_ns=held.since_ns,
        expires_in_s=round(lease.remaining_s(held), 3),
        implicit=held.implicit,
        lease_s=lease.lease_s,
    )


@router.get("", response_model=LeasePublic)
async def get_lease(runtime: RuntimeDep) -> LeasePublic:
    """Who holds the control lease, since when, and for how long more without a heartbeat."""
    return lease_public(runtime.lease)


@router.post(
    "",
    response_model=LeasePublic,
    dependencies=[TokenDep],
    responses={**UNAUTHORIZED, **_HELD},
)
async def acquire_lease(body: LeaseAcquire, runtime: RuntimeDep) -> LeasePublic:
    """Take the lease for `client`, or renew it (heartbeat) if `client` holds it already.
    Then send the same id in `X-Sopra-Client` with every command."""
    try:
        runtime.take_lease(body.client, body.label or "")
    except LeaseHeldError as exc:
        raise lease_conflict(exc) from None
    return lease_public(runtime.lease)


@router.delete(
    "",
    response_model=LeasePublic,
    dependencies=[TokenDep],
    responses={**UNAUTHORIZED, **_HELD},
)
async def release_lease(runtime: RuntimeDep, client: ClientDep) -> LeasePublic:
    """Give the lease back (the client named by `X-Sopra-Client`); a free lease stays free."""
    try:
        released = runtime.lease.release(client)
    except LeaseHeldError as exc:
        raise HTTPException(
            status.HTTP_409_CONFLICT, f"{exc}: only its holder can release it"
        ) from None
    if released:
        runtime.event("lease", f"control lease released by {client!r}")
    return lease_public(runtime.lease)
