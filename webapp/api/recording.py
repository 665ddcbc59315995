"""ASGI middleware `RecordRequests`: names the client of every request for the recorder and
records each mutating request (method, path, status, client, duration) on `api/requests`.

The client label is `rest <X-Sopra-Client>` (or `rest anonymous@<address>:<port>`), and an
optional `X-Client-Seq` header (the client's own command counter) travels with it; both are
set as context variables (`webapp.core.recording.as_client`), so the commands the runtime records
while handling the request carry them.
"""

from __future__ import annotations

import time

from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from webapp.api.deps import CLIENT_HEADER
from webapp.core.recording import Recorder, RequestRecord, as_client

CLIENT_SEQ_HEADER = "X-Client-Seq"
MUTATING = {"POST", "PUT", "PATCH", "DELETE"}


def request_client(scope: Scope) -> tuple[str, int | None]:
    """The recorder's label of a request's client and its seq header (None when absent)."""
    headers = Headers(scope=scope)
    name = headers.get(CLIENT_HEADER.lower())
    if not name:
        host, port = scope.get("client") or ("unknown", 0)
        name = f"anonymous@{host}:{port}"
    raw = headers.get(CLIENT_SEQ_HEADER.lower(), "")
    seq = int(raw) if raw.isdigit() and len(raw) < 19 else None
    return f"rest {name[:64]}", seq


class RecordRequests:
    """Attributes commands to their REST client; records mutating requests."""

    def __init__(self, app: ASGIApp, recorder: Recorder) -> None:
        self.app = app
        self.recorder = recorder

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        client, seq = request_client(scope)
        method = scope["method"]
        status = 500
        t0 = time.monotonic()

        async def send_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            with as_client(client, seq):
                await self.app(scope, receive, send_status)
        finally:
            if method in MUTATING:
                self.recorder.record(
                    "api/requests",
                    RequestRecord(
                        method=method,
                        path=scope["path"],
                        status=status,
                        client=client,
                        client_seq=seq,
                        duration_s=time.monotonic() - t0,
                    ),
                )
