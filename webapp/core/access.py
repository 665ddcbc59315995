"""Who may command the served arm: the binding rule for the operator token.

On a loopback address the server trusts the machine it runs on: no token unless `--token`
is given. Bound anywhere else (`--host 0.0.0.0`, a LAN address, a host name), mutating
requests always need the operator token: `--token`, or one generated here and printed once
at start-up. Reading (state, scene, tasks, telemetry) stays open; the e-stop never needs it.
"""

from __future__ import annotations

import hmac
import ipaddress
import secrets
from typing import NamedTuple

TOKEN_BYTES = 24
"""Entropy of a generated token [bytes] (32 URL-safe characters)."""


class OperatorToken(NamedTuple):
    token: str | None
    """None: no token needed (loopback without `--token`)."""
    generated: bool
    """Made here (print it once; it is not stored anywhere)."""


def token_matches(given: str, token: str) -> bool:
    """Whether a client's token is the operator token (constant-time; empty never matches)."""
    return bool(given) and hmac.compare_digest(given.encode(), token.encode())


def is_loopback(host: str) -> bool:
    """Whether binding `host` keeps the server on this machine (127.0.0.0/8, ::1, localhost)."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to a public interface


def operator_token(host: str, token: str | None) -> OperatorToken:
    """The token a server bound to `host` requires, given `--token` (None if not given)."""
    if token is not None and not token.strip():
        raise ValueError("--token must not be empty")
    if token is not None:
        return OperatorToken(token, False)
    if is_loopback(host):
        return OperatorToken(None, False)
    return OperatorToken(secrets.token_urlsafe(TOKEN_BYTES), True)


def check_origin(origin: str) -> str:
    """A `--cors-origin` value as browsers send it (`https://host[:port]`, no path) or `*`."""
    if origin == "*":
        return origin
    scheme, sep, rest = origin.partition("://")
    if scheme not in ("http", "https") or not sep or not rest or "/" in rest or " " in rest:
        raise ValueError(
            f"--cors-origin must look like https://host[:port] (no path, no trailing /), "
            f"got {origin!r}"
        )
    return origin
