"""`sopra bench soak --minutes N`: the served system under steady use for a long time.

A real `sopra serve` (simulated plant) runs with 4 viewer clients reading every frame, an
API client polling `GET /api/state` at `poll_hz` and an operator moving the target every
`move_s` (small steps around the start pose, so the controller works). Every `interval_s`
a row is taken: the server's resident memory (serve process and bridge child), the control
loop's deadline misses in that interval, its mocap→command latency (p50/p99 over the
loop's recent window) and the API's request latency in that interval. Flat means: memory
growth per minute, and misses and latencies of the last rows against the first.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from webapp.bench.api_load import VIEWER_CLIENTS, _get, _viewer_client, served

TARGETS_M = np.array(
    [[0.0, 0.0, -0.31], [0.03, 0.0, -0.31], [0.0, 0.03, -0.32], [-0.03, 0.0, -0.30]]
)
"""The operator's targets, visited in turn [m] (inside the workspace, prismatic on)."""


def _rss_mb(pid: int) -> float:
    """Resident memory of a process and its children [MB] (0 when it is gone)."""
    total = 0.0
    pids = [pid]
    children = Path(f"/proc/{pid}/task/{pid}/children")
    if children.exists():
        pids += [int(p) for p in children.read_text().split()]
    for p in pids:
        status = Path(f"/proc/{p}/status")
        if not status.exists():
            continue
        for line in status.read_text().splitlines():
            if line.startswith("VmRSS:"):
                total += float(line.split()[1]) / 1024.0
    return total


