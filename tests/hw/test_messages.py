"""Wire messages: round trips, strict validation naming the field, the drop log."""

import contextlib
import json
import logging
import math
from collections.abc import Callable
from typing import Any

import msgspec
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hw.messages import (
    MalformedLog,
    MessageError,
    MocapBody,
    MocapFrame,
    TelemetryEvent,
    TelemetryState,
    ValveCommand,
    ValveState,
    as_floats,
    decode_mocap_frame,
    decode_telemetry_event,
    decode_telemetry_state,
    decode_valve_command,
    decode_valve_state,
    encode,
    validate_mocap_frame,
    validate_telemetry_state,
    validate_valve_command,
)

N = 8


def valve_cmd_doc(**override: Any) -> dict[str, Any]:
    doc = {"seq": 3, "t_ns": 1_000, "pressure_pa": [1e4] * N, "gripper_closed": False}
    return {**doc, **override}


def valve_state_doc(**override: Any) -> dict[str, Any]:
    doc = {"seq": 3, "t_ns": 1_000, "pressure_pa": [2e4] * N, "fault": None}
    return {**doc, **override}


def body_doc(**override: Any) -> dict[str, Any]:
    doc = {"name": "tip", "position_m": [0.0, 0.0, -0.4], "wxyz": [1.0, 0, 0, 0], "valid": True}
    return {**doc, **override}


def mocap_doc(**override: Any) -> dict[str, Any]:
    return {"seq": 0, "t_ns": 5, "bodies": [body_doc()], **override}


def state_doc(**override: Any) -> dict[str, Any]:
    doc = {
        "t_ns": 7,
        "q": [0.01, 0.1, 0.0, -0.1, 0.2],
        "q_dot": [0.0] * 5,
        "tip_position_m": [0.0, 0.0, -0.5],
        "target_position_m": [0.0, 0.01, -0.5],
        "tip_error_m": 0.01,
        "pressure_pa": [0.0] * N,
    }
    return {**doc, **override}


def event_doc(**override: Any) -> dict[str, Any]:
    return {"t_ns": 9, "kind": "mode", "detail": "running → safe", **override}


def raw(doc: object) -> bytes:
    return json.dumps(doc).encode()


DECODERS: dict[str, Callable[[bytes], object]] = {
    "cmd": lambda b: decode_valve_command(b, N),
    "state": lambda b: decode_valve_state(b, N),
    "mocap": decode_mocap_frame,
    "telemetry": lambda b: decode_telemetry_state(b, N),
    "event": decode_telemetry_event,
}


def test_round_trip_every_message() -> None:
    """Encoding then decoding gives back an equal message for all five types."""
    msgs: list[tuple[str, object]] = [
        ("cmd", ValveCommand(seq=1, t_ns=2, pressure_pa=[0.5] * N, gripper_closed=True)),
        ("state", ValveState(seq=1, t_ns=2, pressure_pa=[0.5] * N, fault="vented")),
        ("mocap", decode_mocap_frame(raw(mocap_doc()))),
        ("telemetry", TelemetryState(**state_doc(mode="estop", faults=["valve timeout"]))),
        ("event", TelemetryEvent(t_ns=1, kind="task", detail="done", data={"id": "t1", "n": 2})),
    ]
    for kind, msg in msgs:
        assert DECODERS[kind](encode(msg)) == msg  # type: ignore[arg-type]


def test_wire_field_names_are_exact() -> None:
    """The JSON objects carry exactly the field names of docs/architecture.md, "Wire"."""
    cmd = ValveCommand(seq=1, t_ns=2, pressure_pa=[0.0] * N, gripper_closed=False)
    assert list(json.loads(encode(cmd))) == ["seq", "t_ns", "pressure_pa", "gripper_closed"]
    state = json.loads(encode(ValveState(seq=1, t_ns=2, pressure_pa=[0.0] * N)))
    assert state["fault"] is None and set(state) == {"seq", "t_ns", "pressure_pa", "fault"}
    body = json.loads(encode(decode_mocap_frame(raw(mocap_doc()))))["bodies"][0]
    assert list(body) == ["name", "position_m", "wxyz", "valid"]
    telemetry = json.loads(encode(TelemetryState(**state_doc())))
    required = {"t_ns", "q", "q_dot", "tip_position_m", "target_position_m", "tip_error_m"}
    required |= {"pressure_pa", "prismatic_enabled", "gripper_closed", "mode", "faults"}
    assert required | {"mocap_age_s"} <= set(telemetry)
    assert telemetry["mode"] == "safe" and telemetry["mocap_age_s"] is None


