"""`sopra bridge qualisys`: QTM's 6D bodies on the `mocap/frame` wire, over qtm-rt (asyncio).

A session connects to QTM, reads the 6D body names (their order is the order of the bodies in
every data packet), opens the Zenoh link (its `alive/mocap` token means "streaming") and
publishes one frame per QTM frame, in QTM's own frame, unchanged but for units: m and a unit
quaternion wxyz. A session ends on a disconnect, QTM's "connection closed" or "shutting down"
event, or QTM silent to a probe; the link closes with it (token dropped) and the bridge
reconnects with back-off. Events that may change the bodies re-read them in the session.
`frame_from_packet` is the packet → frame conversion, pure. See docs/hardware.md.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
import math
import signal
import struct
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final

import qtm_rt
from qtm_rt.packet import QRTComponentType, QRTEvent, QRTPacket

from control.rotations import shepperd_wxyz
from hw.keys import Keys
from hw.link import BridgeLink, LinkError
from hw.messages import MessageError, MocapBody, MocapFrame
from hw.qualisys.capture_clock import CaptureClock
from hw.qualisys.config import QualisysSettings
from hw.session import ZenohSettings

_log = logging.getLogger(__name__)

QUAT_NORM_TOL: Final = 1e-3
"""Largest | |q| − 1 | of the quaternion of a matrix taken as a rotation (else: not one)."""
RECONNECT_EVENTS: Final = frozenset({QRTEvent.EventConnectionClosed, QRTEvent.EventQTMShuttingDown})
RESTREAM_EVENTS: Final = frozenset({QRTEvent.EventCaptureStarted, QRTEvent.EventRTfromFileStarted})
"""A new measurement: bodies read again and the stream asked for again."""
REREAD_EVENTS: Final = frozenset(
    {
        QRTEvent.EventConnected,
        QRTEvent.EventCalibrationStopped,
        QRTEvent.EventCameraSettingsChanged,
    }
)
"""Events after which the 6D bodies may differ: read them again."""
_LOST_POSITION: Final = (0.0, 0.0, 0.0)
_LOST_WXYZ: Final = (0.0, 0.0, 0.0, 0.0)  # not a rotation: a placeholder nobody can mistake
_6D: Final = QRTComponentType.Component6d
_6D_HEADER: Final = struct.Struct("<ihh")  # body count, drop rate, out-of-sync rate
_BODY: Final = struct.Struct("<12f")  # position [mm], rotation column-major


class PacketMismatchError(ValueError):
    """A data packet does not fit the 6D bodies read (no 6D component, another body count)."""


class MissingBodiesError(RuntimeError):
    """QTM does not offer a configured body (the message names them and what QTM offers)."""


# --- conversion (pure) -----------------------------------------------------------------------
def wxyz_from_qtm_rotation(m: Sequence[float]) -> list[float] | None:
    """Unit quaternion (w, x, y, z), w ≥ 0, of QTM's column-major rotation matrix
    (m[3c + r] = R[r][c]); None when `m` is not a rotation by the quaternion's norm (|q| off
    by > QUAT_NORM_TOL). A reflection whose quaternion happens to have norm 1 is not caught:
    QTM sends rotations, and a determinant per body would cost the frame a third more."""
    return _wxyz(*m)


def _wxyz(
    r00: float,
    r10: float,
    r20: float,
    r01: float,
    r11: float,
    r21: float,
    r02: float,
    r12: float,
    r22: float,
) -> list[float] | None:
    # QTM's order is by columns; the entries are finite (checked by the caller).
    w, x, y, z = shepperd_wxyz(r00, r01, r02, r10, r11, r12, r20, r21, r22)
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if abs(norm - 1.0) > QUAT_NORM_TOL:
        return None
    if w < 0.0:
        norm = -norm
    return [w / norm, x / norm, y / norm, z / norm]


def body_from_qtm(name: str, values: Sequence[float]) -> MocapBody:
    """One wire body from QTM's 12 floats: position [mm], then the rotation column-major.
    A body QTM lost (NaN), or whose matrix is not a rotation, is invalid with placeholders."""
    x, y, z, r00, r10, r20, r01, r11, r21, r02, r12, r22 = values
    if math.isfinite(sum(values)):  # NaN and ±inf propagate through the sum
        wxyz = _wxyz(r00, r10, r20, r01, r11, r21, r02, r12, r22)
        if wxyz is not None:
            return MocapBody(
                name=name, position_m=[x / 1000.0, y / 1000.0, z / 1000.0], wxyz=wxyz, valid=True
            )
    return MocapBody(name=name, position_m=list(_LOST_POSITION), wxyz=list(_LOST_WXYZ), valid=False)


def frame_from_packet(
    packet: QRTPacket, wire_names: Sequence[str | None], seq: int, t_ns: int
) -> MocapFrame:
    """The wire frame of a QTM data packet's 6D component.

    wire_names: the wire name of each QTM body in packet order (None: not published; the others
    non-empty and unique, as `wire_names_for` gives); seq, t_ns: the frame's counter and the
    bridge's stamp [ns], in [0, 2**63). QTM's frame number and timestamp [µs] go beside them.
    The frame passes `validate_mocap_frame` for any packet bytes (checked as it is built), so
    the bridge publishes it without validating it twice. Raises PacketMismatchError when the
    packet has no 6D component, a truncated one, or another number of bodies than `wire_names`.
    """
    position = packet.components.get(_6D)
    if position is None:
        raise PacketMismatchError("data packet without a 6D component")
    data = packet.data
    try:
        n = _6D_HEADER.unpack_from(data, position)[0]
    except struct.error as exc:
        raise PacketMismatchError(f"truncated 6D component: {exc}") from None
    if n != len(wire_names):
        raise PacketMismatchError(
            f"data packet has {n} bodies, QTM's 6D parameters list {len(wire_names)}"
        )
    start = position + _6D_HEADER.size
    end = start + n * _BODY.size
    if len(data) < end:
        raise PacketMismatchError(f"truncated 6D component: {len(data)} bytes, need {end}")
    rows = _BODY.iter_unpack(memoryview(data)[start:end])  # n rows: the count was checked
    bodies = [
        body_from_qtm(name, values)
        for name, values in zip(wire_names, rows, strict=True)
        if name is not None
    ]
    timestamp = packet.timestamp
    return MocapFrame(
        seq=seq,
        t_ns=t_ns,
        bodies=bodies,
        source_frame=packet.framenumber,
        source_t_us=timestamp if timestamp >= 0 else None,
    )


def body_names_from_xml(xml: bytes | str) -> list[str]:
    """QTM's 6D body names in order from its `getparameters 6d` XML; ValueError if unreadable."""
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        raise ValueError(f"QTM's 6D parameters are not XML: {exc}") from None
    six_d = root.find("The_6D")
    if six_d is None:
        raise ValueError("QTM's parameters have no The_6D section")
    return [(body.findtext("Name") or "") for body in six_d.findall("Body")]