class _Api:
    """One keep-alive HTTP/1.1 connection to the server."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def request(self, method: str, path: str, body: dict[str, Any] | None = None) -> Any:
        try:
            return await self._request(method, path, body)
        except (asyncio.IncompleteReadError, ConnectionError):
            # uvicorn closes connections idle for 5 s: reconnect once
            self.close()
            return await self._request(method, path, body)

    async def _request(self, method: str, path: str, body: dict[str, Any] | None) -> Any:
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection("127.0.0.1", self.port)
        assert self.reader is not None
        data = json.dumps(body).encode() if body is not None else b""
        head = f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: {len(data)}\r\n"
        if body is not None:
            head += "Content-Type: application/json\r\n"
        status, payload = await _get(self.reader, self.writer, (head + "\r\n").encode() + data)
        return status, json.loads(payload) if payload else None

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        self.reader = self.writer = None


async def _soak(
    api_port: int,
    viser_port: int,
    server_pid: int,
    minutes: float,
    interval_s: float,
    poll_hz: float,
    move_s: float,
    say: Callable[[str], None],
) -> list[dict[str, Any]]:
    stop = asyncio.Event()
    received: list[int] = []
    clients = [
        asyncio.create_task(_viewer_client(viser_port, stop, received))
        for _ in range(VIEWER_CLIENTS)
    ]
    poller, operator, sampler = _Api(api_port), _Api(api_port), _Api(api_port)
    latencies: list[float] = []
    errors = 0

    async def poll() -> None:
        nonlocal errors
        period = 1.0 / poll_hz
        next_t = time.monotonic()
        while not stop.is_set():
            t0 = time.perf_counter()
            status, _ = await poller.request("GET", "/api/state")
            latencies.append(time.perf_counter() - t0)
            errors += status != 200
            next_t += period
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))

    async def operate() -> None:
        nonlocal errors
        k = 0
        while not stop.is_set():
            target = TARGETS_M[k % len(TARGETS_M)].tolist()
            status, _ = await operator.request("PUT", "/api/target", {"position_m": target})
            errors += status != 200
            k += 1
            await asyncio.sleep(move_s)

    rows: list[dict[str, Any]] = []
    workers = [asyncio.create_task(poll()), asyncio.create_task(operate())]
    try:
        await asyncio.sleep(2.0)
        _, state = await sampler.request("GET", "/api/state")
        steps0, misses0 = state["loop"]["steps"], state["loop"]["misses"]
        t_start = time.monotonic()
        end = t_start + 60.0 * minutes
        while time.monotonic() < end:
            await asyncio.sleep(min(interval_s, max(0.0, end - time.monotonic())))
            if any(c.done() for c in clients + workers):
                for c in clients + workers:
                    if c.done():
                        c.result()
            _, state = await sampler.request("GET", "/api/state")
            loop = state["loop"]
            window = np.array(latencies) * 1e3
            latencies.clear()
            steps, misses = loop["steps"] - steps0, loop["misses"] - misses0
            steps0, misses0 = loop["steps"], loop["misses"]
            row = {
                "t_s": time.monotonic() - t_start,
                "rss_mb": _rss_mb(server_pid),
                "steps": steps,
                "misses": misses,
                "miss_fraction": misses / steps if steps else 0.0,
                "mocap_to_command_us_p50": loop["mocap_to_command_us"]["p50"],
                "mocap_to_command_us_p99": loop["mocap_to_command_us"]["p99"],
                "api_ms_p50": float(np.percentile(window, 50)) if window.size else None,
                "api_ms_p99": float(np.percentile(window, 99)) if window.size else None,
                "api_requests": int(window.size),
                "errors": errors,
                "mode": state["mode"],
            }
            rows.append(row)
            say(
                f"{row['t_s']:7.0f} s  rss {row['rss_mb']:6.1f} MB  misses "
                f"{row['miss_fraction']:6.2%}  mocap→cmd p99 "
                f"{row['mocap_to_command_us_p99'] / 1e3:5.1f} ms  api p99 "
                f"{row['api_ms_p99'] or 0:5.1f} ms  mode {row['mode']}"
            )
    finally:
        stop.set()
        for w in workers:
            w.cancel()
        await asyncio.gather(*workers, *clients, return_exceptions=True)
        for api in (poller, operator, sampler):
            api.close()
    return rows


def _trend(rows: list[dict[str, Any]], key: str) -> dict[str, float | None]:
    """The first and last third's median of a column, and their ratio."""
    values = [r[key] for r in rows if r[key] is not None]
    if len(values) < 3:
        return {"first": None, "last": None, "ratio": None}
    third = max(1, len(values) // 3)
    first, last = float(np.median(values[:third])), float(np.median(values[-third:]))
    return {"first": first, "last": last, "ratio": last / first if first else None}


def bench_soak(
    minutes: float,
    interval_s: float = 30.0,
    poll_hz: float = 100.0,
    move_s: float = 3.0,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run the soak; rows per interval and a summary of the trends."""
    say = progress or (lambda _m: None)
    with served("benchsoak") as (pid, api_port, viser_port, _startup):
        say(
            f"soak: {minutes:g} min, {VIEWER_CLIENTS} viewer clients, GET /api/state at "
            f"{poll_hz:g} Hz, a new target every {move_s:g} s; a row every {interval_s:g} s"
        )
        rows = asyncio.run(
            _soak(api_port, viser_port, pid, minutes, interval_s, poll_hz, move_s, say)
        )
    rss = [r["rss_mb"] for r in rows]
    t_min = [r["t_s"] / 60.0 for r in rows]
    slope = float(np.polyfit(t_min, rss, 1)[0]) if len(rows) >= 2 else None
    steps = sum(r["steps"] for r in rows)
    misses = sum(r["misses"] for r in rows)
    return {
        "minutes": minutes,
        "rows": rows,
        "rss_mb_first": rss[0] if rss else None,
        "rss_mb_last": rss[-1] if rss else None,
        "rss_growth_mb_per_min": slope,
        "deadline_miss_fraction": misses / steps if steps else 0.0,
        "miss_fraction_trend": _trend(rows, "miss_fraction"),
        "mocap_to_command_us_p99_trend": _trend(rows, "mocap_to_command_us_p99"),
        "api_ms_p99_trend": _trend(rows, "api_ms_p99"),
        "errors": rows[-1]["errors"] if rows else 0,
    }


def format_report(result: dict[str, Any]) -> str:
    """The soak's figures for a person: memory, misses and latency trends."""
    lines: list[str] = []
    out = lines.append
    growth = result["rss_growth_mb_per_min"]
    out(
        f"soak {result['minutes']:g} min (sopra serve, simulated plant, 4 viewer clients, "
        f"GET /api/state at 100 Hz, a target move every 3 s)"
    )
    out(
        f"  memory {result['rss_mb_first']:.1f} → {result['rss_mb_last']:.1f} MB "
        f"({growth:+.2f} MB/min)"
        if growth is not None
        else "  memory: too few rows"
    )
    out(f"  deadline misses {result['deadline_miss_fraction']:.3%} overall")
    for key, label, unit in (
        ("miss_fraction_trend", "misses per interval", ""),
        ("mocap_to_command_us_p99_trend", "mocap→command p99", " µs"),
        ("api_ms_p99_trend", "API latency p99", " ms"),
    ):
        trend = result[key]
        if trend["first"] is not None:
            out(
                f"  {label}: first third {trend['first']:.4g}{unit}, last third "
                f"{trend['last']:.4g}{unit}"
            )
    out(f"  request errors: {result['errors']}")
    return "\n".join(lines)
