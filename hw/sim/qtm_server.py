"""An emulated Qualisys QTM real-time server: 6D bodies over the QTM RT protocol (TCP,
little-endian port), written from the protocol and checked against the qtm-rt client.

Packets are `<II` (size including these 8 bytes, type) + payload; commands, XML and errors
are NUL-terminated text, an event is one byte, a data packet is `<qII` (timestamp [µs],
frame number, component count) + components; `hw.sim.qtm_packets` writes them. See
docs/hardware.md.

The owner feeds frames: `publish(bodies)` on the server's loop (`publish_threadsafe` from
any thread), or a `frame_source` the server polls at `rate_hz`. Bodies are matched by name
to the server's 6D body list (`set_bodies`); a listed body that is absent or given as lost
goes out as NaN, as QTM sends a body it lost. `send_event`, `stop_measurement`,
`drop_connections`, `answering` (False: hung) and `stop()`/`start()` (same port) emulate
QTM's other behaviours.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Final, NamedTuple

from numpy.typing import ArrayLike

from hw.sim.qtm_packets import (
    COMPONENTS,
    HEADER,
    NAN12,
    Event,
    PacketType,
    data_packet,
    event_packet,
    no_more_data_packet,
    parameters_xml,
    qtm_body_values,
    text_packet,
)

_log = logging.getLogger(__name__)

GREETING: Final = "QTM RT Interface connected"
QTM_VERSION: Final = "QTM Version is 2024.2 (build 12345, sopra-teleop emulator)"
MAX_WRITE_BUFFER_BYTES: Final = 1 << 20
"""A client whose unsent data exceeds this misses frames (counted) instead of queueing them."""
_VERSION = re.compile(r"^\d+\.\d+$")


class BodyPose(NamedTuple):
    """One 6D body as the owner gives it, in QTM's frame; `position_m` None = lost."""

    name: str
    position_m: ArrayLike | None
    """p_qtm_body (3,) [m]."""
    R: ArrayLike | None = None
    """R_qtm_body (3, 3); identity when omitted."""


FrameSource = Callable[[], Iterable[BodyPose] | None]
"""Called at `rate_hz`: this frame's bodies, or None when there is no frame (not measuring)."""


@dataclass
class _Stream:
    """What one client asked `streamframes` for."""

    components: tuple[str, ...]
    min_interval_us: float = 0.0  # frequency:N
    divisor: int = 1  # frequencydivisor:N
    last_sent_us: int | None = None
    counter: int = 0

    def due(self, timestamp_us: int) -> bool:
        self.counter += 1
        if (self.counter - 1) % self.divisor:
            return False
        last = self.last_sent_us
        if last is not None and timestamp_us - last < self.min_interval_us:
            return False
        self.last_sent_us = timestamp_us
        return True


def _parse_stream(args: list[str]) -> _Stream:
    """`streamframes <frames> <component…>`; raises ValueError with QTM-like text."""
    if len(args) < 2:
        raise ValueError("Parse error: streamframes needs a rate and components")
    rate, *components = (a.lower() for a in args)
    stream = _Stream(components=tuple(components))
    for name in components:
        if name not in COMPONENTS:
            raise ValueError(f"Parse error: component {name!r} is not emulated (6d, 6dres)")
    try:
        if rate == "allframes":
            pass
        elif rate.startswith("frequency:"):
            hz = float(rate.split(":", 1)[1])
            if not hz > 0:
                raise ValueError
            stream.min_interval_us = 1e6 / hz * 0.999  # tolerate timestamp rounding
        elif rate.startswith("frequencydivisor:"):
            stream.divisor = int(rate.split(":", 1)[1])
            if stream.divisor < 1:
                raise ValueError
        else:
            raise ValueError
    except ValueError:
        raise ValueError(f"Parse error: bad frame rate {rate!r}") from None
    return stream


class _Client(asyncio.Protocol):
    """One RT connection: parses the client's packets, holds its stream request."""

    def __init__(self, server: QtmServer) -> None:
        self.server = server
        self.transport: asyncio.Transport | None = None
        self.version = "1.25"
        self.stream: _Stream | None = None
        self.missed_frames = 0
        self._buffer = b""

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self.server._clients.add(self)
        if self.server.answering:
            self.send(text_packet(PacketType.COMMAND, GREETING))

    def connection_lost(self, exc: Exception | None) -> None:
        self.server._clients.discard(self)
        self.transport = None

    def send(self, data: bytes) -> bool:
        t = self.transport
        if t is None or t.is_closing():
            return False
        if t.get_write_buffer_size() > MAX_WRITE_BUFFER_BYTES:
            return False
        t.write(data)
        return True

    def data_received(self, data: bytes) -> None:
        self._buffer += data
        while len(self._buffer) >= HEADER.size:
            size, kind = HEADER.unpack_from(self._buffer)
            if size < HEADER.size:
                _log.warning("client sent a packet of size %d: closing it", size)
                if self.transport is not None:
                    self.transport.close()
                self._buffer = b""
                return
            if len(self._buffer) < size:
                return
            payload, self._buffer = self._buffer[HEADER.size : size], self._buffer[size:]
            text = payload.rstrip(b"\0").decode(errors="replace")
            if not self.server.answering:
                self.server.commands.append(text)
            elif kind == PacketType.COMMAND:
                self.server._command(self, text)
            elif kind == PacketType.XML:
                self.send(text_packet(PacketType.ERROR, "Setting parameters is not emulated"))
            else:
                self.send(text_packet(PacketType.ERROR, f"Parse error: packet type {kind}"))