def wire_names_for(qtm_names: Sequence[str], bodies: Mapping[str, str]) -> tuple[str | None, ...]:
    """Wire name per QTM body (None for bodies not mapped, and for repeats of a QTM name);
    raises MissingBodiesError naming the configured bodies QTM does not offer."""
    missing = [name for name in bodies if name not in qtm_names]
    if missing:
        wanted = ", ".join(f"{name!r} ({bodies[name]})" for name in missing)
        offered = ", ".join(repr(n) for n in qtm_names) or "no 6D bodies"
        raise MissingBodiesError(
            f"QTM does not offer configured bod{'y' if len(missing) == 1 else 'ies'} {wanted}; "
            f"QTM offers {offered}"
        )
    seen: set[str] = set()
    out: list[str | None] = []
    for name in qtm_names:
        out.append(bodies.get(name) if name not in seen else None)
        seen.add(name)
    return tuple(out)


# --- the bridge ------------------------------------------------------------------------------
class _End(enum.Enum):
    RETRY = "retry"
    MISSING = "missing"


@dataclass
class BridgeStats:
    """Counters of a bridge's life (for logs and tests)."""

    sessions: int = 0
    """QTM connections that reached streaming."""
    frames: int = 0
    """Frames published."""
    invalid_bodies: int = 0
    """Bodies published invalid (QTM lost them)."""
    dropped_packets: int = 0
    """Data packets not published (while the bodies are read again, or unusable)."""
    parameter_reads: int = 0


