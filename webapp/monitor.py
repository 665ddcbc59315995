"""`sopra monitor`: live telemetry in the terminal, from this or another machine.

Subscribes to the server's telemetry and events and to the bridges' mocap frames and valve
state (reachable directly when the bridges listen, which `sopra bridge sim` does by
default, or through a router: `sopra router`). Without a robot id it finds every robot by
its liveliness tokens and shows each. Callbacks run on Zenoh threads and only update a
lock-protected snapshot; the display thread reads it.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import zenoh

from hw.keys import ALL_ALIVE, Keys, robot_of_key
from hw.messages import (
    MalformedLog,
    MessageError,
    MocapFrame,
    TelemetryEvent,
    TelemetryState,
    ValveState,
    decode_mocap_frame,
    decode_telemetry_event,
    decode_telemetry_state,
    decode_valve_state,
)
from hw.session import ZenohSettings, open_session

RATE_WINDOW_S = 2.0


@dataclass
class Stream:
    """Arrival times of one stream, for its rate and age."""

    arrivals: deque[float] = field(default_factory=lambda: deque(maxlen=2000))

    def hit(self, now: float) -> None:
        self.arrivals.append(now)

    def rate_hz(self, now: float) -> float:
        recent = [t for t in self.arrivals if now - t <= RATE_WINDOW_S]
        if len(recent) < 2:
            return 0.0
        return (len(recent) - 1) / max(recent[-1] - recent[0], 1e-9)

    def age_s(self, now: float) -> float | None:
        return now - self.arrivals[-1] if self.arrivals else None


class Monitor:
    """Newest messages and rates of the four streams of one robot; `start()` opens its own
    session, `start(session)` subscribes on a shared one (left open by `close()`)."""

    def __init__(self, settings: ZenohSettings, keys: Keys, n_channels: int) -> None:
        self.settings = settings
        self.keys = keys
        self.n_channels = n_channels
        self.malformed = MalformedLog()
        self.lock = threading.Lock()
        self.telemetry: TelemetryState | None = None
        self.events: deque[TelemetryEvent] = deque(maxlen=8)
        self.frame: MocapFrame | None = None
        self.valves: ValveState | None = None
        self.streams = {name: Stream() for name in ("telemetry", "events", "mocap", "valves")}
        self._session: zenoh.Session | None = None
        self._own_session = False
        self._subs: list[Any] = []

    def start(self, session: zenoh.Session | None = None) -> None:
        self._own_session = session is None
        self._session = open_session(self.settings) if session is None else session
        k, n = self.keys, self.n_channels
        self._subscribe(k.telemetry_state, "telemetry", lambda b: decode_telemetry_state(b, n))
        self._subscribe(k.telemetry_events, "events", decode_telemetry_event)
        self._subscribe(k.mocap_frame, "mocap", decode_mocap_frame)
        self._subscribe(k.valves_state, "valves", lambda b: decode_valve_state(b, n))

    def _subscribe(self, key: str, stream: str, decode: Any) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes())
            except MessageError as exc:
                self.malformed.drop(key, exc)
                return
            now = time.monotonic()
            with self.lock:
                self.streams[stream].hit(now)
                if stream == "events":
                    self.events.append(msg)
                else:
                    setattr(self, {"mocap": "frame"}.get(stream, stream), msg)

        assert self._session is not None
        self._subs.append(self._session.declare_subscriber(key, on_sample))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()
        if self._session is not None and self._own_session:
            self._session.close()
        self._session = None

    def snapshot(self) -> dict[str, Any]:
        """JSON-ready view: rates, ages and the newest content of every stream."""
        now = time.monotonic()
        with self.lock:
            out: dict[str, Any] = {
                name: {"rate_hz": s.rate_hz(now), "age_s": s.age_s(now)}
                for name, s in self.streams.items()
            }
            if self.telemetry is not None:
                t = self.telemetry
                out["telemetry"].update(
                    mode=t.mode,
                    faults=list(t.faults),
                    q=list(t.q),
                    tip_position_m=list(t.tip_position_m),
                    target_position_m=list(t.target_position_m),
                    tip_error_m=t.tip_error_m,
                    prismatic_enabled=t.prismatic_enabled,
                )
            out["events"]["last"] = [f"{e.kind}: {e.detail}" for e in self.events]
            if self.frame is not None:
                out["mocap"].update(
                    seq=self.frame.seq,
                    bodies={b.name: list(b.position_m) for b in self.frame.bodies if b.valid},
                )
            if self.valves is not None:
                out["valves"].update(
                    seq=self.valves.seq,
                    pressure_pa=list(self.valves.pressure_pa),
                    fault=self.valves.fault,
                )
            out["malformed"] = self.malformed.total
        return out


class RobotsMonitor:
    """Every robot with a live server or bridge on the network (liveliness tokens under
    `sopra/*/alive/`), each watched by a `Monitor` on one shared session; `robot` set:
    only that one, live or not."""

    def __init__(self, settings: ZenohSettings, n_channels: int, robot: str | None = None):
        self.settings = settings
        self.n_channels = n_channels
        self.robot = robot
        self.lock = threading.Lock()
        self.monitors: dict[str, Monitor] = {}
        self.live: dict[str, set[str]] = {}
        """Robot → the liveliness tokens present (server, valves, mocap)."""
        self._session: zenoh.Session | None = None
        self._watch: Any = None

    def start(self) -> None:
        self._session = open_session(self.settings)
        if self.robot is not None:
            self._add(self.robot)
        pattern = Keys(self.robot).alive_all if self.robot is not None else ALL_ALIVE
        self._watch = self._session.liveliness().declare_subscriber(
            pattern, self._on_token, history=True
        )

    def _on_token(self, sample: zenoh.Sample) -> None:
        """On a Zenoh thread: note the token; the robot's subscriptions are declared by the
        next `snapshot()` (Zenoh callbacks must not call Zenoh)."""
        key = str(sample.key_expr)
        robot = robot_of_key(key)
        if robot is None:
            return
        with self.lock:
            tokens = self.live.setdefault(robot, set())
            if sample.kind == zenoh.SampleKind.PUT:
                tokens.add(key.rsplit("/", 1)[1])
            else:
                tokens.discard(key.rsplit("/", 1)[1])

    def _add(self, robot: str) -> None:
        """Watch `robot` (on the caller's thread, never a Zenoh callback's)."""
        with self.lock:
            if robot in self.monitors or self._session is None:
                return
            try:
                monitor = Monitor(self.settings, Keys(robot), self.n_channels)
            except ValueError:  # not a robot id this project would use
                return
            self.monitors[robot] = monitor
            monitor.start(self._session)

    def poll(self) -> None:
        """Start watching the robots whose tokens appeared since the last call (call it
        often from one thread: `snapshot()` does too)."""
        with self.lock:
            new = [robot for robot in self.live if robot not in self.monitors]
        for robot in new:
            self._add(robot)

    def snapshot(self) -> dict[str, Any]:
        """`{"robots": {id: {"alive": [...], **Monitor.snapshot()}}}`, ids sorted."""
        self.poll()
        with self.lock:
            monitors = dict(self.monitors)
            live = {robot: sorted(tokens) for robot, tokens in self.live.items()}
        return {
            "t_ns": time.time_ns(),
            "robots": {
                robot: {"alive": live.get(robot, []), **monitors[robot].snapshot()}
                for robot in sorted(monitors)
            },
        }

    def close(self) -> None:
        if self._watch is not None:
            self._watch.undeclare()
            self._watch = None
        with self.lock:
            monitors, self.monitors = list(self.monitors.values()), {}
            session, self._session = self._session, None  # `_add` declares nothing now
        for monitor in monitors:
            monitor.close()
        if session is not None:
            session.close()


def render_robots(snapshot: dict[str, Any], channel_names: list[str]) -> Any:
    """A rich renderable of a `RobotsMonitor` snapshot: one block per robot."""
    from rich.console import Group
    from rich.text import Text

    robots = snapshot["robots"]
    if not robots:
        return Text("no robot on the network yet (no sopra/*/alive/* token)")
    blocks: list[Any] = [Text(f"robots: {', '.join(robots)}")]
    for robot, snap in robots.items():
        blocks.append(Text(f"{robot}: alive {', '.join(snap['alive']) or 'nothing'}"))
        blocks.append(render(snap, robot, channel_names))
    return Group(*blocks)


def render(snapshot: dict[str, Any], robot: str, channel_names: list[str]) -> Any:
    """A rich renderable of a snapshot."""
    from rich.console import Group
    from rich.table import Table

    def fmt_age(age: float | None) -> str:
        return "—" if age is None else f"{age * 1e3:.0f} ms"

    def vec(values: list[float], scale: float = 1.0, digits: int = 3) -> str:
        return "[" + ", ".join(f"{v * scale:.{digits}f}" for v in values) + "]"

    streams = Table(title=f"sopra/{robot}", expand=True)
    for col in ("stream", "rate", "age", "content"):
        streams.add_column(col)
    tel = snapshot["telemetry"]
    content = "no server telemetry yet"
    if "mode" in tel:
        faults = ", ".join(tel["faults"]) or "none"
        content = (
            f"mode {tel['mode']}  prismatic {'on' if tel['prismatic_enabled'] else 'off'}  "
            f"tip {vec(tel['tip_position_m'])} m  target {vec(tel['target_position_m'])} m  "
            f"error {tel['tip_error_m'] * 100:.1f} cm  faults {faults}"
        )
    streams.add_row("telemetry", f"{tel['rate_hz']:.0f} Hz", fmt_age(tel["age_s"]), content)
    mocap = snapshot["mocap"]
    content = "no frames"
    if "bodies" in mocap:
        parts = [f"{name} {vec(p)}" for name, p in mocap["bodies"].items() if name != "mount"]
        content = f"seq {mocap['seq']}  " + "  ".join(parts[:4])
    streams.add_row("mocap", f"{mocap['rate_hz']:.0f} Hz", fmt_age(mocap["age_s"]), content)
    valves = snapshot["valves"]
    content = "no valve state"
    if "pressure_pa" in valves:
        bars = "  ".join(
            f"{name} {p / 1e5:.2f}"
            for name, p in zip(channel_names, valves["pressure_pa"], strict=False)
        )
        content = f"seq {valves['seq']}  fault {valves['fault'] or 'none'}  bar: {bars}"
    streams.add_row("valves", f"{valves['rate_hz']:.0f} Hz", fmt_age(valves["age_s"]), content)
    events = Table(title="events", expand=True, show_header=False)
    events.add_column("event")
    for line in snapshot["events"]["last"] or ["none yet"]:
        events.add_row(line)
    return Group(streams, events)
