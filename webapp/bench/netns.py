"""Machines made of Linux network namespaces, for what needs more than one host: three
namespaces A ─veth─ B ─veth─ C, B forwarding IPv4, addresses in 10.213.0.0/16 only inside
them (`sopra bench --only remote`, tests/system/test_namespaces.py). Needs root or
CAP_NET_ADMIN and iproute2; `unavailable()` says why not."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path
from typing import IO

A_IP, B_A_IP, C_IP, B_C_IP = "10.213.1.1", "10.213.1.2", "10.213.2.1", "10.213.2.2"
"""A's address, B's toward A, C's, B's toward C."""


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=30)


def unavailable() -> str | None:
    """Why this machine cannot make the namespaces, or None."""
    if not sys.platform.startswith("linux"):
        return "network namespaces are Linux's"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    probe = f"sopraprobe{os.getpid()}"
    done = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if done.returncode != 0:
        return f"cannot create a network namespace here: {done.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


class Namespaces:
    """A, B, C; use as `with Namespaces() as lab:` (deleted, with their veths, at exit)."""

    def __init__(self) -> None:
        tag = uuid.uuid4().hex[:6]
        self.tag = tag
        self.names = {n: f"sopra{n}{tag}" for n in "ABC"}
        self._created: list[str] = []

    def __enter__(self) -> Namespaces:
        try:
            self._up()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def _up(self) -> None:
        a, b, c = (self.names[n] for n in "ABC")
        for name in (a, b, c):
            _ip("netns", "add", name)
            self._created.append(name)
            _ip("-n", name, "link", "set", "lo", "up")
        for side, left, left_ip, right_ip in (("a", a, A_IP, B_A_IP), ("c", c, C_IP, B_C_IP)):
            l_if, r_if = f"v{side}{self.tag}", f"v{side}b{self.tag}"
            _ip("link", "add", l_if, "type", "veth", "peer", "name", r_if)
            _ip("link", "set", l_if, "netns", left)
            _ip("link", "set", r_if, "netns", b)
            _ip("-n", left, "addr", "add", f"{left_ip}/24", "dev", l_if)
            _ip("-n", b, "addr", "add", f"{right_ip}/24", "dev", r_if)
            _ip("-n", left, "link", "set", l_if, "up")
            _ip("-n", b, "link", "set", r_if, "up")
            _ip("-n", left, "route", "add", "default", "via", right_ip)
        subprocess.run(
            ["ip", "netns", "exec", b, "sysctl", "-qw", "net.ipv4.ip_forward=1"],
            check=True,
            capture_output=True,
            timeout=30,
        )

    def close(self) -> None:
        for name in reversed(self._created):  # a namespace takes its veth ends with it
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=30)
        self._created.clear()

    def command(self, n: str, args: list[str]) -> list[str]:
        """argv running `python args…` inside namespace `n` with this interpreter."""
        return ["ip", "netns", "exec", self.names[n], sys.executable, *args]

    def popen(
        self, n: str, args: list[str], out: IO[bytes] | int | None, cwd: Path | None = None
    ) -> subprocess.Popen[bytes]:
        return subprocess.Popen(
            self.command(n, args), cwd=cwd, stdout=out, stderr=subprocess.STDOUT
        )
