"""The server's Zenoh link (`Link`) and the bridges' side of the same wire (`BridgeLink`).

Zenoh callbacks run on Zenoh threads. Here they only decode (or count and drop) and hand the
message on: `Link` puts it in an inbox that its asyncio loop's thread drains, so all its state
changes on that thread. They never block and never call Zenoh.
"""

import asyncio
import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, NamedTuple, Self, TypeVar

import zenoh

from hw.frames import in_mount_frame
from hw.keys import ALL_SERVERS_ALIVE, Keys, robot_of_key
from hw.messages import (
    MalformedLog,
    MessageError,
    MocapFrame,
    TelemetryEvent,
    TelemetryState,
    ValveCommand,
    ValveState,
    decode_mocap_frame,
    decode_valve_command,
    decode_valve_state,
    encode,
    validate_mocap_frame,
    validate_telemetry_event,
    validate_telemetry_state,
    validate_valve_command,
    validate_valve_state,
)
from hw.session import ZenohSettings, open_session

_log = logging.getLogger(__name__)


def age_s(now_ns: int, arrival_ns: int) -> float:
    """Age at `now_ns` of a message that arrived at `arrival_ns` [s], never negative: a
    message stamped on a Zenoh thread after the reader took `now_ns` is fresh (age 0), not
    from the future (which the telemetry's validation would refuse)."""
    return max(0, now_ns - arrival_ns) * 1e-9


T = TypeVar("T")
Arrival = Callable[[T, int], None]
"""Callback of a message and its arrival time [ns] (clock_ns at the Zenoh callback)."""


INFO_TIMEOUT_S = 10.0
"""How long `Link` waits for another server's `info` before asking again [s]."""

POLL_GRACE_NS = 20_000_000
"""A message wakes the loop's thread unless `Link.poll()` ran this recently, or within the
interval its last call promised (whichever is longer) [ns]."""


class LinkError(RuntimeError):
    """The link is used before `start()` or after `close()`."""


class LinkStats(NamedTuple):
    """Message counters of a link."""

    received: int
    """Messages decoded and delivered."""
    malformed: int
    """Messages that failed to decode or validate."""
    dropped: int
    """Well-formed messages that could not be handed on (loop closed, link closing)."""


