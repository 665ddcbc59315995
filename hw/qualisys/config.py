"""Settings of the Qualisys (QTM RT) mocap bridge and their loader from the robot description.

The TOML tables are `[bridge.qualisys]` (host, port, version, timeout_s, reconnect_min_s,
reconnect_max_s) and `[bridge.qualisys.bodies]` (QTM body name = wire body name). Every key is
optional; a missing one takes the lab's value below. See docs/hardware.md.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from types import MappingProxyType
from typing import Any, Final

from control.description import DescriptionError, read_description_document

LAB_QTM_HOST: Final = "192.168.0.101"
"""The QTM PC of the lab's mobile rack (srl-ethz/mobilerack-interface README, before its
client switched to QTM's UDP discovery)."""
QTM_PORT: Final = 22223
"""QTM's little-endian RT port (the one qtm-rt speaks)."""
LAB_BODIES: Final[Mapping[str, str]] = MappingProxyType(
    {"0": "mount", "1": "stage", "2": "seg1", "3": "tip"}
)
"""The lab's QTM bodies: "0" the base (top) frame, "1" the prismatic link, then one per
segment end (srl-ethz/3d-soft-trunk MotionCapture.cpp, prismatic branches); scene objects,
when tracked, follow as "4", "5", … and must be added to the table by hand."""
TABLE: Final = "bridge.qualisys"
_VERSION = re.compile(r"^(\d+)\.(\d+)$")
_FORBIDDEN = re.compile(r"[\x00-\x1f]")
_BLANK = re.compile(r"[\s\x00-\x1f]")


class QualisysConfigError(DescriptionError):
    """A Qualisys bridge setting is wrong; the message is one line naming the key
    (``bridge.qualisys.port: must be an integer in 1…65535, got 0``), `key` holds it."""

    def __init__(self, key: str, reason: str) -> None:
        self.key = key
        self.reason = reason
        super().__init__(f"{key}: {reason}")


@dataclass(frozen=True)
class QualisysSettings:
    """Where QTM is and which of its 6D bodies go on the wire under which name.

    Every default is the lab's (or qtm-rt's, for `version`), except the timings, chosen.
    """

    host: str = LAB_QTM_HOST
    """QTM's host name or IP address."""
    port: int = QTM_PORT
    version: str = "1.25"
    """QTM RT protocol version asked for (qtm-rt 3.1 supports 1.8 … 1.25)."""
    timeout_s: float = 3.0
    """Answer timeout of every QTM command, and the silence after which the bridge probes
    QTM (a dead link is noticed within about twice this) [s]."""
    reconnect_min_s: float = 0.2
    """First wait before reconnecting; doubles on each failure [s]."""
    reconnect_max_s: float = 5.0
    """Longest wait between reconnection attempts [s]."""
    bodies: Mapping[str, str] = field(default_factory=lambda: LAB_BODIES)
    """QTM body name → wire body name (`mount`, `stage`, `seg1`, `tip`, scene objects)."""

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host or _BLANK.search(self.host):
            raise QualisysConfigError("host", f"must be a host name or address, got {self.host!r}")
        if type(self.port) is not int or not 1 <= self.port <= 65535:
            raise QualisysConfigError("port", f"must be an integer in 1…65535, got {self.port!r}")
        m = _VERSION.match(self.version) if isinstance(self.version, str) else None
        if m is None or (int(m[1]), int(m[2])) < (1, 8):
            raise QualisysConfigError(
                "version", f"must read MAJOR.MINOR, at least 1.8, got {self.version!r}"
            )
        for name in ("timeout_s", "reconnect_min_s", "reconnect_max_s"):
            _check_seconds(name, getattr(self, name))
        if self.reconnect_max_s < self.reconnect_min_s:
            raise QualisysConfigError(
                "reconnect_max_s",
                f"must be >= reconnect_min_s ({self.reconnect_min_s}), got {self.reconnect_max_s}",
            )
        object.__setattr__(self, "bodies", MappingProxyType(_checked_bodies(self.bodies)))


def _check_seconds(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise QualisysConfigError(name, f"must be a number of seconds, got {value!r}")
    if not (math.isfinite(value) and 0.0 < value <= 600.0):
        raise QualisysConfigError(name, f"must be in (0, 600] s, got {value!r}")


def _checked_bodies(bodies: object) -> dict[str, str]:
    if not isinstance(bodies, Mapping):
        raise QualisysConfigError("bodies", "must be a table of QTM name = wire name")
    if not bodies:
        raise QualisysConfigError("bodies", "must map at least one QTM body")
    out: dict[str, str] = {}
    wire_names: dict[str, str] = {}
    for qtm_name, wire_name in bodies.items():
        key = f"bodies.{qtm_name}"
        if not isinstance(qtm_name, str) or not qtm_name:
            raise QualisysConfigError(
                "bodies", f"QTM body names must be non-empty, got {qtm_name!r}"
            )
        if not isinstance(wire_name, str) or not wire_name.strip() or _FORBIDDEN.search(wire_name):
            raise QualisysConfigError(key, f"must be a wire body name, got {wire_name!r}")
        if wire_name in wire_names:
            raise QualisysConfigError(
                key, f"wire name {wire_name!r} is also given to QTM body {wire_names[wire_name]!r}"
            )
        wire_names[wire_name] = qtm_name
        out[qtm_name] = wire_name
    return out


_KEYS: Final = frozenset(f.name for f in fields(QualisysSettings))


def qualisys_settings_from_table(table: object, where: str = TABLE) -> QualisysSettings:
    """Settings from a parsed `[bridge.qualisys]` table (missing keys take the defaults)."""
    if not isinstance(table, dict):
        raise QualisysConfigError(where, "must be a table")
    for key in table:
        if key not in _KEYS:
            known = ", ".join(sorted(_KEYS))
            raise QualisysConfigError(f"{where}.{key}", f"unknown key (known: {known})")
    values: dict[str, Any] = dict(table)
    if "bodies" in values and not isinstance(values["bodies"], dict):
        raise QualisysConfigError(f"{where}.bodies", "must be a table of QTM name = wire name")
    try:
        return QualisysSettings(**values)
    except QualisysConfigError as exc:
        raise QualisysConfigError(f"{where}.{exc.key}", exc.reason) from None


def load_qualisys_settings(path: str | Path | None = None) -> QualisysSettings:
    """Read `[bridge.qualisys]` of a robot description TOML (default ``urdf/sopra.toml``);
    the lab's defaults when the table is absent. Raises QualisysConfigError."""
    data = read_description_document(path, QualisysConfigError)
    bridge = data.get("bridge", {})
    if not isinstance(bridge, dict):
        raise QualisysConfigError("bridge", "must be a table")
    if "qualisys" not in bridge:
        return QualisysSettings()
    return qualisys_settings_from_table(bridge["qualisys"])
