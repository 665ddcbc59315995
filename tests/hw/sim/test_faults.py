"""Fault injection of the simulated bridge (hw/sim/faults.py): requests and their effect."""

from __future__ import annotations

import pytest

from hw.messages import MessageError, MocapFrame
from hw.sim.faults import MocapFaults, SimFault, decode_sim_fault

MS = 1_000_000


def frame(seq: int) -> MocapFrame:
    return MocapFrame(seq=seq, t_ns=seq * 5 * MS, bodies=[])


def run(faults: MocapFaults, n: int, t0_ns: int = 0) -> list[tuple[int, int]]:
    """Feed frames 0..n-1 one every 5 ms; (time published [ms], seq) of what comes out."""
    out = []
    for k in range(n + 100):
        now = t0_ns + k * 5 * MS
        due = [frame(k)] if k < n else []
        out += [(round(now / MS), f.seq) for f in faults.filter(due, now)]
    return out


def test_requests_decode_and_bad_ones_are_refused() -> None:
    """Valid requests decode; unknown fields, negatives and a delay without a duration don't."""
    assert decode_sim_fault(b'{"drop_frames": 5}') == SimFault(drop_frames=5)
    assert decode_sim_fault(b'{"delay_ms": 50, "for_s": 1}').delay_ms == 50
    for bad in (
        b'{"drop": 1}',
        b'{"drop_frames": -1}',
        b'{"delay_ms": 50}',
        b"[",
        b'{"freeze_s": 1e9}',
    ):
        with pytest.raises(MessageError):
            decode_sim_fault(bad)


def test_drop_skips_exactly_n_frames() -> None:
    """drop_frames N: the next N frames vanish (a seq gap), the rest pass unchanged."""
    faults = MocapFaults()
    faults.apply(SimFault(drop_frames=5), 0)
    seqs = [seq for _, seq in run(faults, 20)]
    assert seqs == list(range(5, 20))


def test_delay_keeps_order_and_delays_by_d() -> None:
    """delay_ms D for T s: frames in the window come out D late, in order, none lost."""
    faults = MocapFaults()
    faults.apply(SimFault(delay_ms=50, for_s=0.1), 0)
    out = run(faults, 40)
    assert [seq for _, seq in out] == list(range(40))
    assert out[0] == (50, 0)  # 50 ms late
    assert all(t >= seq * 5 for t, seq in out)


def test_freeze_repeats_the_last_frame() -> None:
    """freeze_s T: the last frame is re-sent (same seq) at the rate, then new frames again."""
    faults = MocapFaults()
    assert [f.seq for f in faults.filter([frame(0)], 0)] == [0]
    faults.apply(SimFault(freeze_s=0.02), 0)
    frozen = [faults.filter([frame(k)], k * 5 * MS) for k in range(1, 4)]
    assert [[f.seq for f in fs] for fs in frozen] == [[0], [0], [0]]
    assert [f.seq for f in faults.filter([frame(5)], 25 * MS)] == [5]
