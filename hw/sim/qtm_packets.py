"""The QTM RT wire format as the emulated QTM server (`hw.sim.qtm_server`) writes it: packet
and event types, the 12 floats of a 6D body, and the command, XML, error, event, NoMoreData
and data packets, plus the XML of `getparameters`. The protocol facts are in docs/hardware.md.
"""

from __future__ import annotations

import math
import struct
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from enum import IntEnum
from typing import Final

import numpy as np
from numpy.typing import ArrayLike

HEADER: Final = struct.Struct("<II")
"""Every packet's header: size (including these 8 bytes), type."""
_DATA_HEADER: Final = struct.Struct("<qII")
_COMPONENT_6D: Final = struct.Struct("<ihh")
NAN12: Final = (math.nan,) * 12
"""A lost body's 12 floats."""


class PacketType(IntEnum):
    """QTM RT packet types (the `type` of the `<II` header)."""

    ERROR = 0
    COMMAND = 1
    XML = 2
    DATA = 3
    NO_MORE_DATA = 4
    EVENT = 6


class Event(IntEnum):
    """QTM RT event numbers (one byte in an event packet)."""

    CONNECTED = 1
    CONNECTION_CLOSED = 2
    CAPTURE_STARTED = 3
    CAPTURE_STOPPED = 4
    CALIBRATION_STARTED = 6
    CALIBRATION_STOPPED = 7
    RT_FROM_FILE_STARTED = 8
    RT_FROM_FILE_STOPPED = 9
    CAMERA_SETTINGS_CHANGED = 11
    QTM_SHUTTING_DOWN = 12


COMPONENTS: Final = {"6d": 5, "6dres": 11}
"""Streamable components → component type: 6D, and 6D with residual."""


def qtm_body_values(position_m: ArrayLike | None, R: ArrayLike | None = None) -> tuple[float, ...]:
    """QTM's 12 floats of a body: position [mm] and the rotation column-major
    (m[3c + r] = R[r][c]); all NaN for a lost body (position None or not finite)."""
    if position_m is None:
        return NAN12
    p_mm = np.asarray(position_m, dtype=float).reshape(3) * 1000.0
    rot = np.eye(3) if R is None else np.asarray(R, dtype=float).reshape(3, 3)
    values = (*p_mm.tolist(), *rot.flatten(order="F").tolist())
    return values if all(map(math.isfinite, values)) else NAN12


def text_packet(kind: PacketType, text: str) -> bytes:
    """A command, XML or error packet: the text, NUL-terminated."""
    payload = text.encode() + b"\0"
    return HEADER.pack(HEADER.size + len(payload), int(kind)) + payload


def event_packet(event: int) -> bytes:
    """An event packet (one byte: the event number)."""
    return HEADER.pack(HEADER.size + 1, int(PacketType.EVENT)) + bytes([int(event)])


def no_more_data_packet() -> bytes:
    """QTM's answer to a frame request when it is not measuring."""
    return HEADER.pack(HEADER.size, int(PacketType.NO_MORE_DATA))


def data_packet(
    timestamp_us: int,
    frame_number: int,
    bodies: Sequence[Sequence[float]],
    components: Sequence[str] = ("6d",),
    *,
    drop_rate: int = 0,
    out_of_sync_rate: int = 0,
) -> bytes:
    """A data packet of 6D components: `bodies` are 12 floats each (`qtm_body_values`);
    "6dres" adds a residual per body (0 mm, NaN for a lost body)."""
    n = len(bodies)
    flat = [v for body in bodies for v in body]
    parts = []
    for name in components:
        kind = COMPONENTS[name]
        head = _COMPONENT_6D.pack(n, drop_rate, out_of_sync_rate)
        if kind == 5:
            block = struct.pack(f"<{12 * n}f", *flat)
        else:
            with_res = []
            for body in bodies:
                with_res.extend(body)
                with_res.append(body[0] * 0.0)  # 0 mm, NaN when the body is lost
            block = struct.pack(f"<{13 * n}f", *with_res)
        parts.append(HEADER.pack(HEADER.size + len(head) + len(block), kind) + head + block)
    payload = _DATA_HEADER.pack(timestamp_us, frame_number, len(parts)) + b"".join(parts)
    return HEADER.pack(HEADER.size + len(payload), int(PacketType.DATA)) + payload


def parameters_xml(version: str, bodies: Sequence[str], frequency_hz: float) -> str:
    """QTM's answer to `getparameters 6d` (and `general`) in protocol `version`'s layout."""
    root = ET.Element(f"QTM_Parameters_Ver_{version}")
    general = ET.SubElement(root, "General")
    ET.SubElement(general, "Frequency").text = f"{frequency_hz:g}"
    ET.SubElement(general, "Capture_Time").text = "1000"
    six_d = ET.SubElement(root, "The_6D")
    ET.SubElement(six_d, "Bodies").text = str(len(bodies))
    for name in bodies:
        body = ET.SubElement(six_d, "Body")
        ET.SubElement(body, "Name").text = name
        ET.SubElement(body, "Enabled").text = "true"
        ET.SubElement(body, "Color", R="255", G="0", B="0")
        ET.SubElement(body, "MaximumResidual").text = "10"
        ET.SubElement(body, "MinimumMarkersInBody").text = "3"
        ET.SubElement(body, "BoneLengthTolerance").text = "5"
        ET.SubElement(body, "Filter", Preset="No filter")
        ET.SubElement(body, "Points")
        ET.SubElement(body, "Data_origin").text = "0"
        ET.SubElement(body, "Data_orientation").text = "0"
    euler = ET.SubElement(six_d, "Euler")
    for tag, axis in (("First", "X"), ("Second", "Y"), ("Third", "Z")):
        ET.SubElement(euler, tag).text = axis
    return ET.tostring(root, encoding="unicode")
