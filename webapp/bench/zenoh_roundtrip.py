"""Round trip server → bridge → server over Zenoh, beside bare Zenoh ping-pong, in one run.

Ours: `Link.publish_valve_command` (validate, encode) → the echo process's `BridgeLink`
(decode, validate) → a thread publishes `ValveState` echoing the seq → `Link` (decode,
validate, hand-off to the asyncio loop). Baseline: raw bytes through a second pair of
sessions with the same thread hand-offs and no message layer. Pings alternate between the
two so both see the same machine load.

`python -m webapp.bench.zenoh_roundtrip echo --ours EP --bare EP --robot ID` is the echo process.
"""

from __future__ import annotations

import argparse
import asyncio
import queue
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np

from hw.keys import Keys
from hw.link import BridgeLink, Link
from hw.messages import ValveCommand, ValveState
from hw.session import ZenohSettings, open_session
from webapp.bench.children import end_by_stdin
from webapp.core.bridges import free_port


def _bare_keys(keys: Keys) -> tuple[str, str]:
    return f"{keys.prefix}/bench/ping", f"{keys.prefix}/bench/pong"


def run_echo(ours: str, bare: str, robot: str, n_channels: int) -> None:
    """Echo process: answer every valve command and every bare ping until stdin closes."""
    keys = Keys(robot)
    outbox: queue.SimpleQueue[Any] = queue.SimpleQueue()
    link = BridgeLink(
        ZenohSettings(connect=(ours,)),
        keys,
        n_channels,
        on_command=lambda cmd, _t: outbox.put(("ours", cmd)),
        mocap=False,
    )
    link.start()
    session = open_session(ZenohSettings(connect=(bare,)))
    ping, pong = _bare_keys(keys)
    pub = session.declare_publisher(pong, express=True)
    sub = session.declare_subscriber(ping, lambda s: outbox.put(("bare", s.payload.to_bytes())))

    def answer() -> None:
        while True:
            kind, item = outbox.get()
            if kind == "stop":
                return
            if kind == "bare":
                pub.put(item)
            else:
                link.publish_valve_state(
                    ValveState(seq=item.seq, t_ns=item.t_ns, pressure_pa=item.pressure_pa)
                )

    worker = threading.Thread(target=answer, daemon=True)
    worker.start()
    print("ready", flush=True)
    sys.stdin.read()  # the parent closes our stdin to stop us
    outbox.put(("stop", None))
    worker.join(2)
    sub.undeclare()
    pub.undeclare()
    session.close()
    link.close()


async def _measure(pings: int, n_channels: int, robot: str) -> dict[str, float]:
    loop = asyncio.get_running_loop()
    keys = Keys(robot)
    ours_ep = f"tcp/127.0.0.1:{free_port()}"
    bare_ep = f"tcp/127.0.0.1:{free_port()}"
    waiting: dict[str, asyncio.Future[int]] = {}

    def arrived(kind: str) -> None:
        fut = waiting.pop(kind, None)
        if fut is not None and not fut.done():
            fut.set_result(time.perf_counter_ns())

    link = Link(
        ZenohSettings(listen=(ours_ep,)),
        keys,
        n_channels,
        loop,
        on_valve_state=lambda _s, _t: arrived("ours"),
    )
    link.start()
    session = open_session(ZenohSettings(listen=(bare_ep,)))
    ping, pong = _bare_keys(keys)
    pub = session.declare_publisher(ping, express=True)
    sub = session.declare_subscriber(pong, lambda _s: loop.call_soon_threadsafe(arrived, "bare"))
    echo = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "webapp.bench.zenoh_roundtrip",
            "echo",
            "--ours",
            ours_ep,
            "--bare",
            bare_ep,
            "--robot",
            robot,
            "--channels",
            str(n_channels),
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert echo.stdout is not None
        await loop.run_in_executor(None, echo.stdout.readline)
        pressure = [0.0] * n_channels
        samples: dict[str, list[float]] = {"ours": [], "bare": []}

        async def once(kind: str, seq: int) -> float | None:
            fut: asyncio.Future[int] = loop.create_future()
            waiting[kind] = fut
            t0 = time.perf_counter_ns()
            if kind == "ours":
                link.publish_valve_command(
                    ValveCommand(
                        seq=seq, t_ns=time.time_ns(), pressure_pa=pressure, gripper_closed=False
                    )
                )
            else:
                pub.put(seq.to_bytes(8, "little"))
            try:
                t1 = await asyncio.wait_for(fut, 1.0)
            except TimeoutError:
                waiting.pop(kind, None)
                return None
            return (t1 - t0) / 1e3

        for kind in ("ours", "bare"):  # connections up and warm
            for seq in range(50):
                await once(kind, seq)
        for seq in range(pings):
            for kind in ("ours", "bare") if seq % 2 else ("bare", "ours"):
                us = await once(kind, 1000 + seq)
                if us is not None:
                    samples[kind].append(us)
    finally:
        end_by_stdin(echo, 5.0)
        sub.undeclare()
        pub.undeclare()
        session.close()
        link.close()
    ours, bare = np.array(samples["ours"]), np.array(samples["bare"])
    if ours.size == 0 or bare.size == 0:
        raise RuntimeError("no round trip completed: the echo process did not answer")
    return {
        "p50": float(np.median(ours)),
        "p99": float(np.percentile(ours, 99)),
        "baseline_p50": float(np.median(bare)),
        "baseline_p99": float(np.percentile(bare, 99)),
        "ratio_p50": float(np.median(ours) / np.median(bare)),
        "pings": int(min(ours.size, bare.size)),
        "lost": int(2 * pings - ours.size - bare.size),
    }


def bench_zenoh_roundtrip(pings: int = 1000, n_channels: int = 8, robot: str = "bench") -> dict:
    """`zenoh_roundtrip_us`: p50/p99 of ours and of bare Zenoh [µs], measured together."""
    return asyncio.run(_measure(pings, n_channels, robot))


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m webapp.bench.zenoh_roundtrip")
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("echo")
    p.add_argument("--ours", required=True)
    p.add_argument("--bare", required=True)
    p.add_argument("--robot", default="bench")
    p.add_argument("--channels", type=int, default=8)
    args = parser.parse_args()
    run_echo(args.ours, args.bare, args.robot, args.channels)


if __name__ == "__main__":
    main()
