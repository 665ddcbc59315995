"""This machine's network addresses, for telling other machines how to reach a listener."""

from __future__ import annotations

import fcntl
import ipaddress
import re
import socket
import struct

_SIOCGIFADDR = 0x8915
WILDCARD_HOSTS = ("0.0.0.0", "::", "[::]", "")
_HOSTNAME = re.compile(
    r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*"
)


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


def machine_id() -> str:
    """This machine's identity (systemd's /etc/machine-id, else the host name): tells a
    browser whether another server runs on the machine it reached this one on."""
    for path in ("/etc/machine-id", "/var/lib/dbus/machine-id"):
        try:
            with open(path) as f:
                if value := f.read().strip():
                    return value
        except OSError:
            continue
    return socket.gethostname()


def valid_host(host: str) -> bool:
    """An IP address or a DNS host name (what another server may advertise as its host)."""
    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        return bool(_HOSTNAME.fullmatch(host)) and len(host) <= 253


def reachable_hosts(host: str) -> list[str]:
    """The hosts other machines can use for a listener bound to `host` (a wildcard becomes
    every interface address)."""
    if host in WILDCARD_HOSTS:
        return interface_addresses() or ["127.0.0.1"]
    return [host]
