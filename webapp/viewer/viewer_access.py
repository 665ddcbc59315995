"""`ViewerAccess`: the browsers of the 3D view under the same access rules as REST.

Each viser client is a lease client `viewer-<n>` (n: viser's client id, shown in that
browser's own panel). A drag of the target gizmo or a click on Reset, a task button or the
prismatic checkbox is a command: it renews that browser's lease (`lease_s`, as a
`POST /api/lease` would), or takes it when it is free, and is refused (with a notification
naming the holder) while another client — another browser or a REST script — holds it. A
browser that disconnects gives its lease back. With an operator token on this server, a
browser commands only after the token was typed into its own "Operator token" field. The
e-stop needs neither.

Called on viser's threads (the lease is thread-safe); per-client widgets are the only
client-scoped handles of the viewer.
"""

from __future__ import annotations

import contextlib
import threading

import viser

from webapp.core.access import token_matches
from webapp.core.lease import LeaseHeldError, describe
from webapp.core.runtime import Runtime

CLIENT_PREFIX = "viewer-"


def lease_client(client_id: int) -> str:
    """The lease's id of viser client `client_id`."""
    return f"{CLIENT_PREFIX}{client_id}"


def masked_input_style(field: viser.GuiTextHandle) -> str:
    """A <style> that draws `field`'s characters as dots, as a password field does (viser's
    text input has no password type): the input sits beside its label, whose `for` is the
    field's id (label → Text → Box → Flex, the Flex holding the input)."""
    uuid = field._impl.uuid
    return (
        f'<style>div:has(> div > p > label[for="{uuid}"]) input '
        "{ -webkit-text-security: disc; text-security: disc; }</style>"
    )


class ViewerAccess:
    """Per-browser identity, token entry and lease checks of one viewer."""

    def __init__(self, server: viser.ViserServer, runtime: Runtime) -> None:
        self.runtime = runtime
        self._lock = threading.Lock()
        self._authorized: set[int] = set()
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)

    @property
    def token_required(self) -> bool:
        return bool(self.runtime.settings.token)

    # --- viser's threads ---------------------------------------------------------------------
    def _on_connect(self, client: viser.ClientHandle) -> None:
        with client.gui.add_folder("Access", order=-1.0):
            client.gui.add_markdown(
                f"You are `{lease_client(client.client_id)}`. Your drags and buttons take "
                "the control lease; the status line shows who holds it."
            )
            if not self.token_required:
                return
            field = client.gui.add_text(
                "Operator token", "", hint="Needed to command; the e-stop works without it"
            )
            client.gui.add_html(masked_input_style(field))

        @field.on_update
        def _(event: viser.GuiEvent) -> None:
            self._check_token(client, field.value)

    def _check_token(self, client: viser.ClientHandle, given: str) -> None:
        token = self.runtime.settings.token or ""
        ok = token_matches(given, token)
        with self._lock:
            if ok:
                self._authorized.add(client.client_id)
            else:
                self._authorized.discard(client.client_id)
        if given:
            notify(
                client,
                "Operator token",
                "accepted: this browser may command" if ok else "wrong operator token",
                "green" if ok else "red",
            )

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._authorized.discard(client.client_id)
        self.runtime.lease.release_if_held(lease_client(client.client_id))

    def permit(self, client: viser.ClientHandle | None) -> str | None:
        """Take or renew the lease for `client`'s command; None if it may go ahead, else why
        not (one line for a notification)."""
        if client is None:
            return "no browser to attribute the command to"
        if self.token_required:
            with self._lock:
                authorized = client.client_id in self._authorized
            if not authorized:
                return "enter the operator token in the Access folder first"
        try:
            # like `POST /api/lease`: a full lease, renewed by every drag step and click
            self.runtime.take_lease(lease_client(client.client_id), f"browser {client.client_id}")
        except LeaseHeldError as exc:
            return str(exc)
        return None

    def status_line(self) -> str:
        """Who holds the control lease, for the shared status panel."""
        lease = self.runtime.lease
        held = lease.holder()
        if held is None:
            return "control: free (the next command takes it)"
        kind = "implicit " if held.implicit else ""
        return f"control: {describe(held)} · {kind}lease {lease.remaining_s(held):.0f} s left"


def notify(client: viser.ClientHandle | None, title: str, body: str, colour: str) -> None:
    """A notification for one browser (ephemeral; it may have gone)."""
    if client is None:
        return
    with contextlib.suppress(Exception):
        client.add_notification(title, body, color=colour, auto_close_seconds=5.0)
