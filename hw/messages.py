"""Wire messages (docs/architecture.md, "Wire"): msgspec Structs, validating codecs, a drop log.

Every decoder is strict (no type coercion), tolerates unknown extra fields, and raises
`MessageError` naming the offending field. Validators are also run before publishing, so
nothing non-finite or of the wrong shape is ever sent.
"""

import json
import logging
import math
import re
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, Final, Literal, TypeVar, cast

import msgspec
import numpy as np
from numpy.typing import NDArray

Mode = Literal["running", "holding", "safe", "estop"]
MODES: Final[tuple[str, ...]] = ("running", "holding", "safe", "estop")
WXYZ_NORM_TOL: Final = 1e-3
"""Largest accepted | |wxyz| - 1 | of a valid mocap body."""
VALVE_STATE_MIN_HZ: Final = 50.0
"""A valve bridge publishes `valves/state` at least this often [Hz]: the server shows one
that falls silent for 25 such periods (webapp/core/control_loop.py)."""
_INT64_MAX: Final = 2**63 - 1


class MessageError(ValueError):
    """A message is malformed; `topic` is the wire topic, `field` the offending field path."""

    def __init__(self, topic: str, field: str | None, reason: str) -> None:
        self.topic = topic
        self.field = field
        self.reason = reason
        where = f"{topic}: field {field!r}" if field else topic
        super().__init__(f"{where}: {reason}")


class ValveCommand(msgspec.Struct, frozen=True, kw_only=True):
    """`valves/cmd`, server → valve bridge. pressure_pa: setpoint per channel [Pa] in channel
    order (segment 1 chambers 1-3, segment 2 chambers 1-3, piston, PAM)."""

    seq: int  # command counter, >= 0, increasing
    t_ns: int  # send time [ns], sender's clock
    pressure_pa: list[float]
    gripper_closed: bool


class ValveState(msgspec.Struct, frozen=True, kw_only=True):
    """`valves/state`, valve bridge → server: measured pressure per channel [Pa]."""

    seq: int  # seq of the last command applied
    t_ns: int  # measurement time [ns], bridge's clock
    pressure_pa: list[float]
    fault: str | None = None  # e.g. watchdog vented; None when healthy
    # Per channel, the regulator's raw diagnostic register (0..65535) where the valve
    # terminal has one (the Festo bridge); not sent when unset.
    diagnostic: list[int] | msgspec.UnsetType = msgspec.UNSET


class MocapBody(msgspec.Struct, frozen=True, kw_only=True):
    """One tracked rigid body in the world frame (z up, origin at the mount)."""

    name: str
    position_m: list[float]  # p_world_body [m], 3 values
    wxyz: list[float]  # orientation quaternion, unit norm when valid
    valid: bool  # False when occluded; position_m and wxyz are then finite placeholders


class MocapFrame(msgspec.Struct, frozen=True, kw_only=True, omit_defaults=True):
    """`mocap/frame`, mocap bridge → server: one capture. The optional `source_*` fields are
    sent only when set (a real capture system's own stamps, beside the bridge's `t_ns`)."""

    seq: int
    t_ns: int  # capture time [ns], bridge's clock
    bodies: list[MocapBody]
    source_frame: int | None = None  # the capture system's frame number (e.g. QTM's)
    source_t_us: int | None = None  # the capture system's timestamp [µs], its own clock


class TelemetryState(msgspec.Struct, frozen=True, kw_only=True):
    """`telemetry/state` (and `GET /api/state`): the server's current state."""

    t_ns: int  # state time [ns], server's clock
    q: list[float]  # [q_p (m), θx1, θy1, θx2, θy2 (rad)]
    q_dot: list[float]  # [m/s, rad/s], same length as q
    tip_position_m: list[float]  # p_world_tip [m]
    target_position_m: list[float]  # p_world_target [m]
    tip_error_m: float  # |p_world_target - p_world_tip| [m]
    pressure_pa: list[float]  # commanded, per channel [Pa]
    measured_pressure_pa: list[float] = []  # newest valve state [Pa]; empty before the first
    prismatic_enabled: bool = True
    gripper_closed: bool = False
    mode: Mode = "safe"
    faults: list[str] = []
    mocap_age_s: float | None = None  # age of the newest mocap frame [s]; None before the first
    valve_state_age_s: float | None = None  # age of the newest valve state [s]


class TelemetryEvent(msgspec.Struct, frozen=True, kw_only=True):
    """`telemetry/events`: mode changes, faults, task transitions."""

    t_ns: int
    kind: str  # event class, e.g. "mode", "fault", "task"
    detail: str  # one human-readable line
    data: dict[str, Any] = {}  # machine-readable extras, JSON values only