class _Endpoint:
    """One Zenoh session and the entities declared on it; `close()` undeclares, then closes."""

    def __init__(
        self,
        settings: ZenohSettings,
        keys: Keys,
        n_channels: int,
        malformed: MalformedLog | None,
        clock_ns: Callable[[], int],
    ) -> None:
        if type(n_channels) is not int or n_channels < 1:
            raise ValueError(f"n_channels must be a positive integer, got {n_channels!r}")
        self.settings = settings
        self.keys = keys
        self.n_channels = n_channels
        self.malformed = malformed or MalformedLog(logging.getLogger(type(self).__module__))
        self._clock_ns = clock_ns
        self._session: zenoh.Session | None = None
        self._entities: list[Any] = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._closing = False
        self._received = 0
        self._dropped = 0
        self._count_lock = threading.Lock()

    def _declare(self) -> None:
        raise NotImplementedError

    def start(self) -> None:
        """Open the session and declare everything; blocks up to ~0.5 s when connecting."""
        if self._session is not None or self._closing:
            raise LinkError(f"{type(self).__name__} can be started once")
        self._session = open_session(self.settings)
        try:
            self._declare()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Undeclare every entity, then close the session (idempotent; frees listen ports)."""
        self._closing = True
        session, self._session = self._session, None
        if session is None:
            return
        for entity in reversed(self._entities):
            try:
                entity.undeclare()
            except zenoh.ZError as e:
                _log.debug("undeclare failed: %s", e)
        self._entities.clear()
        self._publishers.clear()
        session.close()

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        """True between `start()` and `close()`."""
        return self._session is not None

    @property
    def stats(self) -> LinkStats:
        """Counters of received, malformed and dropped messages."""
        with self._count_lock:
            return LinkStats(self._received, self.malformed.total, self._dropped)

    def _require_session(self) -> zenoh.Session:
        if self._session is None:
            raise LinkError(f"{type(self).__name__} is not started (or already closed)")
        return self._session

    def _publisher(self, key: str, priority: zenoh.Priority, express: bool) -> None:
        self._publishers[key] = pub = self._require_session().declare_publisher(
            key, priority=priority, express=express, congestion_control=zenoh.CongestionControl.DROP
        )
        self._entities.append(pub)

    def _put(self, key: str, payload: bytes) -> None:
        if self._session is None or key not in self._publishers:
            raise LinkError(f"{type(self).__name__} does not publish {key} (started? closed?)")
        self._publishers[key].put(payload)

    def _token(self, key: str) -> None:
        self._entities.append(self._require_session().liveliness().declare_token(key))

    def _subscribe(self, key: str, decode: Callable[[bytes], T], deliver: Arrival[T]) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            arrival_ns = self._clock_ns()
            if self._closing or sample.kind != zenoh.SampleKind.PUT:
                return
            try:
                msg = decode(sample.payload.to_bytes())
            except MessageError as e:
                self.malformed.drop(key, e)
                return
            except Exception as e:  # a decoder bug must not kill the subscriber
                self.malformed.drop(key, f"unexpected {type(e).__name__}: {e}")
                return
            try:
                deliver(msg, arrival_ns)
            except Exception as e:  # e.g. RuntimeError from a closed event loop
                self._count(dropped=True)
                _log.debug("dropped a message on %s: %s", key, e)

        self._entities.append(self._require_session().declare_subscriber(key, on_sample))

    def _watch(self, key: str, on_change: Callable[[str, bool], None]) -> None:
        """Liveliness of the tokens matching `key`: on_change(token key, alive), on a Zenoh
        thread."""

        def on_sample(sample: zenoh.Sample) -> None:
            if not self._closing:
                try:
                    on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
                except Exception as e:
                    _log.debug("dropped a liveliness change on %s: %s", key, e)

        liveliness = self._require_session().liveliness()
        self._entities.append(liveliness.declare_subscriber(key, on_sample, history=True))

    def _count(self, dropped: bool = False) -> None:
        with self._count_lock:
            if dropped:
                self._dropped += 1
            else:
                self._received += 1


class _Server:
    """Another server, as `Link.robots` keeps it: its answer and when it was asked."""

    def __init__(self, key: str) -> None:
        self.key = key
        """Its `sopra/<robot>/info`."""
        self.info: dict[str, Any] | None = None
        self.asked_at = 0.0
        """When its `info` was last asked for (time.monotonic) [s]."""


class Link(_Endpoint):
    """The server's side: publishes valve commands and telemetry, receives mocap and valve state.

    Create and use it on the loop thread. Optional callbacks run on the loop thread with the
    message and its arrival time [ns] (`clock_ns`, monotonic by default):
    on_mocap(frame, arrival_ns) with the frame as it came, on_valve_state(state, arrival_ns),
    on_alive(name, alive) with name "valves" or "mocap". `latest_mocap` holds the newest frame
    in the mount frame (`hw.frames.in_mount_frame`). `info` (JSON) answers queries on
    `sopra/<robot>/info`: how to reach this server, for the other servers' `robots()`.

    Mocap frames and valve states wait in an inbox for the loop's thread. An owner that
    calls `poll()` every tick (the control loop) takes them there, and no message wakes the
    thread. Otherwise each message wakes the loop (`call_soon_threadsafe`) and is delivered
    at once. Waking the thread at 300 messages/s cost the served process more than the
    messages did, and the control loop reads them only at its tick. Liveliness changes
    are always handed to the loop at once, so one may be handled before frames that arrived
    ahead of it (a loop asleep in `time.sleep` takes them when it next yields).
    """

    def __init__(
        self,
        settings: ZenohSettings,
        keys: Keys,
        n_channels: int,
        loop: asyncio.AbstractEventLoop,
        *,
        on_mocap: Arrival[MocapFrame] | None = None,
        on_valve_state: Arrival[ValveState] | None = None,
        on_alive: Callable[[str, bool], None] | None = None,
        info: dict[str, Any] | None = None,
        malformed: MalformedLog | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        super().__init__(settings, keys, n_channels, malformed, clock_ns)
        self._loop = loop
        self._info = json.dumps(info if info is not None else {}).encode()
        self._on_mocap = on_mocap
        self._on_valve_state = on_valve_state
        self._on_alive = on_alive
        self._latest_mocap: tuple[MocapFrame, int] | None = None
        self._latest_valve_state: tuple[ValveState, int] | None = None
        self._alive_since_ns: dict[str, int | None] = {"valves": None, "mocap": None}
        """When each bridge's token appeared (clock_ns), None while it is not up [ns]."""
        self._inbox: deque[tuple[Arrival[Any], Any, int]] = deque()
        self._wake_after_ns = -(2**62)
        """Messages arriving later than this (clock_ns) wake the loop: nobody polls [ns]."""
        self._servers: dict[str, _Server] = {}
        """The robots whose server's liveliness token is up → what they told of themselves;
        under `_servers_lock`, as `robots()` may be called from any thread."""
        self._servers_lock = threading.Lock()

    def close(self) -> None:
        super().close()
        self._inbox.clear()  # never to be delivered

    def _declare(self) -> None:
        k, n, realtime = self.keys, self.n_channels, zenoh.Priority.REAL_TIME
        self._subscribe(k.mocap_frame, decode_mocap_frame, self._handoff(self._got_mocap))
        self._subscribe(
            k.valves_state, lambda b: decode_valve_state(b, n), self._handoff(self._got_state)
        )
        self._watch(k.alive_valves, lambda _k, alive: self._call(self._set_alive, "valves", alive))
        self._watch(k.alive_mocap, lambda _k, alive: self._call(self._set_alive, "mocap", alive))
        self._publisher(k.valves_cmd, realtime, express=True)
        self._publisher(k.telemetry_state, zenoh.Priority.DATA, express=False)
        self._publisher(k.telemetry_events, zenoh.Priority.DATA_HIGH, express=False)
        # Answering before the token is up: whoever sees the token can ask at once.
        self._entities.append(
            self._require_session().declare_queryable(
                k.info, lambda query: query.reply(k.info, self._info)
            )
        )
        self._token(k.alive_server)
        self._watch(ALL_SERVERS_ALIVE, lambda key, up: self._call(self._server_changed, key, up))

    def robots(self) -> dict[str, dict[str, Any]]:
        """Every robot whose server is alive on the network → the `info` it was given ({} until it
        answered). Kept from liveliness as servers come and go, so it never blocks; a server
        that has not answered within `INFO_TIMEOUT_S` is asked again. Any thread may call it."""
        now = time.monotonic()
        with self._servers_lock:
            servers = sorted(self._servers.items())
        for robot, server in servers:
            if server.info is None and now - server.asked_at > INFO_TIMEOUT_S:
                self._ask_info(robot, server)
        return {robot: dict(server.info or {}) for robot, server in servers}

    def _server_changed(self, token_key: str, alive: bool) -> None:
        robot = robot_of_key(token_key)
        if self._closing or robot is None:
            return
        try:
            key = Keys(robot).info
        except ValueError:  # not a robot id this server could use: not listed
            return
        with self._servers_lock:
            if not alive:
                self._servers.pop(robot, None)
                return
            if robot in self._servers:
                return
            self._servers[robot] = server = _Server(key)
        self._ask_info(robot, server)

    def _ask_info(self, robot: str, server: "_Server") -> None:
        """Ask `robot`'s server for its `info` without waiting; the answer, on a Zenoh
        thread, is kept if that server is still the one up (not one since restarted)."""
        server.asked_at = time.monotonic()

        def on_reply(reply: zenoh.Reply) -> None:  # on a Zenoh thread
            if reply.ok is None or self._closing:
                return
            try:
                info = json.loads(reply.ok.payload.to_bytes())
            except ValueError:
                return
            with self._servers_lock:
                if self._servers.get(robot) is server and isinstance(info, dict):
                    server.info = info

        session = self._session
        if session is None:  # closed meanwhile
            return
        try:
            session.get(server.key, on_reply, timeout=INFO_TIMEOUT_S)
        except zenoh.ZError as e:  # the session is closing: asked again at the next call
            _log.debug("could not ask %s for its info: %s", robot, e)

    def _call(self, fn: Callable[..., None], *args: Any) -> None:
        self._loop.call_soon_threadsafe(fn, *args)

    def _handoff(self, fn: Arrival[T]) -> Arrival[T]:
        def arrive(msg: T, arrival_ns: int) -> None:  # on a Zenoh thread
            self._inbox.append((fn, msg, arrival_ns))
            if arrival_ns > self._wake_after_ns:  # nobody polls: wake the loop
                try:
                    self._call(self._drain)
                except RuntimeError:  # the loop is closed: nobody will ever drain
                    self._inbox.clear()
                    raise

        return arrive

    def poll(self, next_within_ns: int = 0) -> None:
        """On the loop's thread: deliver the messages that arrived since the last call.
        `next_within_ns`: the caller polls again within this long (e.g. two of its periods);
        until then, and at least `POLL_GRACE_NS`, messages wait for it and wake nothing."""
        self._wake_after_ns = self._clock_ns() + max(POLL_GRACE_NS, next_within_ns)
        self._drain()

    def _drain(self) -> None:
        inbox = self._inbox
        while inbox:
            fn, msg, arrival_ns = inbox.popleft()
            try:
                fn(msg, arrival_ns)
            except Exception as e:  # as asyncio reports a failed callback; the rest go on
                self._loop.call_exception_handler(
                    {"message": f"delivering a message failed: {e!r}", "exception": e}
                )

    def _got_mocap(self, frame: MocapFrame, arrival_ns: int) -> None:
        if self._closing:
            self._count(dropped=True)
            return
        # Kept in the mount frame, the one the server works in; recorded as it came.
        self._latest_mocap = (in_mount_frame(frame), arrival_ns)
        self._count()
        if self._on_mocap is not None:
            self._on_mocap(frame, arrival_ns)

    def _got_state(self, state: ValveState, arrival_ns: int) -> None:
        if self._closing:
            self._count(dropped=True)
            return
        self._latest_valve_state = (state, arrival_ns)
        self._count()
        if self._on_valve_state is not None:
            self._on_valve_state(state, arrival_ns)

    def _set_alive(self, name: str, alive: bool) -> None:
        if self._closing or (self._alive_since_ns[name] is not None) == alive:
            return
        self._alive_since_ns[name] = self._clock_ns() if alive else None
        if self._on_alive is not None:
            self._on_alive(name, alive)

    def publish_valve_command(self, cmd: ValveCommand) -> None:
        """Validate and send a valve command; raise MessageError (nothing sent) or LinkError."""
        validate_valve_command(cmd, self.n_channels)
        self._put(self.keys.valves_cmd, encode(cmd))

    def publish_telemetry(self, state: TelemetryState) -> None:
        """Validate and send the telemetry state; raise MessageError or LinkError."""
        validate_telemetry_state(state, self.n_channels)
        self._put(self.keys.telemetry_state, encode(state))

    def publish_event(self, event: TelemetryEvent) -> None:
        """Validate and send an event; raise MessageError or LinkError."""
        validate_telemetry_event(event)
        self._put(self.keys.telemetry_events, encode(event))

    @property
    def latest_mocap(self) -> tuple[MocapFrame, int] | None:
        """Newest mocap frame and its arrival time [ns], None before the first."""
        return self._latest_mocap

    @property
    def latest_valve_state(self) -> tuple[ValveState, int] | None:
        """Newest valve state and its arrival time [ns], None before the first."""
        return self._latest_valve_state

    def mocap_age_s(self, now_ns: int | None = None) -> float | None:
        """Time since the newest mocap frame arrived [s] (clock_ns), None before the first."""
        if self._latest_mocap is None:
            return None
        now_ns = self._clock_ns() if now_ns is None else now_ns
        return age_s(now_ns, self._latest_mocap[1])

    @property
    def valves_alive(self) -> bool:
        """True while a valve bridge's liveliness token is present."""
        return self._alive_since_ns["valves"] is not None

    @property
    def valves_alive_since_ns(self) -> int | None:
        """When the valve bridge's token appeared, as this loop saw it (clock_ns) [ns]; None
        while none is up."""
        return self._alive_since_ns["valves"]

    @property
    def mocap_alive(self) -> bool:
        """True while a mocap bridge's liveliness token is present."""
        return self._alive_since_ns["mocap"] is not None