class QtmServer:
    """The emulated QTM RT server on `host:port` (port 0: any free one, kept for restarts).

    bodies: the 6D body names in QTM's order; frequency_hz: the capture rate it reports;
    frame_source and rate_hz: a provider the server polls (else the owner calls `publish`).
    Use it on one asyncio loop; only `publish_threadsafe` may be called from other threads.
    """

    def __init__(
        self,
        bodies: Sequence[str],
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        frequency_hz: float = 200.0,
        frame_source: FrameSource | None = None,
        rate_hz: float | None = None,
    ) -> None:
        if not frequency_hz > 0:
            raise ValueError(f"frequency_hz must be > 0, got {frequency_hz}")
        self.host = host
        self._port = port
        self.frequency_hz = frequency_hz
        self.frame_source = frame_source
        self.rate_hz = rate_hz if rate_hz is not None else frequency_hz
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")
        self.measuring = True
        """Frames are sent only while measuring; `streamframes` is answered by NoMoreData
        when not (qtm-rt takes that as the stream's answer)."""
        self.answering = True
        """False emulates a hung QTM: connections stay open, nothing is answered or sent."""
        self.frame_number = 0
        self.commands: deque[str] = deque(maxlen=1000)
        """The newest commands received, in order (for tests)."""
        self._bodies: tuple[str, ...] = ()
        self.set_bodies(bodies, notify=False)
        self._clients: set[_Client] = set()
        self._server: asyncio.Server | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._pump: asyncio.Task[None] | None = None
        self._t0 = time.monotonic()
        self._last: tuple[int, int, list[Sequence[float]]] | None = None

    # --- life cycle ------------------------------------------------------------------------
    @property
    def port(self) -> int:
        """The listening port (known after the first `start`)."""
        return self._port

    @property
    def bodies(self) -> tuple[str, ...]:
        return self._bodies

    @property
    def clients(self) -> int:
        """Connected RT clients."""
        return len(self._clients)

    @property
    def streaming_clients(self) -> int:
        """Clients with a frame stream set up."""
        return sum(1 for c in self._clients if c.stream is not None)

    async def start(self) -> int:
        """Listen (again, on the same port after a `stop`); returns the port."""
        if self._server is not None:
            raise RuntimeError("QtmServer is already started")
        self._loop = asyncio.get_running_loop()
        self._server = await self._loop.create_server(
            lambda: _Client(self), self.host, self._port, reuse_address=True
        )
        self._port = int(self._server.sockets[0].getsockname()[1])
        if self.frame_source is not None:
            self._pump = asyncio.create_task(self._run_source(self.frame_source, self.rate_hz))
        return self._port

    async def stop(self) -> None:
        """Stop listening, close every connection, stop polling the frame source."""
        if self._pump is not None:
            self._pump.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._pump
            self._pump = None
        server, self._server = self._server, None
        if server is not None:
            server.close()
        for client in list(self._clients):
            if client.transport is not None:
                client.transport.close()
        if server is not None:
            await server.wait_closed()
        self._clients.clear()

    async def qtm_shutdown(self) -> None:
        """As QTM quitting: the "QTM shutting down" event to every client, then `stop()`."""
        self.send_event(Event.QTM_SHUTTING_DOWN)
        await asyncio.sleep(0.01)  # let the event reach the sockets before the close
        await self.stop()

    def drop_connections(self) -> None:
        """Abort every connection without a word (a cable pulled); keeps listening."""
        for client in list(self._clients):
            if client.transport is not None:
                client.transport.abort()

    # --- what QTM offers -------------------------------------------------------------------
    def set_bodies(self, bodies: Sequence[str], *, notify: bool = True) -> None:
        """Define the 6D bodies (QTM's order); notify: send "camera settings changed"."""
        names = tuple(bodies)
        if any(not isinstance(n, str) or not n for n in names):
            raise ValueError(f"body names must be non-empty strings, got {names!r}")
        self._bodies = names
        self._last = None  # a frame of the old body list must not be served again
        if notify:
            self.send_event(Event.CAMERA_SETTINGS_CHANGED)

    def send_event(self, event: int) -> None:
        """Send QTM event `event` (see `Event`) to every client (none while hung)."""
        if not self.answering:
            return
        packet = event_packet(event)
        for client in list(self._clients):
            client.send(packet)

    def start_measurement(self) -> None:
        """Measuring again: the "capture started" event; frames flow on `publish`."""
        self.measuring = True
        self.send_event(Event.CAPTURE_STARTED)

    def stop_measurement(self) -> None:
        """Not measuring: NoMoreData to streaming clients and "capture stopped"; `publish`
        sends nothing until `start_measurement`."""
        self.measuring = False
        self._last = None
        packet = no_more_data_packet()
        for client in list(self._clients):
            if client.stream is not None:
                client.send(packet)
        self.send_event(Event.CAPTURE_STOPPED)

    # --- frames ----------------------------------------------------------------------------
    def publish(self, bodies: Iterable[BodyPose], *, timestamp_us: int | None = None) -> int:
        """Send one frame to every streaming client (on the server's loop); the number of
        clients sent to. Listed bodies not in `bodies`, or lost, go out as NaN; names not
        listed are ignored. timestamp_us: QTM's stamp, by default µs since the server was
        made."""
        if not (self.measuring and self.answering):
            return 0
        given = {}
        for body in bodies:
            pose = body if isinstance(body, BodyPose) else BodyPose(*body)
            given[pose.name] = pose
        values = [
            qtm_body_values(given[n].position_m, given[n].R) if n in given else NAN12
            for n in self._bodies
        ]
        self.frame_number = (self.frame_number + 1) & 0xFFFFFFFF
        if timestamp_us is None:
            timestamp_us = int((time.monotonic() - self._t0) * 1e6)
        self._last = (timestamp_us, self.frame_number, values)
        packets: dict[tuple[str, ...], bytes] = {}
        sent = 0
        for client in list(self._clients):
            stream = client.stream
            if stream is None or not stream.due(timestamp_us):
                continue
            packet = packets.get(stream.components)
            if packet is None:
                packet = data_packet(timestamp_us, self.frame_number, values, stream.components)
                packets[stream.components] = packet
            if client.send(packet):
                sent += 1
            else:
                client.missed_frames += 1
        return sent

    def publish_threadsafe(
        self, bodies: Iterable[BodyPose], *, timestamp_us: int | None = None
    ) -> None:
        """`publish` from any thread (runs on the server's loop soon)."""
        if self._loop is None:
            raise RuntimeError("QtmServer is not started")
        poses = list(bodies)
        self._loop.call_soon_threadsafe(lambda: self.publish(poses, timestamp_us=timestamp_us))

    async def _run_source(self, source: FrameSource, rate_hz: float) -> None:
        period = 1.0 / rate_hz
        next_t = time.monotonic()
        failing = False
        while True:
            next_t += period
            now = time.monotonic()
            if now - next_t > 5 * period:
                next_t = now  # stalled: carry on from now rather than burst the backlog
            await asyncio.sleep(max(0.0, next_t - now))
            try:
                poses = source()
                if poses is not None:
                    self.publish(poses)
                failing = False
            except Exception:
                if not failing:
                    _log.exception("frame source failed (logged once until it recovers)")
                failing = True

    # --- commands --------------------------------------------------------------------------
    def _command(self, client: _Client, text: str) -> None:
        self.commands.append(text)
        words = text.split()
        if not words:
            client.send(text_packet(PacketType.ERROR, "Parse error"))
            return
        verb, args = words[0].lower(), words[1:]
        if verb == "version":
            if not args:
                client.send(text_packet(PacketType.COMMAND, f"Version is {client.version}"))
            elif _VERSION.match(args[0]):
                client.version = args[0]
                client.send(text_packet(PacketType.COMMAND, f"Version set to {args[0]}"))
            else:
                client.send(text_packet(PacketType.ERROR, "Version NOT supported"))
        elif verb == "qtmversion":
            client.send(text_packet(PacketType.COMMAND, QTM_VERSION))
        elif verb == "byteorder":
            client.send(text_packet(PacketType.COMMAND, "Byte order is little endian"))
        elif verb == "getstate":
            state = Event.CAPTURE_STARTED if self.measuring else Event.CAPTURE_STOPPED
            client.send(event_packet(state))
        elif verb == "getparameters":
            wanted = {a.lower() for a in args} or {"all"}
            if not wanted <= {"all", "general", "6d"}:
                bad = ", ".join(sorted(wanted - {"all", "general", "6d"}))
                client.send(text_packet(PacketType.ERROR, f"Parse error: {bad} not emulated"))
                return
            xml = parameters_xml(client.version, self._bodies, self.frequency_hz)
            client.send(text_packet(PacketType.XML, xml))
        elif verb == "streamframes":
            if [a.lower() for a in args] == ["stop"]:
                client.stream = None  # QTM does not answer this one
                return
            try:
                client.stream = _parse_stream(args)
            except ValueError as exc:
                client.send(text_packet(PacketType.ERROR, str(exc)))
                return
            if not self.measuring:
                client.send(no_more_data_packet())  # the answer; frames follow a new capture
        elif verb == "getcurrentframe":
            components = [a.lower() for a in args]
            if not components or any(c not in COMPONENTS for c in components):
                client.send(text_packet(PacketType.ERROR, "Parse error: components 6d, 6dres"))
            elif self._last is None or not self.measuring:
                client.send(no_more_data_packet())
            else:
                timestamp_us, frame, values = self._last
                client.send(data_packet(timestamp_us, frame, values, components))
        else:
            client.send(text_packet(PacketType.ERROR, f"Parse error: unknown command {verb!r}"))
