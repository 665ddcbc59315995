"""What every 3D view of this project shares: the theme, z up, the light, the camera that
frames the arm, the world axes (the served viewer and `sopra replay`)."""

from __future__ import annotations

import contextlib

import numpy as np
import viser
import viser._messages as viser_messages

LOOK_AT_M = np.array([0.0, 0.0, -0.22])
CAMERA_DIRECTION = np.array([0.75, -0.6, 0.45])
CAMERA_DISTANCE_M = 0.65


def set_the_stage(server: viser.ViserServer, panel_label: str) -> None:
    """Theme, panel label, up direction, environment light, initial camera, world axes."""
    server.gui.configure_theme(control_width="medium", show_share_button=False)
    # A share URL is a public tunnel past every access rule: hiding the button is not
    # enough, a browser can still send the request, so viser's handler goes too.
    for message in (viser_messages.ShareUrlRequest, viser_messages.ShareUrlDisconnect):
        with contextlib.suppress(AssertionError, KeyError):
            server._websock_server.unregister_handler(message)
    server.gui.set_panel_label(panel_label)
    server.scene.set_up_direction("+z")
    server.scene.configure_environment_map("city", environment_intensity=0.6)
    camera = server.initial_camera
    camera.look_at = tuple(LOOK_AT_M)
    direction = CAMERA_DIRECTION / np.linalg.norm(CAMERA_DIRECTION)
    camera.position = tuple(LOOK_AT_M + CAMERA_DISTANCE_M * direction)
    camera.up = (0.0, 0.0, 1.0)
    camera.fov = np.deg2rad(55.0)
    server.scene.add_frame("/world", axes_length=0.05, axes_radius=0.0015)