class _TransportTrap:
    """The running loop, but remembers the transports it creates: `qtm_rt.connect` loses its
    transport when its version handshake is cancelled by our timeout, leaking the socket."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self.transports: list[asyncio.BaseTransport] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._loop, name)

    async def create_connection(self, *args: Any, **kwargs: Any) -> Any:
        transport, protocol = await self._loop.create_connection(*args, **kwargs)
        self.transports.append(transport)
        return transport, protocol

    def close(self) -> None:
        for transport in self.transports:
            transport.close()


class QualisysBridge:
    """QTM → `mocap/frame`. `run(stop)` returns 0 when stopped, 2 when QTM does not offer a
    configured body at the first parameter read, 1 when the Zenoh session cannot open.

    clock_ns: the host's clock (wall clock, as the simulated bridge); a frame's `t_ns` is its
    capture time on it (`CaptureClock`: QTM's stamp plus the smallest delay seen).
    """

    def __init__(
        self,
        settings: QualisysSettings,
        zenoh: ZenohSettings,
        keys: Keys,
        *,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.settings = settings
        self.zenoh = zenoh
        self.keys = keys
        self.stats = BridgeStats()
        self.error: str | None = None
        """The reason `run` returned 2 or 1."""
        self.qtm_names: tuple[str, ...] = ()
        """QTM's 6D bodies at the newest parameter read."""
        self._clock_ns = clock_ns
        self._seq = 0  # counts published frames across sessions, so it only grows
        self._capture_clock = CaptureClock()
        self._link: BridgeLink | None = None
        self._names: tuple[str | None, ...] | None = None  # None: packets are dropped
        self._notices: asyncio.Queue[tuple[str, Any]] | None = None
        self._last_packet_s = 0.0

    @property
    def where(self) -> str:
        return f"QTM at {self.settings.host}:{self.settings.port}"

    async def run(self, stop: asyncio.Event) -> int:
        """Stream until `stop` is set, reconnecting with back-off; the exit code."""
        s = self.settings
        delay = s.reconnect_min_s
        stopping = asyncio.ensure_future(stop.wait())
        try:
            while not stop.is_set():
                sessions = self.stats.sessions
                session = asyncio.ensure_future(self._session())
                await asyncio.wait({session, stopping}, return_when=asyncio.FIRST_COMPLETED)
                if not session.done():
                    session.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await session
                    break
                try:
                    end, reason = session.result()
                except Exception as exc:  # e.g. SessionError: Zenoh cannot open
                    self.error = f"{type(exc).__name__}: {exc}"
                    _log.error("%s", self.error)
                    return 1
                if end is _End.MISSING and self.stats.sessions == 0:
                    self.error = reason
                    _log.error("%s", reason)
                    return 2
                if self.stats.sessions > sessions:
                    delay = s.reconnect_min_s  # it streamed: the trouble is new
                _log.warning("%s; reconnecting in %.1f s", reason, delay)
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(asyncio.shield(stopping), delay)
                delay = min(2.0 * delay, s.reconnect_max_s)
        finally:
            stopping.cancel()
        return 0

    async def _session(self) -> tuple[_End, str]:
        """One QTM connection, from connect to its end (the reason why)."""
        s = self.settings
        notices: asyncio.Queue[tuple[str, Any]] = asyncio.Queue()
        self._notices = notices
        self._capture_clock.reset()  # another connection: QTM's clock may have restarted
        trap = _TransportTrap(asyncio.get_running_loop())
        try:
            conn = await asyncio.wait_for(
                qtm_rt.connect(
                    s.host,
                    port=s.port,
                    version=s.version,
                    on_event=lambda event: notices.put_nowait(("event", event)),
                    on_disconnect=lambda exc: notices.put_nowait(("disconnect", exc)),
                    timeout=s.timeout_s,
                    loop=trap,
                ),
                s.timeout_s,
            )
        except TimeoutError:
            trap.close()
            return _End.RETRY, f"{self.where} did not answer within {s.timeout_s:g} s"
        if conn is None:
            trap.close()
            return _End.RETRY, f"cannot connect to {self.where} (version {s.version})"
        try:
            return await self._connected(conn, notices)
        except TimeoutError:
            if not conn.has_transport():
                return _End.RETRY, f"{self.where} closed the connection"
            return _End.RETRY, f"{self.where} left a command unanswered for {s.timeout_s:g} s"
        except qtm_rt.QRTCommandException as exc:
            return _End.RETRY, f"{self.where} refused a command: {exc}"
        except MissingBodiesError as exc:
            return _End.MISSING, str(exc)
        finally:
            self._names = None
            if conn.has_transport():
                conn.disconnect()
            trap.close()

    async def _read_bodies(self, conn: qtm_rt.QRTConnection) -> tuple[str | None, ...]:
        xml = await conn.get_parameters(parameters=["6d"])
        self.stats.parameter_reads += 1
        try:
            qtm_names = body_names_from_xml(xml)
        except ValueError as exc:
            raise qtm_rt.QRTCommandException(str(exc)) from None
        self.qtm_names = tuple(qtm_names)
        return wire_names_for(qtm_names, self.settings.bodies)

    async def _connected(
        self, conn: qtm_rt.QRTConnection, notices: asyncio.Queue[tuple[str, Any]]
    ) -> tuple[_End, str]:
        version = (await conn.qtm_version()).decode(errors="replace")
        names = await self._read_bodies(conn)
        link = BridgeLink(self.zenoh, self.keys, 1, valves=False, mocap=True)  # no valve role
        starting = asyncio.ensure_future(asyncio.to_thread(link.start))  # blocks ≤ ~0.5 s
        try:
            await asyncio.shield(starting)
            self._link = link
            self._names = names
            await conn.stream_frames(frames="allframes", components=["6d"], on_packet=self._packet)
            self.stats.sessions += 1
            published = ", ".join(
                f"{q} → {w}" for q, w in zip(self.qtm_names, names, strict=True) if w
            )
            _log.info("streaming from %s (%s): %s", self.where, version, published)
            return await self._serve(conn, notices)
        finally:
            self._names = None
            self._link = None
            with contextlib.suppress(Exception):
                await starting
            await asyncio.to_thread(link.close)

    async def _serve(
        self, conn: qtm_rt.QRTConnection, notices: asyncio.Queue[tuple[str, Any]]
    ) -> tuple[_End, str]:
        """Handle QTM's events until the session ends; probe QTM when frames stop."""
        s = self.settings
        self._last_packet_s = time.monotonic()
        # Bodies read after the last mismatch, and the frames published by then.
        mismatched: tuple[tuple[str, ...], int] | None = None
        while True:
            try:
                kind, detail = await asyncio.wait_for(notices.get(), s.timeout_s)
            except TimeoutError:
                if time.monotonic() - self._last_packet_s >= s.timeout_s:
                    # No frames (QTM not measuring, or the link is dead): a command tells.
                    await conn.qtm_version()
                    self._last_packet_s = time.monotonic()
                continue
            if kind == "disconnect":
                return _End.RETRY, f"{self.where} closed the connection ({detail or 'no error'})"
            if kind == "event" and detail in RECONNECT_EVENTS:
                return _End.RETRY, f"{self.where} sent {detail.name}"
            if kind == "mismatch" and mismatched == (self.qtm_names, self.stats.frames):
                # Reading again did not help (QTM's packets and parameters disagree): do not
                # loop on it at the frame rate; reconnect with back-off.
                return _End.RETRY, f"{self.where}: {detail}, again after reading the bodies"
            if kind == "mismatch" or detail in REREAD_EVENTS or detail in RESTREAM_EVENTS:
                why = detail if kind == "mismatch" else detail.name
                _log.info("%s: %s; reading its 6D bodies again", self.where, why)
                self._names = None
                names = await self._read_bodies(conn)
                mismatched = (self.qtm_names, self.stats.frames) if kind == "mismatch" else None
                if kind == "event" and detail in RESTREAM_EVENTS:
                    # Nothing yields between the two (a done future is awaited without a
                    # switch), so no packet of the old stream reaches qtm-rt unrouted.
                    await conn.stream_frames_stop()
                    self._names = names
                    await conn.stream_frames(components=["6d"], on_packet=self._packet)
                self._names = names
            else:
                _log.debug("%s: event %s", self.where, detail)

    def _packet(self, packet: QRTPacket) -> None:
        """qtm-rt's on_packet (loop thread): convert and publish; never raises into qtm-rt,
        whose receiver would drop the connection."""
        names, link = self._names, self._link
        if names is None or link is None:
            self.stats.dropped_packets += 1
            return
        # Capture time, not arrival: the estimator's velocities must not see transport jitter.
        t_ns = self._capture_clock.host_ns(packet.timestamp, self._clock_ns())
        self._last_packet_s = time.monotonic()
        try:
            frame = frame_from_packet(packet, names, self._seq, t_ns)
            link.publish_mocap_frame(frame, checked=True)  # valid as built: skip a second check
        except PacketMismatchError as exc:
            self.stats.dropped_packets += 1
            self._names = None  # until the bodies are read again
            if self._notices is not None:
                self._notices.put_nowait(("mismatch", str(exc)))
            return
        except (MessageError, LinkError) as exc:
            self.stats.dropped_packets += 1
            _log.warning("frame %d not published: %s", self._seq, exc)
            return
        except Exception:
            self.stats.dropped_packets += 1
            _log.exception("frame %d not published", self._seq)
            return
        self._seq += 1
        self.stats.frames += 1
        self.stats.invalid_bodies += sum(1 for b in frame.bodies if not b.valid)


async def run_bridge(
    settings: QualisysSettings,
    zenoh: ZenohSettings,
    keys: Keys,
    *,
    stop: asyncio.Event | None = None,
) -> int:
    """Run the Qualisys bridge until `stop` is set (forever without one); the exit code:
    0 stopped, 2 a configured body QTM does not offer (at the first read), 1 Zenoh failed."""
    bridge = QualisysBridge(settings, zenoh, keys)
    return await bridge.run(stop if stop is not None else asyncio.Event())


def run(settings: QualisysSettings, zenoh: ZenohSettings, keys: Keys) -> int:
    """`run_bridge` in a fresh event loop, stopped by SIGINT or SIGTERM; the exit code."""

    async def main() -> int:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        try:
            return await run_bridge(settings, zenoh, keys, stop=stop)
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)

    return asyncio.run(main())
