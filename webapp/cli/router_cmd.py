"""`sopra router`: a Zenoh router for a lab network (docs/architecture.md, "Wire").

Servers, bridges and monitors on different machines connect to it (`--zenoh-connect
tcp/ROUTER:7447`) and find each other through it; it forwards every key of every robot.
Runs Zenoh's router mode from the Python package (no separate `zenohd` to install).
"""

from __future__ import annotations

import argparse
import signal
import socket
import sys
import threading

from hw.addresses import reachable_hosts
from webapp.cli.common import UsageError, stderr

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"


def resolve_port_zero(endpoint: str) -> str:
    """`proto/host:0` → the same with a port that is free now (so what is printed is true)."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if proto not in ("tcp", "udp") or port != "0":
        return endpoint
    kind = socket.SOCK_STREAM if proto == "tcp" else socket.SOCK_DGRAM
    with socket.socket(socket.AF_INET6 if host.startswith("[") else socket.AF_INET, kind) as s:
        s.bind((host.strip("[]"), 0))
        return f"{proto}/{host}:{s.getsockname()[1]}"


def reachable_at(endpoint: str) -> list[str]:
    """The endpoints other machines can use for a listening `endpoint` (a wildcard host
    becomes one per interface address)."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    return [f"{proto}/{h}:{port}" for h in reachable_hosts(host)]


def cmd_router(args: argparse.Namespace) -> int:
    from hw.session import SessionError, ZenohSettings, open_session

    listen = tuple(resolve_port_zero(e) for e in (args.listen or [DEFAULT_LISTEN]))
    try:
        settings = ZenohSettings(mode="router", listen=listen, connect=tuple(args.connect or ()))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    try:
        session = open_session(settings)
    except SessionError as exc:
        stderr(f"sopra: error: {exc}. Is another router listening there? Choose --listen.")
        return 1
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())

    def on_transport(event: object) -> None:
        transport = event.transport  # type: ignore[attr-defined]
        opened = str(event.kind).endswith("PUT")  # type: ignore[attr-defined]
        what = str(transport.whatami).rsplit(".", 1)[-1].lower()
        print(f"{'connected' if opened else 'gone'}: {what} {transport.zid}", flush=True)

    listener = session.info.declare_transport_events_listener(on_transport)
    print(f"sopra router: Zenoh router {session.info.zid()}", flush=True)
    for endpoint in listen:
        print(f"  listening on {endpoint}", flush=True)
        for other in reachable_at(endpoint):
            if other != endpoint:
                print(f"    reach it at --zenoh-connect {other}", flush=True)
    for endpoint in settings.connect:
        print(f"  connecting to {endpoint}", flush=True)
    print("  Ctrl-C stops it.", flush=True)
    try:
        stop.wait()
    finally:
        listener.undeclare()
        session.close()
    print("sopra router: stopped", file=sys.stderr, flush=True)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "router",
        help="a Zenoh router joining the lab's machines (servers, bridges, monitors)",
        description="Runs a Zenoh router. On a lab network, point every `sopra serve`, bridge "
        "and `sopra monitor` at it with --zenoh-connect tcp/ROUTER:7447; they find each "
        "other through it, and several robots (--robot) share it without crossing: each "
        "lives under its own key prefix sopra/<ID>. Prints its endpoints and every node "
        "that connects or leaves.",
    )
    p.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"endpoint to listen on, repeatable (default {DEFAULT_LISTEN}; port 0: any free)",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="another router to connect to, repeatable (default none)",
    )
    p.set_defaults(func=cmd_router)
