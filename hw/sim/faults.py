"""Fault injection for the SIMULATED bridge only (`sopra bridge sim --fault-injection`).

Tests publish one JSON object on `sopra/<robot>/sim/fault` (`Keys.sim_fault`); the simulated
bridge, started with `--fault-injection`, subscribes and disturbs its own mocap stream:

- `{"drop_frames": N}`: the next N frames are not published (their seq numbers are skipped,
  as a lossy mocap network would);
- `{"delay_ms": D, "for_s": T}`: frames due in the next T seconds are published D ms late
  (in order; the frames behind them queue up and follow in a burst);
- `{"freeze_s": T}`: for T seconds the last published frame is re-published at the mocap
  rate instead of new ones (same seq and stamp: a frozen mocap system).

Real bridges never subscribe to this key, and the simulated one ignores it without the flag.
"""

from __future__ import annotations

from collections import deque

import msgspec

from hw.messages import MessageError, MocapFrame

TOPIC = "sim/fault"
MAX_DURATION_S = 60.0


class SimFault(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """One injected fault; fields left out do nothing."""

    drop_frames: int = 0
    delay_ms: float = 0.0
    for_s: float = 0.0
    freeze_s: float = 0.0


def decode_sim_fault(payload: bytes) -> SimFault:
    """Decode and check a fault request; raises MessageError naming what is wrong."""
    try:
        fault = msgspec.json.decode(payload, type=SimFault)
    except msgspec.DecodeError as exc:
        raise MessageError(TOPIC, None, str(exc)) from None
    if not 0 <= fault.drop_frames <= 100_000:
        raise MessageError(TOPIC, "drop_frames", "must be in [0, 100000]")
    for name in ("delay_ms", "for_s", "freeze_s"):
        value = getattr(fault, name)
        limit = 1e3 * MAX_DURATION_S if name == "delay_ms" else MAX_DURATION_S
        if not 0.0 <= value <= limit:
            raise MessageError(TOPIC, name, f"must be in [0, {limit:g}]")
    if (fault.delay_ms > 0) != (fault.for_s > 0):
        raise MessageError(TOPIC, "for_s", "delay_ms and for_s go together")
    return fault


class MocapFaults:
    """Applies injected faults to the frames a bridge is about to publish (one thread)."""

    def __init__(self) -> None:
        self._drop = 0
        self._delay_ns = 0
        self._delay_until_ns = 0
        self._freeze_until_ns = 0
        self._queue: deque[tuple[int, MocapFrame]] = deque()
        self._last: MocapFrame | None = None

    def apply(self, fault: SimFault, now_ns: int) -> None:
        """Start a fault now (monotonic clock [ns])."""
        self._drop += fault.drop_frames
        if fault.delay_ms > 0:
            self._delay_ns = round(fault.delay_ms * 1e6)
            self._delay_until_ns = now_ns + round(fault.for_s * 1e9)
        if fault.freeze_s > 0:
            self._freeze_until_ns = now_ns + round(fault.freeze_s * 1e9)

    def next_release_ns(self) -> int | None:
        """When the oldest delayed frame is released [ns, monotonic], if one is held."""
        return self._queue[0][0] if self._queue else None

    def filter(self, frames: list[MocapFrame], now_ns: int) -> list[MocapFrame]:
        """The frames to publish now, given the frames due now (monotonic clock [ns])."""
        if now_ns < self._freeze_until_ns:
            self._queue.clear()
            return [self._last] * len(frames) if self._last is not None else []
        out = []
        for frame in frames:
            if self._drop > 0:
                self._drop -= 1
                continue
            delay = self._delay_ns if now_ns < self._delay_until_ns else 0
            self._queue.append((now_ns + delay, frame))
        while self._queue and self._queue[0][0] <= now_ns:
            out.append(self._queue.popleft()[1])
        if out:
            self._last = out[-1]
        return out
