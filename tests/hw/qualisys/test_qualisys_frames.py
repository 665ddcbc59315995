"""The Qualisys bridge's packet → frame conversion: QTM's layout and units to the wire's,
lost bodies, and the estimator's q from emulated frames (pure, no sockets)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from qtm_rt.packet import QRTPacket
from sopra_qualisys_helpers import (
    DESCRIPTION,
    LAB,
    arm_poses,
    column_major,
    estimator_bodies,
    packet_of,
    random_q,
    same_rotation,
)

from control.estimator import EstimatorError, configuration_from_bodies
from control.rotations import exp_so3, matrix_from_quat
from hw.messages import decode_mocap_frame, encode, validate_mocap_frame
from hw.qualisys.bridge import (
    MissingBodiesError,
    PacketMismatchError,
    body_from_qtm,
    frame_from_packet,
    wire_names_for,
    wxyz_from_qtm_rotation,
)
from hw.sim.qtm_packets import data_packet, qtm_body_values
from hw.sim.qtm_server import BodyPose

KNOWN = [
    ("identity", np.eye(3), [1.0, 0.0, 0.0, 0.0]),
    ("z +90°", exp_so3(np.array([0.0, 0.0, math.pi / 2])), [math.sqrt(0.5), 0, 0, math.sqrt(0.5)]),
    ("x 180°", np.diag([1.0, -1.0, -1.0]), [0.0, 1.0, 0.0, 0.0]),
    ("y 180°", np.diag([-1.0, 1.0, -1.0]), [0.0, 0.0, 1.0, 0.0]),
    ("z 180°", np.diag([-1.0, -1.0, 1.0]), [0.0, 0.0, 0.0, 1.0]),
    ("120° about (1,1,1)", np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]]), [0.5, 0.5, 0.5, 0.5]),
]


@pytest.mark.parametrize(("what", "R", "wxyz"), KNOWN, ids=[k[0] for k in KNOWN])
def test_known_rotations_convert_from_column_major(what: str, R: np.ndarray, wxyz: list) -> None:
    """QTM's column-major matrix of a known rotation gives its quaternion (w ≥ 0; ± at 180°)."""
    got = wxyz_from_qtm_rotation(column_major(R))
    assert got is not None
    assert same_rotation(got, np.array(wxyz), 1e-15)
    assert got[0] >= 0.0
    # Row-major reading would invert a rotation: the layout matters.
    if what == "z +90°":
        assert got[3] > 0


def test_mm_become_m_and_names_map_in_qtm_order() -> None:
    """mm → m; bodies in QTM order under wire names, unmapped left out; QTM stamps beside."""
    qtm_bodies = ["3", "spare", "0", "1", "2"]
    poses = [BodyPose(n, [0.001 * i, -0.25, 1.5], np.eye(3)) for i, n in enumerate(qtm_bodies)]
    frame = frame_from_packet(
        packet_of(qtm_bodies, poses, frame=77), wire_names_for(qtm_bodies, LAB), 5, 9
    )
    validate_mocap_frame(frame)
    assert [b.name for b in frame.bodies] == ["tip", "mount", "stage", "seg1"]
    assert frame.bodies[1].position_m == pytest.approx([0.002, -0.25, 1.5], abs=1e-9)
    assert (frame.seq, frame.t_ns, frame.source_frame, frame.source_t_us) == (5, 9, 77, 77_000)
    assert decode_mocap_frame(encode(frame)) == frame


@settings(max_examples=300, deadline=None)
@given(
    v=st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
        lambda v: sum(x * x for x in v) > 1e-2
    )
)
def test_quaternion_matrix_quaternion_round_trip(v: list[float]) -> None:
    """Quaternion → column-major matrix → quaternion: same rotation to 1e-12 (1e-6 via float32)."""
    q = np.asarray(v) / np.linalg.norm(v)
    m = column_major(matrix_from_quat(q))
    got = wxyz_from_qtm_rotation(m)
    assert got is not None and same_rotation(got, q, 1e-12)
    assert abs(math.fsum(c * c for c in got) - 1.0) < 1e-12 and got[0] >= 0.0
    got32 = wxyz_from_qtm_rotation(np.asarray(m, dtype=np.float32).astype(float).tolist())
    assert got32 is not None and same_rotation(got32, q, 1e-6)