def test_extra_fields_are_tolerated() -> None:
    """Unknown fields, at top level and in bodies, are ignored."""
    cmd = decode_valve_command(raw(valve_cmd_doc(future="x", extra={"a": 1})), N)
    assert cmd.seq == 3
    frame = decode_mocap_frame(raw(mocap_doc(bodies=[body_doc(residual_m=1e-4)], rate_hz=100)))
    assert frame.bodies[0].name == "tip"
    assert decode_telemetry_event(raw(event_doc())).data == {}


def test_integers_are_accepted_as_floats() -> None:
    """A JSON integer is a valid float value (e.g. a pressure of 0)."""
    cmd = decode_valve_command(raw(valve_cmd_doc(pressure_pa=[0] * N)), N)
    assert cmd.pressure_pa == [0.0] * N and all(type(p) is float for p in cmd.pressure_pa)


def test_invalid_body_may_have_unnormalized_quaternion() -> None:
    """An occluded body carries placeholder numbers; only valid bodies need unit quaternions."""
    frame = decode_mocap_frame(raw(mocap_doc(bodies=[body_doc(wxyz=[0, 0, 0, 0], valid=False)])))
    assert not frame.bodies[0].valid


P = "pressure_pa"
MALFORMED: list[tuple[str, bytes, str | None]] = [
    # not JSON / not an object
    ("cmd", b"", None),
    ("cmd", b"not json", None),
    ("cmd", b"\xff\xfe", None),
    ("cmd", b"[1, 2]", None),
    ("mocap", b'{"seq": 1,', None),
    # missing fields
    ("cmd", raw({k: v for k, v in valve_cmd_doc().items() if k != "seq"}), "seq"),
    ("cmd", raw({k: v for k, v in valve_cmd_doc().items() if k != "t_ns"}), "t_ns"),
    ("state", raw({k: v for k, v in valve_state_doc().items() if k != P}), P),
    ("mocap", raw(mocap_doc(bodies=[{"name": "tip", "wxyz": [1, 0, 0, 0], "valid": True}])),
     "bodies[0].position_m"),
    ("telemetry", raw({k: v for k, v in state_doc().items() if k != "q"}), "q"),
    ("event", raw({"t_ns": 1, "detail": "x"}), "kind"),
    # wrong types
    ("cmd", raw(valve_cmd_doc(seq="3")), "seq"),
    ("cmd", raw(valve_cmd_doc(seq=3.0)), "seq"),
    ("cmd", raw(valve_cmd_doc(seq=True)), "seq"),
    ("cmd", raw(valve_cmd_doc(t_ns=None)), "t_ns"),
    ("cmd", raw(valve_cmd_doc(pressure_pa=1e4)), P),
    ("cmd", raw(valve_cmd_doc(pressure_pa=[1e4] * 7 + ["1"])), "pressure_pa[7]"),
    ("cmd", raw(valve_cmd_doc(pressure_pa=[None] * N)), "pressure_pa[0]"),
    ("cmd", raw(valve_cmd_doc(gripper_closed=1)), "gripper_closed"),
    ("state", raw(valve_state_doc(fault=3)), "fault"),
    ("mocap", raw(mocap_doc(bodies={"tip": body_doc()})), "bodies"),
    ("mocap", raw(mocap_doc(bodies=[body_doc(name=7)])), "bodies[0].name"),
    ("mocap", raw(mocap_doc(bodies=[body_doc(valid="yes")])), "bodies[0].valid"),
    ("telemetry", raw(state_doc(mode="flying")), "mode"),
    ("telemetry", raw(state_doc(faults="none")), "faults"),
    ("event", raw(event_doc(data=[1])), "data"),
    # out of range
    ("cmd", raw(valve_cmd_doc(seq=-1)), "seq"),
    ("cmd", raw(valve_cmd_doc(t_ns=2**63)), "t_ns"),
    ("telemetry", raw(state_doc(mocap_age_s=-0.1)), "mocap_age_s"),
    ("telemetry", raw(state_doc(tip_error_m=-1.0)), "tip_error_m"),
    # wrong lengths
    ("cmd", raw(valve_cmd_doc(pressure_pa=[1e4] * (N - 1))), P),
    ("cmd", raw(valve_cmd_doc(pressure_pa=[])), P),
    ("state", raw(valve_state_doc(pressure_pa=[1e4] * (N + 1))), P),
    ("mocap", raw(mocap_doc(bodies=[body_doc(position_m=[0, 0])])), "bodies[0].position_m"),
    ("mocap", raw(mocap_doc(bodies=[body_doc(wxyz=[1, 0, 0])])), "bodies[0].wxyz"),
    ("telemetry", raw(state_doc(q_dot=[0.0] * 4)), "q_dot"),
    ("telemetry", raw(state_doc(tip_position_m=[0.0] * 2)), "tip_position_m"),
    ("telemetry", raw(state_doc(pressure_pa=[0.0] * 6)), P),
    # semantics
    ("mocap", raw(mocap_doc(bodies=[body_doc(wxyz=[2, 0, 0, 0])])), "bodies[0].wxyz"),
    ("mocap", raw(mocap_doc(bodies=[body_doc(name="")])), "bodies[0].name"),
    ("mocap", raw(mocap_doc(bodies=[body_doc(), body_doc()])), "bodies[1].name"),
    ("event", raw(event_doc(kind="")), "kind"),
    # NaN / infinity (Python's json writes NaN and Infinity, which are not JSON)
    ("cmd", raw(valve_cmd_doc(pressure_pa=[1e4] * 5 + [math.nan] + [1e4] * 2)), "pressure_pa[5]"),
    ("cmd", raw(valve_cmd_doc(pressure_pa=[math.inf] * N)), "pressure_pa[0]"),
    ("cmd", raw(valve_cmd_doc()).replace(b"10000.0,", b"1e999,", 1), "pressure_pa[0]"),
    ("state", raw(valve_state_doc(pressure_pa=[-math.inf] * N)), "pressure_pa[0]"),
    ("mocap", raw(mocap_doc(bodies=[body_doc(position_m=[0, math.nan, 0])])),
     "bodies[0].position_m[1]"),
    ("mocap", raw(mocap_doc(bodies=[body_doc(wxyz=[math.nan, 0, 0, 0], valid=False)])),
     "bodies[0].wxyz[0]"),
    ("telemetry", raw(state_doc(tip_error_m=math.inf)), "tip_error_m"),
    ("telemetry", raw(state_doc(q=[0.0, math.nan, 0.0, 0.0, 0.0])), "q[1]"),
]  # fmt: skip


