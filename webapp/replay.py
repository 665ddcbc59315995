"""`sopra replay FILE.mcap …`: a recording played back in the same 3D view as `sopra serve`'s.

The arm (drawn from each recorded `telemetry/state`'s q, as the live view draws it), the
target, the tip's trace, the scene objects (from the recorded mocap frames), the pressures
and tip-error plots, a timeline slider, play/pause and speed. There is no control path at
all: replay opens no Zenoh session and starts no bridge, so nothing it does can reach a
valve; its only input is the files. Several files of one run (the recorder rotates every
minute) play as one timeline; a directory's files all do, gaps between runs included.
"""

from __future__ import annotations

import bisect
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np
import viser

from control.description import RobotDescription
from hw.frames import in_mount_frame
from hw.messages import MocapFrame, TelemetryState
from hw.scene import default_scene
from webapp.core.recording import read_recording
from webapp.core.runtime import SceneObjectInfo
from webapp.viewer.arm_view import ArmView
from webapp.viewer.objects_view import ObjectsView
from webapp.viewer.panels import add_plots
from webapp.viewer.stage import set_the_stage
from webapp.viewer.traces import REFERENCE_RGB, TRACE_RGB, polyline_segments

TRACE_S = 10.0
"""The trace shows the tip over this much before the shown time [s]."""
PLOT_WINDOW_S = 10.0
SPEEDS = ("0.25", "0.5", "1", "2", "4")
PLAY_RATE_HZ = 30.0
TARGET_NAME = "/replay/target"


@dataclass
class Timeline:
    """A recording's telemetry and scene objects over time (t = 0 at the first state)."""

    t0_ns: int
    t_s: np.ndarray
    """Time of each state [s]."""
    states: list[TelemetryState]
    frame_t_s: list[float] = field(default_factory=list)
    objects: list[dict[str, list[float]]] = field(default_factory=list)
    """Scene objects' positions (mount frame) of each mocap frame, at `frame_t_s`."""
    files: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    """Files given that were deleted before they could be read (e.g. by the retention of a
    server recording into the same directory)."""

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1]) if len(self.t_s) else 0.0

    def index_at(self, t_s: float) -> int:
        """The newest state at or before `t_s` (the first one before it)."""
        return max(0, int(np.searchsorted(self.t_s, t_s, side="right")) - 1)

    def objects_at(self, t_s: float) -> dict[str, list[float]]:
        i = bisect.bisect_right(self.frame_t_s, t_s) - 1
        return self.objects[i] if i >= 0 else {}


_ARM_BODIES = {"mount", "stage", "tip"}


def _read_into(
    path: Path | str,
    states: list[tuple[int, TelemetryState]],
    frames: list[tuple[int, dict[str, list[float]]]],
) -> None:
    """Append one file's telemetry states (by their t_ns) and its mocap frames' scene objects
    (by log time); FileNotFoundError, before anything is appended, if it is gone."""
    for m in read_recording(path, {"telemetry/state", "mocap/frame"}):
        msg = m.data["msg"]
        if m.channel == "telemetry/state":
            states.append((msg["t_ns"], msgspec.convert(msg, TelemetryState)))
        else:
            frame = in_mount_frame(msgspec.convert(msg, MocapFrame))
            objects = {
                b.name: list(b.position_m)
                for b in frame.bodies
                if b.valid and b.name not in _ARM_BODIES and not b.name.startswith("seg")
            }
            frames.append((m.log_time_ns, objects))


def load_timeline(paths: Sequence[Path | str]) -> Timeline:
    """Telemetry states and mocap frames of `paths`, in time order (ValueError: none). A file
    deleted after it was listed is skipped and named in `skipped`."""
    states: list[tuple[int, TelemetryState]] = []
    frames: list[tuple[int, dict[str, list[float]]]] = []
    read: list[Path | str] = []
    skipped: list[str] = []
    for path in paths:
        try:
            _read_into(path, states, frames)
        except FileNotFoundError:  # deleted since it was listed (a server's retention)
            skipped.append(str(path))
            continue
        read.append(path)
    if not states:
        gone = f" ({len(skipped)} deleted before they were read)" if skipped else ""
        raise ValueError("no telemetry/state in " + ", ".join(str(p) for p in paths) + gone)
    states.sort(key=lambda s: s[0])
    frames.sort(key=lambda f: f[0])
    t0 = states[0][0]
    return Timeline(
        t0_ns=t0,
        t_s=np.array([(t - t0) * 1e-9 for t, _ in states]),
        states=[s for _, s in states],
        frame_t_s=[(t - t0) * 1e-9 for t, _ in frames],
        objects=[o for _, o in frames],
        files=[str(p) for p in read],
        skipped=skipped,
    )


