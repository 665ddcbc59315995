"""The reachable workspace per mode (prismatic on / locked), computed once and kept in memory.

Sampling needs the planner's `Robot`, so every step runs on the runtime's planner thread
(`Runtime.in_planner`). The work is split into steps (samples, voxel volume, shell fit,
mesh): reachability checks queued meanwhile run between them instead of waiting for the
whole computation. `control.workspace` is imported on that thread too, so its import cost
(trimesh, scipy) never stalls the event loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import logging
import time
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Protocol

import numpy as np

_log = logging.getLogger(__name__)
DEFAULT_VOXEL_M = 0.005
"""Voxel edge for the occupancy volume and the surface mesh [m]."""
MODULE = "control.workspace"
FUNCTIONS = ("tip_samples", "voxel_volume", "shell_fit_volume", "surface_mesh")


class Planner(Protocol):
    """What the cache needs of `Runtime`."""

    planner: Any

    async def in_planner(self, fn: Any, *args: Any) -> Any: ...


@dataclass(frozen=True)
class WorkspaceResult:
    """One mode's workspace."""

    prismatic: bool
    samples: int
    voxel_m: float
    volume_voxel_m3: float
    volume_shell_m3: float
    bounds_min_m: tuple[float, float, float]
    bounds_max_m: tuple[float, float, float]
    mesh_glb: bytes
    mesh_vertices: int
    mesh_faces: int
    seconds: float


class WorkspacePendingError(Exception):
    """Not computed yet (REST: 503, retry)."""


class WorkspaceUnavailableError(Exception):
    """The computation failed or its module is missing; the message says why."""


class WorkspaceCache:
    """Computes both modes once (`start()`), then answers `get(prismatic)` from memory."""

    def __init__(
        self,
        runtime: Planner,
        samples: int,
        *,
        voxel_m: float = DEFAULT_VOXEL_M,
        seed: int = 0,
        functions: ModuleType | Any | None = None,
    ) -> None:
        """`functions`: an object with tip_samples, voxel_volume, shell_fit_volume and
        surface_mesh (default: `control.workspace`, imported on the planner thread)."""
        if samples < 100:
            raise ValueError(f"workspace samples must be >= 100, got {samples}")
        self.runtime = runtime
        self.samples = samples
        self.voxel_m = voxel_m
        self.seed = seed
        self._functions = functions
        self._results: dict[bool, WorkspaceResult] = {}
        self._errors: dict[bool, str] = {}
        self._task: asyncio.Task[None] | None = None

    def start(self, first: bool = True) -> None:
        """Compute both modes in the background, mode `first` (prismatic on/off) first."""
        if self._task is None:
            self._task = asyncio.create_task(self._compute_all(first), name="workspace")

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task

    async def wait(self) -> None:
        """Until both modes are computed (or failed)."""
        if self._task is not None:
            await asyncio.shield(self._task)

    def get(self, prismatic: bool) -> WorkspaceResult:
        """The result of a mode; raises WorkspacePendingError / WorkspaceUnavailableError."""
        if prismatic in self._results:
            return self._results[prismatic]
        if prismatic in self._errors:
            raise WorkspaceUnavailableError(self._errors[prismatic])
        if self._task is None:
            raise WorkspaceUnavailableError("workspace computation was never started")
        raise WorkspacePendingError("workspace still being computed, retry in a few seconds")

    async def _compute_all(self, first: bool) -> None:
        for prismatic in (first, not first):
            try:
                self._results[prismatic] = await self._compute(prismatic)
            except asyncio.CancelledError:
                raise
            except WorkspaceUnavailableError as exc:
                self._errors[prismatic] = str(exc)
            except ModuleNotFoundError as exc:
                self._errors[prismatic] = (
                    f"workspace unavailable: the module {MODULE} cannot be imported ({exc})"
                )
            except Exception as exc:
                _log.exception("workspace computation failed")
                self._errors[prismatic] = f"workspace computation failed: {exc!r}"

    def _module(self) -> Any:
        module = self._functions or importlib.import_module(MODULE)
        missing = [name for name in FUNCTIONS if not callable(getattr(module, name, None))]
        if missing:
            name = getattr(module, "__name__", MODULE)
            raise WorkspaceUnavailableError(
                f"workspace unavailable: {name} has no {', '.join(missing)}"
            )
        self._functions = module
        return module

    async def _compute(self, prismatic: bool) -> WorkspaceResult:
        t0 = time.perf_counter()
        run = self.runtime.in_planner
        ws = await run(self._module)
        robot = self.runtime.planner
        points = await run(lambda: ws.tip_samples(robot, self.samples, prismatic, self.seed))
        points = np.asarray(points, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
            raise ValueError(f"tip_samples returned shape {points.shape}, expected (N, 3)")
        voxel = float(await run(ws.voxel_volume, points, self.voxel_m))
        shell = float(await run(ws.shell_fit_volume, points))

        def mesh() -> tuple[bytes, int, int]:
            m = ws.surface_mesh(points, self.voxel_m)
            return bytes(m.export(file_type="glb")), len(m.vertices), len(m.faces)

        glb, n_vertices, n_faces = await run(mesh)
        lo, hi = points.min(axis=0), points.max(axis=0)
        return WorkspaceResult(
            prismatic=prismatic,
            samples=len(points),
            voxel_m=self.voxel_m,
            volume_voxel_m3=voxel,
            volume_shell_m3=shell,
            bounds_min_m=(float(lo[0]), float(lo[1]), float(lo[2])),
            bounds_max_m=(float(hi[0]), float(hi[1]), float(hi[2])),
            mesh_glb=glb,
            mesh_vertices=n_vertices,
            mesh_faces=n_faces,
            seconds=time.perf_counter() - t0,
        )