@pytest.mark.parametrize(("kind", "payload", "field"), MALFORMED)
def test_malformed_payload_raises_message_error_naming_field(
    kind: str, payload: bytes, field: str | None
) -> None:
    """Every malformed payload raises MessageError whose field (and text) names the culprit."""
    with pytest.raises(MessageError) as info:
        DECODERS[kind](payload)
    assert info.value.field == field
    assert isinstance(info.value, ValueError)
    if field is not None:
        assert repr(field) in str(info.value)
    else:
        assert "JSON" in str(info.value)


def test_validators_check_constructed_messages() -> None:
    """Messages built in Python are checked before publishing (NaN, length, types)."""
    nan_p = [0.0] * 3 + [math.nan] * 5
    nan_cmd = ValveCommand(seq=0, t_ns=0, pressure_pa=nan_p, gripper_closed=False)
    with pytest.raises(MessageError, match="pressure_pa\\[3\\]"):
        validate_valve_command(nan_cmd, N)
    huge = ValveCommand(seq=0, t_ns=0, pressure_pa=[10**400] * N, gripper_closed=False)
    with pytest.raises(MessageError, match="finite"):
        validate_valve_command(huge, N)
    ok = ValveCommand(seq=0, t_ns=0, pressure_pa=[0.0] * N, gripper_closed=False)
    validate_valve_command(ok, N)
    with pytest.raises(MessageError, match="expected 9 values"):
        validate_valve_command(ok, N + 1)
    with pytest.raises(ValueError, match="n_channels"):
        validate_valve_command(ok, 0)
    bad_body = MocapBody(name="tip", position_m=[0.0, 0.0], wxyz=[1.0, 0, 0, 0], valid=True)
    with pytest.raises(MessageError, match="position_m"):
        validate_mocap_frame(MocapFrame(seq=0, t_ns=0, bodies=[bad_body]))
    with pytest.raises(MessageError, match="mode"):
        validate_telemetry_state(TelemetryState(**state_doc(mode="fast")))


def test_encode_rejects_unencodable_data() -> None:
    """Event data that is not JSON raises MessageError, not TypeError."""
    with pytest.raises(MessageError, match="JSON"):
        encode(TelemetryEvent(t_ns=0, kind="x", detail="y", data={"obj": object()}))


def test_as_floats_converts_sequences() -> None:
    """as_floats gives plain Python floats, of sequences and of 1-D arrays of any dtype; an
    array of arrays is refused as before."""
    assert as_floats((1, 2.5)) == [1.0, 2.5]
    for values in (np.array([1.0, 2.5, math.nan]), np.array([1, 2], dtype=np.int64)):
        out = as_floats(values)
        assert all(type(v) is float for v in out)
        assert out[:2] == values[:2].tolist()
    assert math.isnan(as_floats(np.array([math.nan]))[0])
    assert as_floats(np.array([1.5], dtype=np.float32)) == [1.5]
    with pytest.raises(TypeError):
        as_floats(np.zeros((2, 3)))


