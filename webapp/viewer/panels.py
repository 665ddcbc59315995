"""The viewer's GUI panel: e-stop and reset, prismatic joint, workspace hull, tasks, status
and live plots. All handles are server-scoped, so every browser sees the same widgets and
values; the panel only forwards user actions to `PanelActions` and shows what it is given.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
import viser
import viser.uplot

from webapp.viewer.workspace_view import CHOICES, HIDDEN

PRESSURE_COLOURS = (
    "#e6194b",
    "#f58231",
    "#ffe119",
    "#3cb44b",
    "#42d4f4",
    "#4363d8",
    "#911eb4",
    "#a9a9a9",
)
TRAJECTORIES = ("helix", "circle", "line")


class PanelActions(Protocol):
    """What the panel's widgets ask for (called on viser's threads)."""

    def on_prismatic(self, enabled: bool, client: viser.ClientHandle | None) -> None: ...
    def on_estop(self, client: viser.ClientHandle | None) -> None: ...
    def on_reset(self, client: viser.ClientHandle | None) -> None: ...
    def on_trajectory(self, shape: str, client: viser.ClientHandle | None) -> None: ...
    def on_pick_place(self, client: viser.ClientHandle | None) -> None: ...
    def on_workspace(self, choice: str) -> None: ...


def add_plots(
    gui: viser.GuiApi, channel_names: Sequence[str]
) -> tuple[viser.GuiUplotHandle, viser.GuiUplotHandle]:
    """The tip-error plot [cm] and the pressures plot [bar], one series per channel (the
    live view and `sopra replay` both show them)."""
    x = np.zeros(2)
    error_plot = gui.add_uplot(
        (x, np.zeros(2)),
        (
            viser.uplot.Series(label="t [s]"),
            viser.uplot.Series(label="tip error [cm]", stroke="#d62728", width=2),
        ),
        title="Tip error [cm]",
        scales={"x": viser.uplot.Scale(time=False, auto=True)},
        legend=viser.uplot.Legend(show=False),
        aspect=2.0,
    )
    pressure_plot = gui.add_uplot(
        (x, *[np.zeros(2) for _ in channel_names]),
        (
            viser.uplot.Series(label="t [s]"),
            *[
                viser.uplot.Series(label=name, stroke=colour, width=1.5)
                for name, colour in zip(channel_names, PRESSURE_COLOURS, strict=False)
            ],
        ),
        title="Pressures [bar]",
        scales={"x": viser.uplot.Scale(time=False, auto=True)},
        legend=viser.uplot.Legend(show=True),
        aspect=1.4,
    )
    return error_plot, pressure_plot


class Panels:
    """Widgets on one server's GUI."""

    def __init__(
        self,
        server: viser.ViserServer,
        channel_names: Sequence[str],
        actions: PanelActions,
        workspace_available: bool,
    ) -> None:
        gui = server.gui
        self.actions = actions
        self.estop = gui.add_button("E-STOP", color="red", hint="Vent all channels at once")
        self.reset = gui.add_button("Reset", hint="Re-arm, holding the current pose")
        self.status = gui.add_markdown("waiting for telemetry…")
        with gui.add_folder("Arm"):
            self.prismatic = gui.add_checkbox(
                "Prismatic joint", True, hint="Off: the stage is locked at its extension"
            )
            self.workspace = gui.add_dropdown(
                "Workspace hull",
                CHOICES,
                initial_value=HIDDEN,
                disabled=not workspace_available,
            )
            self.workspace_note = gui.add_markdown("")
        with gui.add_folder("Tasks"):
            self.trajectories = {
                shape: gui.add_button(shape.capitalize(), hint=f"Track the paper's {shape}")
                for shape in TRAJECTORIES
            }
            self.pick_place = gui.add_button(
                "Pick and place", hint="Pick the object; into a tape roll or back out"
            )
        with gui.add_folder("Plots"):
            self.error_plot, self.pressure_plot = add_plots(gui, channel_names)
        self.n_channels = len(channel_names)
        self._wire()

    def _wire(self) -> None:
        actions = self.actions

        @self.estop.on_click
        async def _(event: viser.GuiEvent) -> None:
            # On viser's loop, no thread-pool hop: the request is queued at once.
            actions.on_estop(event.client)

        @self.reset.on_click
        async def _(event: viser.GuiEvent) -> None:
            actions.on_reset(event.client)

        @self.prismatic.on_update
        async def _(event: viser.GuiEvent) -> None:
            # On viser's loop, right after it set the box from the browser's message: the
            # value read here is the browser's (telemetry syncs the box on this loop too).
            if event.client_id is None:
                return  # the viewer synced the box from telemetry: not a request
            actions.on_prismatic(bool(self.prismatic.value), event.client)

        @self.workspace.on_update
        def _(_: viser.GuiEvent) -> None:
            actions.on_workspace(str(self.workspace.value))

        for shape, button in self.trajectories.items():
            button.on_click(lambda event, shape=shape: actions.on_trajectory(shape, event.client))
        self.pick_place.on_click(lambda event: actions.on_pick_place(event.client))

    # --- from the viewer's update thread ----------------------------------------------------
    def show_status(self, text: str) -> None:
        if self.status.content != text:
            self.status.content = text

    def show_workspace_note(self, text: str) -> None:
        if self.workspace_note.content != text:
            self.workspace_note.content = text

    def sync_prismatic(self, enabled: bool) -> None:
        """Show the runtime's prismatic mode (fires our callback with client None); on viser's
        loop (see `Viewer`), so it never lands between a browser's click and its request."""
        if self.prismatic.value != enabled:
            self.prismatic.value = enabled

    def show_plots(self, t_s: np.ndarray, error_cm: np.ndarray, pressure_bar: np.ndarray) -> None:
        """Plot series: times (N,) [s], tip error (N,) [cm], pressures (N, channels) [bar]."""
        if len(t_s) < 2:
            return
        self.error_plot.data = (t_s, error_cm)
        columns = [pressure_bar[:, i] for i in range(self.n_channels)]
        self.pressure_plot.data = (t_s, *columns)
