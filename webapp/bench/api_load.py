"""`sopra bench` → `api_state_rps`: `GET /api/state` throughput of a real `sopra serve`.

The server runs as users run it (a subprocess with its simulated bridge, the control loop at
its default rate, the viewer) with 4 viewer clients connected over viser's websocket and
reading every frame. Phase 1 measures the loop's deadline misses for `seconds` without API
load (the baseline); phase 2 the same with a load generator in another process sending
`GET /api/state` as fast as the server answers over keep-alive connections (its capacity);
phase 3 with the requests paced at 1000/s. Reported: requests/s, and the miss fraction in
each phase (from the loop's own counters, read before and after each phase) beside the
machine's floor in the same phase (`webapp.bench.loop.FloorProcess` ticking at the loop's
rate and priority): a 10 s phase at 200 Hz has 2000 ticks, so one 100 ms stall of the VM is
already a point.

The load generator speaks bare HTTP/1.1 on asyncio streams: an HTTP client library would
cost more CPU per request than the server on these 2 cores and measure itself instead.

Then, the server stopped, the baseline: a bare FastAPI app under uvicorn returning the same
document (the last state the server answered; `webapp/bench/api_bare.py`), loaded the same way
for `seconds`: `ratio_to_bare` is the server's requests/s over the bare app's.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import multiprocessing as mp
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

import msgspec

from webapp.bench.children import end_by_stdin
from webapp.core.bridges import free_port

VIEWER_CLIENTS = 4
PACED_RPS = 1000.0
"""A steady request rate beside full load: misses are also measured with requests paced at it."""
CONNECTIONS = 8
"""Concurrent keep-alive connections of the load generator."""
START_TIMEOUT_S = 300.0
"""A guard against a server that never gets ready, not a bound: its start-up (the arm held,
both workspaces computed) took 10–20 s idle and over 60 s with two CPU hogs and other tests."""
FLOOR_SLACK_S = 10.0
"""The floor process ticks this much longer than the three phases (start-ups, joins) [s]."""


async def _get(
    reader: asyncio.StreamReader, writer: asyncio.StreamWriter, request: bytes
) -> tuple[int, bytes]:
    """One request on a keep-alive connection: (status, body)."""
    writer.write(request)
    head = await reader.readuntil(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    length = next(
        int(line.split(":", 1)[1]) for line in lines if line.lower().startswith("content-length")
    )
    return status, await reader.readexactly(length)


async def _load(
    port: int, seconds: float, connections: int, rate_rps: float | None = None
) -> dict[str, Any]:
    """Requests for `seconds`: as fast as the server answers, or paced at `rate_rps` in all."""
    request = b"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1\r\nAccept: application/json\r\n\r\n"
    counts = [0] * connections
    errors = [0] * connections
    latencies: list[float] = []
    deadline = time.monotonic() + seconds

    async def worker(i: int) -> None:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        period = connections / rate_rps if rate_rps else 0.0
        next_t = time.monotonic() + i * period / connections
        try:
            while time.monotonic() < deadline:
                if period:
                    next_t += period
                    await asyncio.sleep(max(0.0, next_t - time.monotonic()))
                t0 = time.perf_counter()
                status, _body = await _get(reader, writer, request)
                latencies.append(time.perf_counter() - t0)
                if status == 200:
                    counts[i] += 1
                else:
                    errors[i] += 1
        finally:
            writer.close()

    t0 = time.monotonic()
    await asyncio.gather(*(worker(i) for i in range(connections)))
    elapsed = time.monotonic() - t0
    lat = sorted(latencies)
    return {
        "requests": sum(counts),
        "errors": sum(errors),
        "seconds": elapsed,
        "latency_ms_p50": 1e3 * lat[len(lat) // 2] if lat else None,
        "latency_ms_p99": 1e3 * lat[int(len(lat) * 0.99)] if lat else None,
    }


def _load_process(
    port: int, seconds: float, connections: int, rate_rps: float | None, out: Any
) -> None:
    out.send(asyncio.run(_load(port, seconds, connections, rate_rps)))


async def _viewer_client(port: int, stop: asyncio.Event, received: list[int]) -> None:
    """A browser as viser sees one: connects, sends its camera, reads every frame."""
    import viser
    import viser._messages as vm
    import websockets

    async with websockets.connect(
        f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None
    ) as ws:
        camera = vm.ViewerCameraMessage(
            wxyz=(1.0, 0.0, 0.0, 0.0),
            position=(0.5, -0.4, 0.0),
            fov=1.0,
            near=0.01,
            far=100.0,
            image_height=480,
            image_width=640,
            look_at=(0.0, 0.0, -0.25),
            up_direction=(0.0, 0.0, 1.0),
        )
        await ws.send(msgspec.msgpack.encode(camera.as_serializable_dict()))
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                data = await asyncio.wait_for(ws.recv(), 0.2)
                received.append(len(data))


def _loop_counters(port: int) -> tuple[int, int]:
    """(steps, misses) of the server's control loop."""
    loop = get_json(port, "/api/state")["loop"]
    return int(loop["steps"]), int(loop["misses"])