Message = ValveCommand | ValveState | MocapFrame | TelemetryState | TelemetryEvent
M = TypeVar("M", ValveCommand, ValveState, MocapFrame, TelemetryState, TelemetryEvent)


def _check_int(topic: str, field: str, value: object) -> None:
    if type(value) is not int:
        raise MessageError(topic, field, f"expected an integer, got {type(value).__name__}")
    if not 0 <= value <= _INT64_MAX:
        raise MessageError(topic, field, f"must be in [0, 2**63 - 1], got {value}")


def _check_type(topic: str, field: str, value: object, kind: type | tuple[type, ...]) -> None:
    if not isinstance(value, kind):
        raise MessageError(topic, field, f"wrong type {type(value).__name__}")


def _check_float(topic: str, field: str, value: object, *, nonneg: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise MessageError(topic, field, f"expected a number, got {type(value).__name__}")
    try:
        finite = math.isfinite(value)
    except OverflowError:  # an int beyond float range
        finite = False
    if not finite:
        got = value if isinstance(value, float) else "an integer beyond float range"
        raise MessageError(topic, field, f"must be finite, got {got}")
    if nonneg and value < 0:
        raise MessageError(topic, field, f"must be >= 0, got {value}")


def _check_floats(topic: str, field: str, values: object, length: int | None) -> None:
    if not isinstance(values, list):
        raise MessageError(topic, field, f"expected a list, got {type(values).__name__}")
    if length is not None and len(values) != length:
        raise MessageError(topic, field, f"expected {length} values, got {len(values)}")
    if all(type(v) is float and -math.inf < v < math.inf for v in values):
        return  # the common case, checked fast (NaN fails the comparison)
    for i, v in enumerate(values):
        _check_float(topic, f"{field}[{i}]", v)


def _check_channels(n_channels: int) -> None:
    if type(n_channels) is not int or n_channels < 1:
        raise ValueError(f"n_channels must be a positive integer, got {n_channels!r}")


def validate_valve_command(cmd: ValveCommand, n_channels: int) -> None:
    """Raise MessageError unless `cmd` is well-formed with `n_channels` pressures."""
    _check_channels(n_channels)
    t = "valves/cmd"
    _check_int(t, "seq", cmd.seq)
    _check_int(t, "t_ns", cmd.t_ns)
    _check_floats(t, "pressure_pa", cmd.pressure_pa, n_channels)
    _check_type(t, "gripper_closed", cmd.gripper_closed, bool)


def validate_valve_state(state: ValveState, n_channels: int) -> None:
    """Raise MessageError unless `state` is well-formed with `n_channels` pressures."""
    _check_channels(n_channels)
    t = "valves/state"
    _check_int(t, "seq", state.seq)
    _check_int(t, "t_ns", state.t_ns)
    _check_floats(t, "pressure_pa", state.pressure_pa, n_channels)
    _check_type(t, "fault", state.fault, (str, type(None)))
    if state.diagnostic is not msgspec.UNSET:
        _check_type(t, "diagnostic", state.diagnostic, list)
        if len(state.diagnostic) != n_channels:
            raise MessageError(
                t, "diagnostic", f"expected {n_channels} values, got {len(state.diagnostic)}"
            )
        for i, word in enumerate(state.diagnostic):
            _check_int(t, f"diagnostic[{i}]", word)
            if word > 0xFFFF:
                raise MessageError(t, f"diagnostic[{i}]", f"must be in [0, 65535], got {word}")


def validate_mocap_frame(frame: MocapFrame) -> None:
    """Raise MessageError unless `frame` is well-formed (3-vectors, unit quaternions if valid)."""
    t = "mocap/frame"
    for name, value in (("seq", frame.seq), ("t_ns", frame.t_ns)):
        if not (type(value) is int and 0 <= value <= _INT64_MAX):
            _check_int(t, name, value)
    for name, value in (("source_frame", frame.source_frame), ("source_t_us", frame.source_t_us)):
        if value is not None and not (type(value) is int and 0 <= value <= _INT64_MAX):
            _check_int(t, name, value)
    if type(frame.bodies) is not list:
        _check_type(t, "bodies", frame.bodies, list)
    seen: set[str] = set()
    inf = math.inf
    for body in frame.bodies:
        # The common case checked inline (frames arrive at up to 500 Hz; a generator per
        # field costs more than the rest): anything unusual goes through the field-by-field
        # checks, which name what is wrong.
        try:
            if type(body) is not MocapBody or type(body.position_m) is not list:
                raise ValueError
            px, py, pz = body.position_m
            w, x, y, z = body.wxyz
        except (ValueError, TypeError):
            _check_bodies(t, frame.bodies)
            return
        name = body.name
        if not (
            type(name) is str
            and name
            and name not in seen
            and type(body.valid) is bool
            and type(body.wxyz) is list
            and type(px) is float
            and type(py) is float
            and type(pz) is float
            and type(w) is float
            and type(x) is float
            and type(y) is float
            and type(z) is float
            and -inf < px + py + pz + w + x + y + z < inf  # NaN and ±inf fail
            and (
                not body.valid
                or abs(math.sqrt(w * w + x * x + y * y + z * z) - 1.0) <= WXYZ_NORM_TOL
            )
        ):
            _check_bodies(t, frame.bodies)
            return
        seen.add(name)


def _check_bodies(t: str, bodies: list[MocapBody]) -> None:
    """The bodies of a frame, field by field; raises MessageError naming the first bad one."""
    seen: set[str] = set()
    for i, body in enumerate(bodies):
        f = f"bodies[{i}]"
        _check_type(t, f, body, MocapBody)
        _check_type(t, f"{f}.name", body.name, str)
        if not body.name or body.name in seen:
            raise MessageError(t, f"{f}.name", f"must be non-empty and unique, got {body.name!r}")
        seen.add(body.name)
        _check_floats(t, f"{f}.position_m", body.position_m, 3)
        _check_floats(t, f"{f}.wxyz", body.wxyz, 4)
        _check_type(t, f"{f}.valid", body.valid, bool)
        norm = math.sqrt(sum(c * c for c in body.wxyz))
        if body.valid and abs(norm - 1.0) > WXYZ_NORM_TOL:
            raise MessageError(t, f"{f}.wxyz", f"norm {norm:.6g} is not 1 for a valid body")


def validate_telemetry_state(state: TelemetryState, n_channels: int | None = None) -> None:
    """Raise MessageError unless `state` is well-formed (pressures checked if n_channels given)."""
    if n_channels is not None:
        _check_channels(n_channels)
    t = "telemetry/state"
    _check_int(t, "t_ns", state.t_ns)
    _check_floats(t, "q", state.q, None)
    _check_floats(t, "q_dot", state.q_dot, len(state.q))
    _check_floats(t, "tip_position_m", state.tip_position_m, 3)
    _check_floats(t, "target_position_m", state.target_position_m, 3)
    _check_float(t, "tip_error_m", state.tip_error_m, nonneg=True)
    _check_floats(t, "pressure_pa", state.pressure_pa, n_channels)
    if state.measured_pressure_pa:
        _check_floats(t, "measured_pressure_pa", state.measured_pressure_pa, n_channels)
    _check_type(t, "prismatic_enabled", state.prismatic_enabled, bool)
    _check_type(t, "gripper_closed", state.gripper_closed, bool)
    if state.mode not in MODES:
        raise MessageError(t, "mode", f"must be one of {', '.join(MODES)}, got {state.mode!r}")
    _check_type(t, "faults", state.faults, list)
    for i, fault in enumerate(state.faults):
        _check_type(t, f"faults[{i}]", fault, str)
    for name in ("mocap_age_s", "valve_state_age_s"):
        if getattr(state, name) is not None:
            _check_float(t, name, getattr(state, name), nonneg=True)


def validate_telemetry_event(event: TelemetryEvent) -> None:
    """Raise MessageError unless `event` is well-formed."""
    t = "telemetry/events"
    _check_int(t, "t_ns", event.t_ns)
    _check_type(t, "kind", event.kind, str)
    if not event.kind:
        raise MessageError(t, "kind", "must be non-empty")
    _check_type(t, "detail", event.detail, str)
    _check_type(t, "data", event.data, dict)


def encode(msg: Message) -> bytes:
    """JSON bytes of a message (does not validate; call the matching validate_* first)."""
    try:
        return msgspec.json.encode(msg)
    except (TypeError, ValueError, OverflowError) as e:
        raise MessageError(type(msg).__name__, None, f"not JSON-encodable: {e}") from None


_DECODERS: Final[dict[type, msgspec.json.Decoder[Any]]] = {
    cls: msgspec.json.Decoder(cls)
    for cls in (ValveCommand, ValveState, MocapFrame, TelemetryState, TelemetryEvent)
}
_MSGSPEC_ERROR = re.compile(r"^(?P<reason>.*?)(?: - at `\$(?P<path>[^`]*)`)?$", re.DOTALL)
_MISSING = re.compile(r"missing required field `(?P<name>[^`]+)`")


def _decode(topic: str, cls: type[M], payload: bytes) -> M:
    try:
        return cast(M, _DECODERS[cls].decode(payload))
    except msgspec.ValidationError as e:
        m = _MSGSPEC_ERROR.match(str(e))
        assert m is not None  # the pattern matches any string
        path = (m["path"] or "").lstrip(".")
        reason = m["reason"]
        if missing := _MISSING.search(reason):
            path = f"{path}.{missing['name']}" if path else missing["name"]
            reason = "missing required field"
        elif not path:
            reason = f"expected a JSON object ({reason})"
        raise MessageError(topic, path or None, reason) from None
    except msgspec.DecodeError as e:
        if (path := _nonfinite_path(payload)) is not None:
            raise MessageError(topic, path or None, "must be finite (NaN/Infinity)") from None
        raise MessageError(topic, None, f"not valid JSON: {e}") from None


def _nonfinite_path(payload: bytes) -> str | None:
    """Path of the first NaN/Infinity in JSON that is valid apart from those, else None."""
    if len(payload) > 65536:
        return None
    try:
        doc = json.loads(payload)
    except (ValueError, TypeError, RecursionError):
        return None
    stack: list[tuple[str, Any]] = [("", doc)]
    while stack:
        path, value = stack.pop()
        if isinstance(value, float) and not math.isfinite(value):
            return path
        if isinstance(value, dict):
            items = [(f"{path}.{k}" if path else str(k), v) for k, v in value.items()]
        elif isinstance(value, list):
            items = [(f"{path}[{i}]", v) for i, v in enumerate(value)]
        else:
            continue
        stack.extend(reversed(items))
    return None


def decode_valve_command(payload: bytes, n_channels: int) -> ValveCommand:
    """Parse and validate a `valves/cmd` payload; raise MessageError."""
    cmd = _decode("valves/cmd", ValveCommand, payload)
    validate_valve_command(cmd, n_channels)
    return cmd


def decode_valve_state(payload: bytes, n_channels: int) -> ValveState:
    """Parse and validate a `valves/state` payload; raise MessageError."""
    state = _decode("valves/state", ValveState, payload)
    validate_valve_state(state, n_channels)
    return state


def decode_mocap_frame(payload: bytes) -> MocapFrame:
    """Parse and validate a `mocap/frame` payload; raise MessageError."""
    frame = _decode("mocap/frame", MocapFrame, payload)
    validate_mocap_frame(frame)
    return frame


def decode_telemetry_state(payload: bytes, n_channels: int | None = None) -> TelemetryState:
    """Parse and validate a `telemetry/state` payload; raise MessageError."""
    state = _decode("telemetry/state", TelemetryState, payload)
    validate_telemetry_state(state, n_channels)
    return state


def decode_telemetry_event(payload: bytes) -> TelemetryEvent:
    """Parse and validate a `telemetry/events` payload; raise MessageError."""
    event = _decode("telemetry/events", TelemetryEvent, payload)
    validate_telemetry_event(event)
    return event


class MalformedLog:
    """Counts dropped messages per key; logs at most one line per key every `interval_s` [s].

    Thread-safe and never raises, so Zenoh callbacks can call `drop` and carry on.
    """

    def __init__(
        self,
        logger: logging.Logger | None = None,
        interval_s: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not interval_s >= 0:
            raise ValueError(f"interval_s must be >= 0, got {interval_s}")
        self._logger = logger or logging.getLogger("hw.messages")
        self._interval_s = interval_s
        self._clock = clock
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._unlogged: dict[str, int] = {}
        self._last_log: dict[str, float] = {}

    def drop(self, key: str, error: BaseException | str) -> None:
        """Count one dropped message on `key` and maybe log `error`."""
        now = self._clock()
        with self._lock:
            self._counts[key] = self._counts.get(key, 0) + 1
            self._unlogged[key] = self._unlogged.get(key, 0) + 1
            last = self._last_log.get(key)
            if last is not None and now - last < self._interval_s:
                return
            self._last_log[key] = now
            n, total = self._unlogged.pop(key), self._counts[key]
        self._logger.warning(
            "dropped %d malformed message(s) on %s (%d in total); last: %s", n, key, total, error
        )

    def count(self, key: str) -> int:
        """Messages dropped on `key` so far."""
        with self._lock:
            return self._counts.get(key, 0)

    @property
    def total(self) -> int:
        """Messages dropped on all keys so far."""
        with self._lock:
            return sum(self._counts.values())

    def counts(self) -> dict[str, int]:
        """A copy of the per-key drop counts."""
        with self._lock:
            return dict(self._counts)


def as_floats(values: Sequence[float] | NDArray[Any]) -> list[float]:
    """Plain Python floats of a sequence (e.g. a numpy array) for a message field."""
    if isinstance(values, np.ndarray) and values.ndim == 1 and values.dtype.kind == "f":
        return values.tolist()  # type: ignore[no-any-return]  # a float array's are floats
    return [float(v) for v in values]
