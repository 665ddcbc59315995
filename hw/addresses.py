"""This machine's network addresses, for telling other machines how to reach a listener."""

from __future__ import annotations

import fcntl
import socket
import struct

_SIOCGIFADDR = 0x8915
WILDCARD_HOSTS = ("0.0.0.0", "::", "[::]", "")


def interface_addresses() -> list[str]:
    """IPv4 addresses of this machine's interfaces (Linux), loopback last."""
    out = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _index, name in socket.if_nameindex():
            request = struct.pack("256s", name[:15].encode())
            try:
                packed = fcntl.ioctl(s.fileno(), _SIOCGIFADDR, request)
            except OSError:  # no IPv4 address on this interface
                continue
            out.append(socket.inet_ntoa(packed[20:24]))
    return sorted(out, key=lambda a: a.startswith("127."))


def reachable_hosts(host: str) -> list[str]:
    """The hosts other machines can use for a listener bound to `host` (a wildcard becomes
    every interface address)."""
    if host in WILDCARD_HOSTS:
        return interface_addresses() or ["127.0.0.1"]
    return [host]