def get_ok(port: int, path: str) -> bytes:
    """The body of one GET that must answer 200 (else a RuntimeError with the status and
    the server's answer, which names what went wrong)."""
    status, body = _request(port, path)
    if status != 200:
        raise RuntimeError(f"GET {path} answered {status}: {body.decode(errors='replace')}")
    return body


def get_json(port: int, path: str) -> Any:
    """The JSON document of one GET that must answer 200 (`get_ok`)."""
    return json.loads(get_ok(port, path))


def _request(port: int, path: str) -> tuple[int, bytes]:
    """One GET on a fresh connection: (status, body)."""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(f"GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n".encode())
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    head, body = data.split(b"\r\n\r\n", 1)
    return int(head.split()[1]), body


def _wait_live(proc: subprocess.Popen[bytes], api_port: int, viser_port: int) -> dict[str, float]:
    """Until the arm is held and both workspaces are computed (start-up work is over).

    Returns the start-up times from the Popen [s]: `page_s`, the landing page and the 3D
    view both answering 200 (what a new user opens first), and `arm_holding_s`."""
    t0 = time.monotonic()
    times: dict[str, float] = {}
    deadline = t0 + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"sopra serve exited with {proc.returncode}")
        with contextlib.suppress(OSError, ValueError, KeyError, IndexError):
            if "page_s" not in times and all(
                _request(port, "/")[0] == 200 for port in (api_port, viser_port)
            ):
                times["page_s"] = time.monotonic() - t0
            health = json.loads(_request(api_port, "/api/health")[1])
            if health["mode"] == "holding":
                times.setdefault("arm_holding_s", time.monotonic() - t0)
                if "page_s" in times and all(
                    _request(api_port, f"/api/workspace?prismatic={p}")[0] == 200
                    for p in ("true", "false")
                ):
                    return times
        time.sleep(0.05)
    raise RuntimeError(f"sopra serve was not ready after {START_TIMEOUT_S:.0f} s")


def _miss_fraction(before: tuple[int, int], after: tuple[int, int]) -> dict[str, Any]:
    steps, misses = after[0] - before[0], after[1] - before[1]
    return {"steps": steps, "misses": misses, "fraction": misses / steps if steps else 0.0}


def _floor_fraction(
    events: list[tuple[int, int]], window: tuple[int, int], rate_hz: float
) -> float:
    """Miss fraction of the bare ticking process over a phase's (start, end) [ns]."""
    from webapp.bench.loop import floor_misses

    ticks = (window[1] - window[0]) * 1e-9 * rate_hz
    return floor_misses(events, *window) / ticks if ticks > 0 else 0.0


async def _phases(
    api_port: int, viser_port: int, seconds: float, rate_hz: float, realtime: bool
) -> dict[str, Any]:
    # Imported here: the load generator's spawned child imports this module and must start
    # light (pinocchio and viser would cost it seconds of CPU inside the measured window).
    from webapp.bench.loop import FloorProcess

    stop = asyncio.Event()
    received: list[int] = []
    clients = [
        asyncio.create_task(_viewer_client(viser_port, stop, received))
        for _ in range(VIEWER_CLIENTS)
    ]
    try:
        await asyncio.sleep(2.0)  # connected, initial scene sent
        if any(c.done() for c in clients):
            for c in clients:
                if c.done():
                    c.result()  # raises the client's error
        # The machine's own floor over all phases, at the loop's rate and priority.
        floor = FloorProcess(rate_hz, 3 * seconds + FLOOR_SLACK_S, realtime)
        try:
            await floor.start()
            before = await asyncio.to_thread(_loop_counters, api_port)
            t_idle = time.monotonic_ns()
            await asyncio.sleep(seconds)
            idle = _miss_fraction(before, await asyncio.to_thread(_loop_counters, api_port))
            windows = {"idle": (t_idle, time.monotonic_ns())}
            frames_idle = len(received)

            async def phase(
                name: str, rate_rps: float | None
            ) -> tuple[dict[str, Any], dict[str, Any]]:
                ctx = mp.get_context("spawn")
                parent, child = ctx.Pipe(duplex=False)
                args = (api_port, seconds, CONNECTIONS, rate_rps, child)
                gen = ctx.Process(target=_load_process, args=args)
                gen.start()
                await asyncio.sleep(0.5)  # the generator's interpreter starts before counting
                before = await asyncio.to_thread(_loop_counters, api_port)
                t0 = time.monotonic_ns()
                load = await asyncio.to_thread(parent.recv)
                await asyncio.to_thread(gen.join, 10)
                after = await asyncio.to_thread(_loop_counters, api_port)
                windows[name] = (t0, time.monotonic_ns())
                return load, _miss_fraction(before, after)

            load, loaded = await phase("loaded", None)
            paced_load, paced = await phase("paced", PACED_RPS)
            events = (await floor.result())["miss_events"]
        finally:
            floor.close()
        for name, result in (("idle", idle), ("loaded", loaded), ("paced", paced)):
            result["floor_fraction"] = _floor_fraction(events, windows[name], rate_hz)
    finally:
        stop.set()
        await asyncio.gather(*clients, return_exceptions=True)
    return {
        "idle": idle,
        "loaded": loaded,
        "load": load,
        "paced": paced,
        "paced_load": paced_load,
        "viewer_frames_per_client_per_s": frames_idle / VIEWER_CLIENTS / (seconds + 2.0),
    }


