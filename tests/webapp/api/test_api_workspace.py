"""The workspace: the cache (with stand-in functions, so it is tested whatever the state of
`control.workspace`), its endpoints on the live server, and the real computation when
`control.workspace` provides it."""

from __future__ import annotations

import asyncio
import concurrent.futures
import threading
import time
from types import SimpleNamespace
from typing import Any

import httpx
import numpy as np
import pytest
import trimesh
from sopra_api_harness import LiveServer, wait_for

from webapp.api.workspace_cache import (
    FUNCTIONS,
    WorkspaceCache,
    WorkspacePendingError,
    WorkspaceUnavailableError,
)


class FakeWorkspace:
    """Stand-ins for control.workspace: tips in a box (taller with the prismatic joint)."""

    __name__ = "fake_workspace"

    def __init__(self, gate: threading.Event | None = None) -> None:
        self.gate = gate
        self.calls: list[bool] = []

    def tip_samples(self, robot: Any, n: int, prismatic: bool, seed: int) -> np.ndarray:
        if self.gate is not None:
            assert self.gate.wait(10.0)
        self.calls.append(prismatic)
        rng = np.random.default_rng(seed)
        height = 0.1 if prismatic else 0.05
        return rng.uniform([-0.05, -0.05, -0.3 - height], [0.05, 0.05, -0.3], (n, 3))

    def voxel_volume(self, points: np.ndarray, voxel_m: float) -> float:
        return float(np.prod(points.max(axis=0) - points.min(axis=0)))

    def shell_fit_volume(self, points: np.ndarray) -> float:
        return 0.9 * self.voxel_volume(points, 0.0)

    def surface_mesh(self, points: np.ndarray, voxel_m: float) -> trimesh.Trimesh:
        return trimesh.creation.box(bounds=[points.min(axis=0), points.max(axis=0)])


class FakePlanner:
    """What the cache needs of a Runtime: a planner robot and a worker thread."""

    planner = object()

    def __init__(self) -> None:
        self.pool = concurrent.futures.ThreadPoolExecutor(1)

    async def in_planner(self, fn: Any, *args: Any) -> Any:
        return await asyncio.get_running_loop().run_in_executor(self.pool, fn, *args)


def test_cache_computes_each_mode_once() -> None:
    """Both modes, the requested one first, each sampled once; results from memory after."""
    fake = FakeWorkspace()

    async def main() -> tuple[Any, Any]:
        cache = WorkspaceCache(FakePlanner(), 500, functions=fake)
        with pytest.raises(WorkspaceUnavailableError, match="never started"):
            cache.get(True)
        cache.start(first=False)
        with pytest.raises(WorkspacePendingError, match="still being computed, retry"):
            cache.get(False)
        await cache.wait()
        cache.start()  # idempotent
        await cache.wait()
        return cache.get(True), cache.get(False)

    with_p, without = asyncio.run(main())
    assert fake.calls == [False, True]
    assert with_p.prismatic is True and without.prismatic is False
    assert with_p.samples == 500
    assert with_p.volume_voxel_m3 > without.volume_voxel_m3 > 0
    assert with_p.volume_shell_m3 == pytest.approx(0.9 * with_p.volume_voxel_m3)
    assert with_p.bounds_min_m[2] < without.bounds_min_m[2]
    assert with_p.mesh_glb[:4] == b"glTF"
    assert (with_p.mesh_vertices, with_p.mesh_faces) == (8, 12)


def test_cache_reports_failures() -> None:
    """A failing function or a module without the functions: unavailable, saying why."""
    broken = FakeWorkspace()
    broken.voxel_volume = lambda points, voxel_m: 1 / 0  # type: ignore[method-assign]
    partial = SimpleNamespace(__name__="partial_workspace", tip_samples=broken.tip_samples)

    async def main(functions: Any) -> str:
        cache = WorkspaceCache(FakePlanner(), 500, functions=functions)
        cache.start()
        await cache.wait()
        with pytest.raises(WorkspaceUnavailableError) as info:
            cache.get(True)
        return str(info.value)

    assert asyncio.run(main(broken)) == (
        "workspace computation failed: ZeroDivisionError('division by zero')"
    )
    missing = ", ".join(f for f in FUNCTIONS if f != "tip_samples")
    assert (
        asyncio.run(main(partial)) == f"workspace unavailable: partial_workspace has no {missing}"
    )
    with pytest.raises(ValueError, match="samples must be >= 100"):
        WorkspaceCache(FakePlanner(), 10)


