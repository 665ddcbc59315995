"""Workspace hulls with and without the prismatic joint, as translucent surfaces.

The surfaces come from `control.workspace` (`tip_samples(robot, n, prismatic, seed)` →
(N, 3) tip positions, `surface_mesh(points, voxel_m)` → trimesh.Trimesh of the voxel
occupancy, not a convex hull). That module is imported lazily: without it the toggle stays
disabled with a note. Both surfaces are computed once, in a background thread with its own
`Robot`, so start-up and the control loop do not wait for them.
"""

from __future__ import annotations

import functools
import importlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import viser

from control.description import RobotDescription
from control.model import Robot
from webapp.viewer.viser_race import through_viser_race

log = logging.getLogger(__name__)
HIDDEN, WITH, WITHOUT, BOTH = "hidden", "with prismatic", "without prismatic", "both"
CHOICES = (HIDDEN, WITH, WITHOUT, BOTH)
COLOURS = {True: (90, 160, 255), False: (255, 150, 60)}
OPACITY = {True: 0.18, False: 0.3}
VOXEL_M = 0.008


def load_workspace_module() -> Any | None:
    """`control.workspace` if it exists and has what the viewer needs, else None."""
    try:
        module = importlib.import_module("control.workspace")
    except ImportError:
        return None
    if not (hasattr(module, "tip_samples") and hasattr(module, "surface_mesh")):
        return None
    return module


class WorkspaceView:
    """Hull surfaces on one server; `show(choice)` picks which are visible."""

    def __init__(
        self,
        server: viser.ViserServer,
        description: RobotDescription,
        samples: int,
        seed: int = 0,
        voxel_m: float = VOXEL_M,
        loader: Callable[[], Any | None] = load_workspace_module,
    ) -> None:
        self.server = server
        self.description = description
        self.samples = samples
        self.seed = seed
        self.voxel_m = voxel_m
        self.choice = HIDDEN
        self.meshes: dict[bool, viser.MeshHandle] = {}
        self.note = "computing the workspace surfaces…"
        self.seconds: float | None = None
        self._module = loader()
        self._lock = threading.Lock()
        self._stopped = threading.Event()
        self._thread: threading.Thread | None = None
        if self._module is None:
            self.note = "workspace surfaces unavailable (control.workspace not importable yet)"
        self.ready = threading.Event()

    @property
    def available(self) -> bool:
        return self._module is not None

    def start(self) -> None:
        """Compute both surfaces in a background thread (no-op without the module)."""
        if self._module is None:
            return
        self._thread = threading.Thread(target=self._compute, name="viewer-workspace", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stopped.set()

    def _compute(self) -> None:
        t0 = time.perf_counter()
        try:
            robot = Robot(self.description)
            surfaces = {}
            for prismatic in (True, False):
                points = self._module.tip_samples(robot, self.samples, prismatic, self.seed)
                surfaces[prismatic] = self._module.surface_mesh(points, self.voxel_m)
                if self._stopped.is_set():
                    return
        except Exception as exc:  # a broken workspace module must not take the viewer down
            log.exception("workspace surfaces failed")
            self.note = f"workspace surfaces failed: {exc}"
            return
        try:
            with self._lock:
                if self._stopped.is_set():
                    return
                self._draw(surfaces, t0)
        except Exception as exc:  # viser refused a write: say so, not "computing…" forever
            log.exception("workspace surfaces could not be drawn")
            self.note = f"workspace surfaces could not be drawn: {exc}"
            return
        self.ready.set()

    def _draw(self, surfaces: dict[bool, Any], t0: float) -> None:
        """Add both surfaces to the scene, hidden, and show the chosen ones (under the lock)."""
        for prismatic, mesh in surfaces.items():
            self.meshes[prismatic] = through_viser_race(
                functools.partial(
                    self.server.scene.add_mesh_simple,
                    f"/workspace/{'with' if prismatic else 'without'}_prismatic",
                    np.asarray(mesh.vertices, dtype=np.float32),
                    np.asarray(mesh.faces, dtype=np.uint32),
                    color=COLOURS[prismatic],
                    opacity=OPACITY[prismatic],
                    side="double",
                    flat_shading=False,
                    cast_shadow=False,
                    receive_shadow=False,
                    visible=False,
                )
            )
        self.seconds = time.perf_counter() - t0
        self.note = (
            f"workspace: {_volume_cm3(surfaces[True])} with, "
            f"{_volume_cm3(surfaces[False])} without the prismatic joint "
            f"({self.samples} samples, {self.voxel_m * 1e3:.0f} mm voxels)"
        )
        self._apply()

    def show(self, choice: str) -> None:
        """Make the chosen surfaces visible (one of CHOICES)."""
        if choice not in CHOICES:
            return
        with self._lock:
            self.choice = choice
            self._apply()

    def _apply(self) -> None:
        for prismatic, mesh in self.meshes.items():
            visible = self.choice == BOTH or self.choice == (WITH if prismatic else WITHOUT)
            through_viser_race(functools.partial(setattr, mesh, "visible", visible))


def _volume_cm3(mesh: Any) -> str:
    """Enclosed volume of a closed surface, as text (a surface with holes has none)."""
    try:
        if mesh.is_watertight:
            return f"{abs(float(mesh.volume)) * 1e6:.0f} cm³"
    except Exception:
        pass
    return "an open surface"