@contextlib.contextmanager
def served(
    robot: str, rate_hz: float | None = None, realtime: bool = True, extra: tuple[str, ...] = ()
) -> Iterator[tuple[int, int, int, dict[str, float]]]:
    """`sopra serve` (simulated plant, and the arguments `extra`) on free ports, ready (arm
    held, workspace computed): yields (pid, API port, viewer port, start-up times of
    `_wait_live`); SIGTERM afterwards."""
    api_port, viser_port, zenoh_port = free_port(), free_port(), free_port()
    cmd = [sys.executable, "-m", "webapp.cli", "serve", "--robot", robot]
    cmd += ["--api-port", str(api_port), "--viser-port", str(viser_port)]
    cmd += ["--zenoh-listen", f"tcp/127.0.0.1:{zenoh_port}"]
    if rate_hz is not None:
        cmd += ["--rate", str(rate_hz)]
    if not realtime:
        cmd.append("--no-realtime")
    cmd += extra
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        startup = _wait_live(proc, api_port, viser_port)
        yield proc.pid, api_port, viser_port, startup
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _bare_load(document: bytes, seconds: float) -> dict[str, Any]:
    """The load generator for `seconds` against a bare FastAPI app returning `document`."""
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "webapp.bench.api_bare", str(port)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
    )
    try:
        assert proc.stdin is not None and proc.stdout is not None
        proc.stdin.write(json.dumps(json.loads(document)).encode() + b"\n")
        proc.stdin.flush()
        if proc.stdout.readline().strip() != b"ready":
            raise RuntimeError("the bare FastAPI app did not start")
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe(duplex=False)
        gen = ctx.Process(target=_load_process, args=(port, seconds, CONNECTIONS, None, child))
        gen.start()
        child.close()  # ours: so a generator that dies ends recv() instead of hanging it
        if not parent.poll(seconds + START_TIMEOUT_S):
            raise RuntimeError("the load generator sent no result")
        load: dict[str, Any] = parent.recv()
        gen.join(10)
        return load
    finally:
        end_by_stdin(proc, 10.0)


def bench_api_state(
    seconds: float = 10.0, rate_hz: float | None = None, realtime: bool = True
) -> dict[str, Any]:
    """Start `sopra serve` (simulated plant), connect 4 viewer clients, measure the phases.

    Returns `rps` and the loop's deadline miss fraction without load, at full load and paced,
    and the rises in percentage points (`miss_rise_pp`, `miss_rise_paced_pp`)."""
    from webapp.core.runtime import ServeSettings

    loop_hz = rate_hz if rate_hz is not None else ServeSettings.rate_hz  # serve's default
    with served("benchapi", rate_hz, realtime) as (_pid, api_port, viser_port, startup):
        result = asyncio.run(_phases(api_port, viser_port, seconds, loop_hz, realtime))
        document = get_ok(api_port, "/api/state")
        scheduling = json.loads(document)["loop"]["scheduling"]
    bare = _bare_load(document, seconds)
    load = result["load"]
    rps = load["requests"] / load["seconds"]
    bare_rps = bare["requests"] / bare["seconds"]
    rise_pp = 100.0 * (result["loaded"]["fraction"] - result["idle"]["fraction"])
    return {
        "rps": rps,
        "bare_rps": bare_rps,
        "ratio_to_bare": rps / bare_rps if bare_rps > 0 else None,
        "bare_errors": bare["errors"],
        "seconds": seconds,
        "connections": CONNECTIONS,
        "viewer_clients": VIEWER_CLIENTS,
        "errors": load["errors"],
        "latency_ms_p50": load["latency_ms_p50"],
        "latency_ms_p99": load["latency_ms_p99"],
        "loop_rate_hz": rate_hz,
        "loop_scheduling": scheduling,
        "miss_fraction_idle": result["idle"]["fraction"],
        "miss_fraction_loaded": result["loaded"]["fraction"],
        "miss_rise_pp": rise_pp,
        "paced_rps": result["paced_load"]["requests"] / result["paced_load"]["seconds"],
        "miss_fraction_paced": result["paced"]["fraction"],
        "miss_rise_paced_pp": 100.0 * (result["paced"]["fraction"] - result["idle"]["fraction"]),
        "floor_fraction_idle": result["idle"]["floor_fraction"],
        "floor_fraction_loaded": result["loaded"]["floor_fraction"],
        "floor_fraction_paced": result["paced"]["floor_fraction"],
        "steps_idle": result["idle"]["steps"],
        "steps_loaded": result["loaded"]["steps"],
        "viewer_frames_per_client_per_s": result["viewer_frames_per_client_per_s"],
        "startup_page_s": startup["page_s"],
        "startup_arm_holding_s": startup["arm_holding_s"],
    }


if __name__ == "__main__":
    print(json.dumps(bench_api_state(float(sys.argv[1]) if len(sys.argv) > 1 else 5.0)))