finite = st.floats(allow_nan=False, allow_infinity=False)
seqs = st.integers(min_value=0, max_value=2**63 - 1)


@st.composite
def unit_quaternions(draw: st.DrawFn) -> list[float]:
    v = draw(
        st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
            lambda v: sum(x * x for x in v) > 1e-2
        )
    )
    norm = math.sqrt(sum(x * x for x in v))
    return [x / norm for x in v]


bodies = st.builds(
    MocapBody,
    name=st.text(min_size=1, max_size=12),
    position_m=st.lists(finite, min_size=3, max_size=3),
    wxyz=unit_quaternions(),
    valid=st.booleans(),
)


@given(
    seq=seqs,
    t_ns=seqs,
    pressure_pa=st.lists(finite, min_size=N, max_size=N),
    gripper_closed=st.booleans(),
)
def test_valve_command_round_trip_property(
    seq: int, t_ns: int, pressure_pa: list[float], gripper_closed: bool
) -> None:
    """Any well-formed valve command survives encode → decode exactly."""
    cmd = ValveCommand(seq=seq, t_ns=t_ns, pressure_pa=pressure_pa, gripper_closed=gripper_closed)
    assert decode_valve_command(encode(cmd), N) == cmd


@given(seq=seqs, t_ns=seqs, bodies=st.lists(bodies, max_size=6, unique_by=lambda b: b.name))
def test_mocap_frame_round_trip_property(seq: int, t_ns: int, bodies: list[MocapBody]) -> None:
    """Any well-formed mocap frame survives encode → decode exactly."""
    frame = MocapFrame(seq=seq, t_ns=t_ns, bodies=bodies)
    assert decode_mocap_frame(encode(frame)) == frame


@given(
    state=st.builds(
        ValveState,
        seq=seqs,
        t_ns=seqs,
        pressure_pa=st.lists(finite, min_size=N, max_size=N),
        fault=st.none() | st.text(),
    )
)
def test_valve_state_round_trip_property(state: ValveState) -> None:
    """Any well-formed valve state survives encode → decode exactly."""
    assert decode_valve_state(encode(state), N) == state


@given(payload=st.binary(max_size=64) | st.text(max_size=64).map(str.encode))
def test_random_bytes_never_raise_anything_but_message_error(payload: bytes) -> None:
    """Garbage never escapes as anything other than MessageError."""
    for decode in DECODERS.values():
        with contextlib.suppress(MessageError):
            decode(payload)


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_malformed_log_counts_and_rate_limits(caplog: pytest.LogCaptureFixture) -> None:
    """Every drop is counted per key; each key logs at most one line per interval."""
    clock = FakeClock()
    log = MalformedLog(logging.getLogger("test.drops"), interval_s=5.0, clock=clock)
    with caplog.at_level(logging.WARNING, logger="test.drops"):
        for _ in range(10):
            log.drop("mocap", MessageError("mocap/frame", "seq", "bad"))
        log.drop("state", "short")
        assert len(caplog.records) == 2
        clock.t = 4.9
        log.drop("mocap", "again")
        assert len(caplog.records) == 2
        clock.t = 5.0
        log.drop("mocap", "later")
    assert len(caplog.records) == 3
    assert "dropped 11 malformed message(s) on mocap (12 in total)" in caplog.records[-1].message
    assert log.count("mocap") == 12 and log.count("state") == 1 and log.count("none") == 0
    assert log.total == 13 and log.counts() == {"mocap": 12, "state": 1}


def test_malformed_log_drop_never_raises_in_a_loop() -> None:
    """The intended use: decode or drop, and the loop goes on."""
    log = MalformedLog(interval_s=60.0)
    good = 0
    for payload in (b"x", raw(valve_cmd_doc()), b"{}", raw(valve_cmd_doc(seq=-5))):
        try:
            decode_valve_command(payload, N)
            good += 1
        except MessageError as e:
            log.drop("valves/cmd", e)
    assert good == 1 and log.count("valves/cmd") == 3
    with pytest.raises(ValueError):
        MalformedLog(interval_s=-1.0)


def test_msgspec_strictness_assumptions() -> None:
    """msgspec rejects numbers beyond float range, as the decoders rely on."""
    with pytest.raises(msgspec.ValidationError):
        msgspec.json.decode(b"[1e999]", type=list[float])