class BridgeLink(_Endpoint):
    """A bridge's side: receives valve commands, publishes valve state and mocap frames.

    valves / mocap: which roles this bridge plays (the simulated plant plays both); each role
    declares its liveliness token. on_command(cmd, arrival_ns) runs on a Zenoh thread unless
    `loop` is given (then on that loop's thread); it must return quickly and not call Zenoh.
    """

    def __init__(
        self,
        settings: ZenohSettings,
        keys: Keys,
        n_channels: int,
        on_command: Arrival[ValveCommand] | None = None,
        *,
        loop: asyncio.AbstractEventLoop | None = None,
        valves: bool = True,
        mocap: bool = True,
        malformed: MalformedLog | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        super().__init__(settings, keys, n_channels, malformed, clock_ns)
        self._on_command = on_command
        self._loop = loop
        self._valves = valves
        self._mocap = mocap
        self._latest_command: tuple[ValveCommand, int] | None = None

    def _declare(self) -> None:
        k, n, high = self.keys, self.n_channels, zenoh.Priority.INTERACTIVE_HIGH
        if self._valves:
            self._subscribe(k.valves_cmd, lambda b: decode_valve_command(b, n), self._got_command)
            self._publisher(k.valves_state, high, express=True)
            self._token(k.alive_valves)
        if self._mocap:
            self._publisher(k.mocap_frame, high, express=True)
            self._token(k.alive_mocap)

    def _got_command(self, cmd: ValveCommand, arrival_ns: int) -> None:
        self._latest_command = (cmd, arrival_ns)
        self._count()
        if self._on_command is None:
            return
        if self._loop is None:
            self._on_command(cmd, arrival_ns)
        else:
            self._loop.call_soon_threadsafe(self._on_command, cmd, arrival_ns)

    def subscribe(self, key: str, decode: Callable[[bytes], T], deliver: Arrival[T]) -> None:
        """After `start()`: also receive `key` (e.g. the simulated bridge's fault injection);
        `deliver(msg, arrival_ns)` runs on a Zenoh thread, malformed payloads are counted."""
        self._subscribe(key, decode, deliver)

    @property
    def latest_command(self) -> tuple[ValveCommand, int] | None:
        """Newest valid valve command and its arrival time [ns] (for the valve watchdog)."""
        return self._latest_command

    def publish_valve_state(self, state: ValveState) -> None:
        """Validate and send measured valve state; raise MessageError or LinkError."""
        validate_valve_state(state, self.n_channels)
        self._put(self.keys.valves_state, encode(state))

    def publish_mocap_frame(self, frame: MocapFrame, *, checked: bool = False) -> None:
        """Validate and send a mocap frame; raise MessageError or LinkError.

        checked: the frame was built only of checked values, so validating it again is skipped
        (`hw.qualisys.bridge.frame_from_packet`, whose property test shows every frame it
        builds passes `validate_mocap_frame`). Receivers validate every frame either way.
        """
        if not checked:
            validate_mocap_frame(frame)
        self._put(self.keys.mocap_frame, encode(frame))