class Replay:
    """The replay's viser server; `start()`, then `show(t_s)` or the page's controls."""

    def __init__(
        self,
        timeline: Timeline,
        description: RobotDescription,
        host: str = "127.0.0.1",
        port: int = 8080,
        channel_names: Sequence[str] = (),
    ) -> None:
        self.timeline = timeline
        self.description = description
        self.host, self.port_asked = host, port
        self.channel_names = list(channel_names) or [f"ch{i}" for i in range(8)]
        self.server: viser.ViserServer | None = None
        self.shown_index = -1
        """The state on display (index into `timeline.states`)."""
        self._lock = threading.Lock()
        self._playing = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._slider_set_by_player = False
        self._t_s = 0.0
        """The time on display [s]."""

    @property
    def playing(self) -> bool:
        return self._playing.is_set()

    @property
    def shown_s(self) -> float:
        """The recording time on display [s]."""
        return self._t_s

    @property
    def port(self) -> int:
        if self.server is None:
            raise RuntimeError("replay not started")
        return self.server.get_port()

    def start(self) -> None:
        server = self.server = viser.ViserServer(host=self.host, port=self.port_asked)
        tl = self.timeline
        set_the_stage(server, "SoPrA · replay")
        self.arm = ArmView(server, self.description)
        self._catalog = {o.name: o for o in default_scene().objects}
        self.objects = ObjectsView(server, self._catalog)
        self.target = server.scene.add_icosphere(
            TARGET_NAME, radius=0.006, color=REFERENCE_RGB, subdivisions=2
        )
        self.trace = server.scene.add_line_segments(
            "/replay/trace", np.zeros((1, 2, 3), np.float32), TRACE_RGB, thickness=0.0015
        )
        gui = server.gui
        names = ", ".join(Path(f).name for f in tl.files)
        gui.add_markdown(
            f"**Replay** (no control: nothing here reaches the arm) of {names}: "
            f"{len(tl.states)} states over {tl.duration_s:.1f} s."
        )
        self.status = gui.add_markdown("")
        self.slider = gui.add_slider(
            "Time [s]", min=0.0, max=max(tl.duration_s, 0.01), step=0.01, initial_value=0.0
        )
        self.play = gui.add_button("Play / pause")
        self.speed = gui.add_dropdown("Speed", SPEEDS, initial_value="1")
        self.error_plot, self.pressure_plot = add_plots(gui, self.channel_names)

        @self.slider.on_update
        def _(_event: viser.GuiEvent) -> None:
            if self._slider_set_by_player:  # our own move (viser calls back at once)
                return
            self._playing.clear()  # a person moved it: pause there
            self.show(float(self.slider.value))

        @self.play.on_click
        def _(_event: viser.GuiEvent) -> None:
            if self._playing.is_set():
                self._playing.clear()
                return
            if self._t_s >= self.timeline.duration_s:
                self.show(0.0, move_slider=True)
            self._playing.set()

        self.show(0.0)
        self._thread = threading.Thread(target=self._player, name="replay-player", daemon=True)
        self._thread.start()

    def show(self, t_s: float, move_slider: bool = False) -> None:
        """Put the scene, plots and status at recording time `t_s` [s]; `move_slider`: the
        slider too (the player's and Play's moves)."""
        tl = self.timeline
        t_s = min(max(0.0, t_s), tl.duration_s)
        with self._lock:
            self._t_s = t_s
            i = tl.index_at(t_s)
            state = tl.states[i]
            self.arm.redraw_next()
            self.arm.update(state)
            self.target.position = tuple(float(v) for v in state.target_position_m)
            lo = int(np.searchsorted(tl.t_s, t_s - TRACE_S))
            tips = np.array([s.tip_position_m for s in tl.states[lo : i + 1]], dtype=float)
            self.trace.visible = len(tips) >= 2
            if len(tips) >= 2:
                self.trace.points = polyline_segments(tips)
            self.objects.update(self._object_infos(tl.objects_at(t_s)))
            self._plots(t_s)
            self.status.content = (
                f"t = {t_s:.2f} s · mode **{state.mode}** · tip error "
                f"{state.tip_error_m * 100:.2f} cm · prismatic "
                f"{'on' if state.prismatic_enabled else 'locked'}"
                + (f" · faults: {', '.join(state.faults)}" if state.faults else "")
            )
            self.shown_index = i
        if move_slider:  # outside the lock: viser runs the slider's callback right here
            self._slider_set_by_player = True
            try:
                self.slider.value = t_s
            finally:
                self._slider_set_by_player = False

    def _object_infos(self, objects: dict[str, list[float]]) -> list[SceneObjectInfo]:
        catalog = self._catalog
        return [
            SceneObjectInfo(name, catalog[name].kind, pos, list(catalog[name].size_m))
            for name, pos in objects.items()
            if name in catalog
        ]

    def _plots(self, t_s: float) -> None:
        tl = self.timeline
        lo = int(np.searchsorted(tl.t_s, t_s - PLOT_WINDOW_S))
        hi = max(tl.index_at(t_s) + 1, lo + 2)  # two points at least: a plot needs a line
        t = tl.t_s[lo:hi]
        states = tl.states[lo:hi]
        self.error_plot.data = (t, np.array([s.tip_error_m * 100 for s in states]))
        pressures = np.array([s.pressure_pa for s in states], dtype=float) / 1e5
        self.pressure_plot.data = (t, *[pressures[:, k] for k in range(pressures.shape[1])])

    def _player(self) -> None:
        """While playing, advance the shown time by wall time × speed (kept as a float: the
        slider's 0.02 s steps would round slow speeds to a standstill)."""
        period = 1.0 / PLAY_RATE_HZ
        last = time.monotonic()
        while not self._stop.wait(period):
            now = time.monotonic()
            if self._playing.is_set():
                t = self._t_s + (now - last) * float(self.speed.value)
                if t >= self.timeline.duration_s:
                    t = self.timeline.duration_s
                    self._playing.clear()
                self.show(t, move_slider=True)
            last = now

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        if self.server is not None:
            self.server.stop()
            self.server = None
