"""The Qualisys QTM mocap bridge: QTM's 6D bodies on the `mocap/frame` wire (docs/hardware.md).

Settings load without qtm-rt or Zenoh; the bridge's names are imported on first use.
"""

from typing import Any

from hw.qualisys.config import (
    LAB_BODIES,
    LAB_QTM_HOST,
    QTM_PORT,
    QualisysConfigError,
    QualisysSettings,
    load_qualisys_settings,
    qualisys_settings_from_table,
)

_BRIDGE_NAMES = (
    "MissingBodiesError",
    "PacketMismatchError",
    "QualisysBridge",
    "body_from_qtm",
    "frame_from_packet",
    "run",
    "run_bridge",
    "wxyz_from_qtm_rotation",
)

__all__ = [
    "LAB_BODIES",
    "LAB_QTM_HOST",
    "QTM_PORT",
    "QualisysConfigError",
    "QualisysSettings",
    "load_qualisys_settings",
    "qualisys_settings_from_table",
    *_BRIDGE_NAMES,
]


def __getattr__(name: str) -> Any:
    if name in _BRIDGE_NAMES:
        from hw.qualisys import bridge

        return getattr(bridge, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