@pytest.fixture
def fake_cache(live: LiveServer) -> Any:
    """Swap the live app's workspace cache for one on stand-ins (held until `gate` is set)."""
    gate = threading.Event()
    original = live.app.state.workspace
    assert live.runtime is not None
    cache = WorkspaceCache(live.runtime, 500, functions=FakeWorkspace(gate))

    def swap() -> None:
        live.app.state.workspace = cache
        cache.start()

    live.call(swap)
    try:
        yield gate
    finally:
        gate.set()
        live.run(cache.wait())
        live.call(lambda: setattr(live.app.state, "workspace", original))


def test_workspace_endpoints(http: httpx.Client, fake_cache: threading.Event) -> None:
    """503 with Retry-After while computing; then volumes, bounds and the GLB mesh per mode."""
    for path in ("/api/workspace", "/api/workspace/mesh.glb"):
        r = http.get(path, params={"prismatic": "true"})
        assert r.status_code == 503
        assert r.json() == {"detail": "workspace still being computed, retry in a few seconds"}
        assert r.headers["retry-after"] == "3"
    fake_cache.set()
    r = wait_for(
        lambda: (r := http.get("/api/workspace")).status_code == 200 and r, 10.0, "workspace"
    )
    body = r.json()
    assert body["prismatic"] is True  # the current mode by default
    assert body["samples"] == 500
    assert body["mesh_url"] == "/api/workspace/mesh.glb?prismatic=true"
    assert len(body["bounds"]["min_m"]) == len(body["bounds"]["max_m"]) == 3
    without = wait_for(
        lambda: (r := http.get("/api/workspace?prismatic=false")).status_code == 200 and r.json(),
        10.0,
        "the locked mode",
    )
    assert without["prismatic"] is False
    assert without["volume_voxel_m3"] < body["volume_voxel_m3"]
    mesh = http.get(body["mesh_url"])
    assert mesh.status_code == 200
    assert mesh.headers["content-type"] == "model/gltf-binary"
    assert mesh.content[:4] == b"glTF"
    loaded = trimesh.load(trimesh.util.wrap_as_stream(mesh.content), file_type="glb", force="mesh")
    assert len(loaded.faces) == body["mesh_faces"]


def test_workspace_bad_query_is_422(http: httpx.Client) -> None:
    """`prismatic` must be a boolean."""
    r = http.get("/api/workspace", params={"prismatic": "maybe"})
    assert r.status_code == 422
    assert r.json()["detail"] == (
        "invalid request: query parameter prismatic: input should be a valid boolean, "
        "unable to interpret input"
    )


def test_real_workspace(http: httpx.Client) -> None:
    """With control.workspace: the prismatic joint enlarges the workspace, the mesh loads."""
    ws = pytest.importorskip("control.workspace", reason="control.workspace not written yet")
    missing = [f for f in FUNCTIONS if not hasattr(ws, f)]
    if missing:
        pytest.skip(f"control.workspace has no {', '.join(missing)} yet")
    deadline = time.monotonic() + 60.0
    bodies = {}
    for mode in ("true", "false"):
        while (r := http.get("/api/workspace", params={"prismatic": mode})).status_code == 503:
            assert "still being computed" in r.json()["detail"], r.json()
            assert time.monotonic() < deadline, "workspace not computed in 60 s"
            time.sleep(0.5)
        assert r.status_code == 200, r.text
        bodies[mode] = r.json()
    assert bodies["true"]["volume_voxel_m3"] > bodies["false"]["volume_voxel_m3"] > 0
    assert bodies["true"]["volume_shell_m3"] > 0
    assert bodies["true"]["bounds"]["min_m"][2] < bodies["false"]["bounds"]["min_m"][2]
    mesh = http.get(bodies["true"]["mesh_url"])
    assert mesh.status_code == 200 and mesh.content[:4] == b"glTF"