def test_lost_body_is_invalid_with_finite_placeholders() -> None:
    """NaN, inf or non-rotations: invalid, with finite placeholders; the estimator refuses them."""
    good = [0.0, 0.0, -100.0, *column_major(np.eye(3))]
    cases = {
        "nan": [math.nan] * 12,
        "inf": [*good[:2], math.inf, *good[3:]],
        "scaled": [*good[:3], *column_major(2.0 * np.eye(3))],
        "reflection": [*good[:3], *column_major(np.diag([1.0, 1.0, -1.0]))],
        "zero": [*good[:3], *[0.0] * 9],
    }
    for what, values in cases.items():
        body = body_from_qtm("seg1", values)
        assert not body.valid, what
        assert all(math.isfinite(v) for v in (*body.position_m, *body.wxyz))
        assert body.wxyz == [0.0, 0.0, 0.0, 0.0]
    q = np.array([0.02, 0.1, -0.2, 0.3, 0.0])
    poses = [p if p.name != "2" else BodyPose("2", None) for p in arm_poses(q)]
    frame = frame_from_packet(packet_of(list(LAB), poses), tuple(LAB.values()), 0, 1)
    validate_mocap_frame(frame)
    assert decode_mocap_frame(encode(frame)) == frame
    assert [b.valid for b in frame.bodies] == [True, True, False, True]
    with pytest.raises(EstimatorError, match="seg1"):
        configuration_from_bodies(DESCRIPTION, estimator_bodies(frame))


def test_a_packet_that_does_not_fit_the_parameters_is_refused() -> None:
    """Another body count than the parameters, or no 6D component: PacketMismatchError."""
    packet = packet_of(["0", "1", "2"], [])
    with pytest.raises(PacketMismatchError, match="3 bodies"):
        frame_from_packet(packet, ("mount", "stage"), 0, 0)
    res_only = QRTPacket(data_packet(0, 1, [qtm_body_values(None)], ("6dres",))[8:])
    with pytest.raises(PacketMismatchError, match="without a 6D component"):
        frame_from_packet(res_only, ("mount",), 0, 0)


def test_missing_configured_body_is_named_with_what_qtm_offers() -> None:
    """A configured body QTM lacks: one line naming it, its wire name and QTM's bodies."""
    with pytest.raises(MissingBodiesError) as caught:
        wire_names_for(["0", "1", "2", "ball"], LAB)
    text = str(caught.value)
    assert text == "QTM does not offer configured body '3' (tip); QTM offers '0', '1', '2', 'ball'"
    # A repeated QTM name is published once.
    assert wire_names_for(["0", "0", "1", "2", "3"], LAB) == ("mount", None, "stage", "seg1", "tip")


def test_estimator_recovers_q_from_noise_free_emulated_frames() -> None:
    """Noise-free emulated frames (mount off origin, turned) give q back to 1e-6, θ = 0 included."""
    rng = np.random.default_rng(7)
    qs = [np.zeros(DESCRIPTION.nq), np.array([0.05, 1e-9, 0.0, 0.0, 1e-3])]
    qs += [random_q(rng) for _ in range(30)]
    names = tuple(LAB.values())
    for q in qs:
        frame = frame_from_packet(packet_of(list(LAB), arm_poses(q)), names, 0, 1)
        wire = decode_mocap_frame(encode(frame))
        q_est = configuration_from_bodies(DESCRIPTION, estimator_bodies(wire))
        np.testing.assert_allclose(q_est, q, atol=1e-6, rtol=0)


_QTM_FLOAT = st.floats(width=32, allow_nan=True, allow_infinity=True)


@settings(max_examples=300, deadline=None)
@given(
    bodies=st.lists(st.lists(_QTM_FLOAT, min_size=12, max_size=12), min_size=1, max_size=6),
    frame_number=st.integers(0, 2**32 - 1),
    timestamp_us=st.integers(0, 2**63 - 1),
    rotations=st.lists(st.integers(0, 2**31), min_size=6, max_size=6),
)
def test_every_frame_built_from_any_packet_passes_validation(
    bodies: list[list[float]], frame_number: int, timestamp_us: int, rotations: list[int]
) -> None:
    """The bridge publishes its frames unvalidated (`checked=True`): whatever floats QTM sends
    (NaN, inf, huge, not a rotation; half of the bodies a real rotation), the frame passes."""
    for i, seed in enumerate(rotations[: len(bodies)]):
        if seed % 2:  # a real rotation, so the valid branch is exercised as often
            R = exp_so3(np.random.default_rng(seed).normal(size=3))
            bodies[i][3:] = column_major(R)
    names = tuple(f"body{i}" for i in range(len(bodies)))
    packet = QRTPacket(data_packet(timestamp_us, frame_number, bodies)[8:])
    frame = frame_from_packet(packet, names, 7, 123)
    validate_mocap_frame(frame)
    assert decode_mocap_frame(encode(frame)) == frame
