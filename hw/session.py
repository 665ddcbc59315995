"""Zenoh session settings and opening (peer mode, multicast scouting off by default)."""

import ipaddress
import json
import re
from dataclasses import dataclass
from typing import Final

import zenoh

DEFAULT_ENDPOINT: Final = "tcp/127.0.0.1:7447"
MODES: Final = ("peer", "client", "router")
_IP_PROTOCOLS: Final = ("tcp", "udp", "tls", "quic", "ws")
_PATH_PROTOCOLS: Final = ("unixsock-stream", "unixpipe", "serial", "vsock")
_ENDPOINT: Final = re.compile(
    r"^(?P<proto>[a-z][a-z0-9-]*)/(?P<addr>[^?#]+)(?P<meta>\?[^#]*)?(?P<cfg>#.*)?$"
)
_HOSTNAME: Final = re.compile(r"^[A-Za-z0-9]([A-Za-z0-9-]*[A-Za-z0-9])?(\.[A-Za-z0-9-]+)*$")


class SessionError(RuntimeError):
    """A Zenoh session could not be opened (e.g. the listen port is busy)."""


def validate_endpoint(endpoint: str, *, listen: bool = False) -> str:
    """Return `endpoint` if it reads `<proto>/<host>:<port>` (or a path), else raise ValueError.

    listen: port 0 (any free port) is allowed only for listening endpoints.
    """
    hint = f"expected e.g. {DEFAULT_ENDPOINT!r}"
    if not isinstance(endpoint, str):
        raise ValueError(f"Zenoh endpoint must be a string, got {type(endpoint).__name__}")
    m = _ENDPOINT.match(endpoint)
    if m is None:
        raise ValueError(f"bad Zenoh endpoint {endpoint!r}: {hint}")
    proto, addr = m["proto"], m["addr"]
    if proto in _PATH_PROTOCOLS:
        return endpoint
    if proto not in _IP_PROTOCOLS:
        known = ", ".join(_IP_PROTOCOLS + _PATH_PROTOCOLS)
        raise ValueError(f"bad Zenoh endpoint {endpoint!r}: unknown protocol {proto!r} ({known})")
    host, sep, port = addr.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"bad Zenoh endpoint {endpoint!r}: address must be <host>:<port>; {hint}")
    if not (0 if listen else 1) <= int(port) <= 65535:
        raise ValueError(f"bad Zenoh endpoint {endpoint!r}: port {port} out of range")
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise ValueError(f"bad Zenoh endpoint {endpoint!r}: bad IPv6 address") from None
    elif re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise ValueError(f"bad Zenoh endpoint {endpoint!r}: bad IPv4 address") from None
    elif not _HOSTNAME.match(host):
        raise ValueError(f"bad Zenoh endpoint {endpoint!r}: bad host {host!r}")
    return endpoint


@dataclass(frozen=True)
class ZenohSettings:
    """How to join the Zenoh network.

    mode: "peer" (default), "client" (needs a router) or "router".
    listen: endpoints to listen on, e.g. ("tcp/127.0.0.1:7447",); none by default.
    connect: endpoints to connect to; a peer keeps retrying in the background.
    multicast_scouting: discover peers by UDP multicast (off: only explicit endpoints).
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"Zenoh mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        for name in ("listen", "connect"):
            value = getattr(self, name)
            if isinstance(value, str):
                raise ValueError(f"{name} must be a sequence of endpoints, not one string")
            object.__setattr__(self, name, tuple(value))
            for endpoint in getattr(self, name):
                validate_endpoint(endpoint, listen=name == "listen")
        if not isinstance(self.multicast_scouting, bool):
            raise ValueError("multicast_scouting must be a bool")

    @classmethod
    def server(cls, listen: str = DEFAULT_ENDPOINT) -> "ZenohSettings":
        """The server's default: peer listening on `listen`."""
        return cls(listen=(listen,))

    @classmethod
    def bridge(cls, connect: str = DEFAULT_ENDPOINT) -> "ZenohSettings":
        """A bridge's default: peer connecting to the server at `connect`."""
        return cls(connect=(connect,))

    def to_config(self) -> zenoh.Config:
        """The zenoh.Config of these settings."""
        config = zenoh.Config()
        # Always set both lists: zenoh's peer default would listen on tcp/[::]:0 otherwise.
        config.insert_json5("mode", json.dumps(self.mode))
        config.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        config.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        return config


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a Zenoh session; raise SessionError with zenoh's reason when that fails.

    Blocks for up to ~0.5 s (zenoh's peer scouting delay) when connecting.
    """
    try:
        config = settings.to_config()
        return zenoh.open(config)
    except zenoh.ZError as e:
        raise SessionError(
            f"could not open Zenoh session (mode={settings.mode}, listen={list(settings.listen)}, "
            f"connect={list(settings.connect)}): {e}"
        ) from e
