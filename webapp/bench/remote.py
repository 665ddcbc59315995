"""Telemetry latency to another machine, through `sopra router` and without it, in one run.

Three network namespaces (webapp/bench/netns.py) stand for three machines: A publishes
`telemetry/state` as the server does (`Link.publish_telemetry`, 50 Hz, stamped with the wall
clock at publication), B runs `sopra router`, C runs two subscribers at once: a Zenoh client
of the router, and a client of A directly (its IP packets forwarded by B, no Zenoh in
between). The namespaces share one kernel clock, so receive time − stamp is the latency.
Without namespaces (no root) the same three roles run on loopback, and the report says so.

`python -m webapp.bench.remote publish|subscribe …` are the roles' processes.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from hw.keys import Keys
from hw.session import ZenohSettings
from webapp.core.bridges import free_port, stop_children

ROBOT = "benchremote"
RATE_HZ = 50.0
ROUTER_PORT, DIRECT_PORT = 7447, 7448


def run_publisher(connect: str, listen: str, seconds: float) -> None:
    """Publish telemetry states at RATE_HZ for `seconds` through the server's `Link`."""
    from hw.link import Link
    from hw.messages import TelemetryState

    async def main() -> None:
        link = Link(
            ZenohSettings(listen=(listen,), connect=(connect,)),
            Keys(ROBOT),
            8,
            asyncio.get_running_loop(),
        )
        link.start()
        try:
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                link.publish_telemetry(
                    TelemetryState(
                        t_ns=time.time_ns(),
                        q=[0.0] * 5,
                        q_dot=[0.0] * 5,
                        tip_position_m=[0.0, 0.0, -0.3],
                        target_position_m=[0.0, 0.0, -0.3],
                        tip_error_m=0.0,
                        pressure_pa=[0.0] * 8,
                        mode="holding",
                    )
                )
                await asyncio.sleep(1.0 / RATE_HZ)
        finally:
            link.close()

    asyncio.run(main())


def run_subscriber(connect: str, seconds: float) -> None:
    """As a Zenoh client of `connect`, print the latencies of `seconds` of telemetry (JSON)."""
    from hw.messages import decode_telemetry_state
    from hw.session import open_session

    latencies_us: list[float] = []

    def on_sample(sample: Any) -> None:
        now = time.time_ns()
        state = decode_telemetry_state(sample.payload.to_bytes(), 8)
        latencies_us.append((now - state.t_ns) / 1e3)

    session = open_session(ZenohSettings(mode="client", connect=(connect,)))
    sub = session.declare_subscriber(Keys(ROBOT).telemetry_state, on_sample)
    time.sleep(seconds)
    sub.undeclare()
    session.close()
    print(json.dumps(latencies_us), flush=True)


def _figures(latencies_us: list[float], skip: int) -> dict[str, float]:
    values = np.array(latencies_us[skip:] or [float("nan")])
    return {
        "samples": int(values.size),
        "p50": float(np.percentile(values, 50)),
        "p99": float(np.percentile(values, 99)),
    }


def bench_remote(seconds: float = 10.0) -> dict[str, Any]:
    """Latency [µs] of telemetry to another machine through the router and directly, one run."""
    from webapp.bench import netns

    reason = netns.unavailable()
    root = Path(__file__).resolve().parents[2]
    with contextlib.ExitStack() as stack:
        if reason is None:
            lab = stack.enter_context(netns.Namespaces())
            where = "network namespaces A (publisher) ─ B (router) ─ C (subscribers)"
            a_ip, b_a, b_c = netns.A_IP, netns.B_A_IP, netns.B_C_IP

            def argv(n: str, args: list[str]) -> list[str]:
                return lab.command(n, args)
        else:
            where = f"loopback, one machine ({reason})"
            a_ip = b_a = b_c = "127.0.0.1"

            def argv(n: str, args: list[str]) -> list[str]:
                return [sys.executable, *args]

        router_port = ROUTER_PORT if reason is None else free_port()
        direct_port = DIRECT_PORT if reason is None else free_port()
        procs: list[subprocess.Popen[bytes]] = []
        stack.callback(stop_children, procs)
        listen = f"tcp/0.0.0.0:{router_port}" if reason is None else f"tcp/127.0.0.1:{router_port}"
        router = subprocess.Popen(
            argv("B", ["-m", "webapp.cli", "router", "--listen", listen]),
            cwd=root,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        procs.append(router)
        assert router.stdout is not None
        while b"listening on" not in router.stdout.readline():
            if router.poll() is not None:
                raise RuntimeError("sopra router did not start")
        total_s = seconds + 4.0
        direct_listen = f"tcp/{a_ip if reason is None else '127.0.0.1'}:{direct_port}"
        procs.append(
            subprocess.Popen(
                argv(
                    "A",
                    [
                        *["-m", "webapp.bench.remote", "publish"],
                        *["--connect", f"tcp/{b_a}:{router_port}", "--listen", direct_listen],
                        *["--seconds", str(total_s + 2.0)],
                    ],
                ),
                cwd=root,
            )
        )
        time.sleep(1.5)  # the publisher's session is up and has joined the router
        subscribers = {
            name: subprocess.Popen(
                argv(
                    "C",
                    [
                        "-m",
                        "webapp.bench.remote",
                        "subscribe",
                        "--connect",
                        endpoint,
                        "--seconds",
                        str(total_s),
                    ],
                ),
                cwd=root,
                stdout=subprocess.PIPE,
            )
            for name, endpoint in (
                ("through_router", f"tcp/{b_c}:{router_port}"),
                ("direct", f"tcp/{a_ip}:{direct_port}"),
            )
        }
        procs += subscribers.values()
        out: dict[str, Any] = {"where": where, "rate_hz": RATE_HZ, "seconds": seconds}
        skip = int(2.0 * RATE_HZ)  # the first two seconds: routes settling
        for name, proc in subscribers.items():
            stdout, _ = proc.communicate(timeout=total_s + 60)
            out[name] = _figures(json.loads(stdout or b"[]"), skip)
    out["ratio_p99"] = out["through_router"]["p99"] / out["direct"]["p99"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m webapp.bench.remote")
    sub = parser.add_subparsers(dest="role", required=True)
    p = sub.add_parser("publish")
    p.add_argument("--connect", required=True)
    p.add_argument("--listen", required=True)
    p.add_argument("--seconds", type=float, required=True)
    p = sub.add_parser("subscribe")
    p.add_argument("--connect", required=True)
    p.add_argument("--seconds", type=float, required=True)
    args = parser.parse_args()
    if args.role == "publish":
        run_publisher(args.connect, args.listen, args.seconds)
    else:
        run_subscriber(args.connect, args.seconds)


if __name__ == "__main__":
    main()
