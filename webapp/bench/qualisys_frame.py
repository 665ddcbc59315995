"""`qualisys_frame_us`: one QTM data packet through the Qualisys bridge onto Zenoh, beside bare
qtm-rt decoding of the same packet, in one run.

Ours: the packet's bytes → `QRTPacket` (what qtm-rt's receiver builds before the bridge's
on_packet) → `frame_from_packet` (which checks every value as it builds the frame) →
`BridgeLink.publish_mocap_frame` (encode, put), the bridge's own path (hw/qualisys/bridge.py).
Baseline: `QRTPacket(bytes).get_6d()`, qtm-rt decoding the same bytes. The packet is the
emulator's (hw/sim/qtm_packets.py) for the arm's four bodies at a random q. Samples alternate
between the two so both see the same load; the link's peer is isolated (publishing to nobody,
as the Festo bench). Beside: the conversion alone, the publish alone, and the whole path to a
subscribing peer over loopback TCP, paced at about 1 kHz (a put that reaches a socket costs a
write).
"""

from __future__ import annotations

import argparse
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from qtm_rt.packet import QRTPacket

from control.description import load_description
from control.kinematics import body_transforms
from hw.keys import Keys
from hw.link import BridgeLink
from hw.qualisys.bridge import frame_from_packet
from hw.session import ZenohSettings, open_session
from hw.sim.qtm_packets import data_packet, qtm_body_values

ARM = ("mount", "stage", "seg1", "tip")


@dataclass(frozen=True)
class QualisysFrameBench:
    """One packet → frame → Zenoh put [µs] beside qtm-rt's decoding of it."""

    p50: float
    """Median of packet bytes → QRTPacket → checked frame → encoded, put [µs]."""
    p99: float
    baseline_p50: float
    """Median of `QRTPacket(bytes).get_6d()` on the same bytes [µs]."""
    baseline_p99: float
    ratio_p50: float
    """p50 / baseline_p50 (goal ≤ 1.5)."""
    convert_p50: float
    """Median of QRTPacket + `frame_from_packet` alone [µs]."""
    publish_p50: float
    """Median of `publish_mocap_frame` alone (encode, put) [µs]."""
    peer_p50: float
    """Median of the whole path with a subscribing peer on loopback TCP [µs]."""
    peer_p99: float
    peer_delivered: int
    """Frames the peer received of `peer_frames` sent."""
    peer_frames: int
    frames: int
    """Samples of each kind in the alternating run."""
    bodies: int

    def format_report(self) -> str:
        return "\n".join(
            [
                f"qualisys frame ({self.bodies} bodies, QTM packet → mocap/frame put, "
                f"{self.frames} each):",
                f"  bridge  p50 {self.p50:7.1f} µs   p99 {self.p99:7.1f} µs"
                f"   (convert {self.convert_p50:.1f} µs, publish {self.publish_p50:.1f} µs)",
                f"  qtm-rt  p50 {self.baseline_p50:7.1f} µs   p99 {self.baseline_p99:7.1f} µs"
                f"   ratio p50 {self.ratio_p50:.2f} (goal ≤ 1.5)",
                f"  to a peer on loopback: p50 {self.peer_p50:.1f} µs   p99 {self.peer_p99:.1f} µs"
                f"   delivered {self.peer_delivered}/{self.peer_frames}",
            ]
        )


def arm_packet(seed: int = 0) -> bytes:
    """A 6D data packet's payload (after the `<II` header, as qtm-rt's receiver hands it to
    QRTPacket) of the arm's bodies at a random q, in QTM's frame off the mount."""
    description = load_description()
    rng = np.random.default_rng(seed)
    q = rng.uniform(-0.5, 0.5, description.nq)
    q[0] = 0.5 * description.prismatic.stroke_m
    T_qtm_world = np.eye(4)
    T_qtm_world[:3, 3] = [0.7, -0.2, 0.3]
    poses = {n: T_qtm_world @ T for n, T in body_transforms(description, q).items()}
    values = [qtm_body_values(poses[n][:3, 3], poses[n][:3, :3]) for n in ARM]
    return data_packet(123_456, 42, values)[8:]


def _percentiles(samples: list[float]) -> tuple[float, float]:
    a = np.asarray(samples)
    return float(np.median(a)), float(np.percentile(a, 99))


def _time(fn: Callable[[], object], n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        fn()
        out.append((time.perf_counter_ns() - t0) / 1e3)
    return out


def bench_qualisys_frame(frames: int = 20_000, peer_frames: int = 2_000) -> QualisysFrameBench:
    """Time `frames` packets through the bridge's path and as many bare decodings,
    alternating; then `peer_frames` through to a subscribing peer."""
    raw = arm_packet()
    names: tuple[str | None, ...] = ARM
    keys = Keys("bench")
    link = BridgeLink(ZenohSettings(), keys, 1, valves=False)
    link.start()
    seq = 0

    def ours() -> None:
        nonlocal seq
        link.publish_mocap_frame(frame_from_packet(QRTPacket(raw), names, seq, seq), checked=True)
        seq += 1

    def bare() -> None:
        QRTPacket(raw).get_6d()

    try:
        for _ in range(1_000):  # warm up both
            ours()
            bare()
        samples: dict[str, list[float]] = {"ours": [], "bare": []}
        kinds = {"ours": ours, "bare": bare}
        for i in range(frames):
            for kind in ("ours", "bare") if i % 2 else ("bare", "ours"):
                t0 = time.perf_counter_ns()
                kinds[kind]()
                samples[kind].append((time.perf_counter_ns() - t0) / 1e3)
        convert = _time(lambda: frame_from_packet(QRTPacket(raw), names, 0, 0), frames // 4)
        frame = frame_from_packet(QRTPacket(raw), names, 0, 0)
        publish = _time(lambda: link.publish_mocap_frame(frame, checked=True), frames // 4)
    finally:
        link.close()
    peer = _peer_run(raw, names, peer_frames)
    p50, p99 = _percentiles(samples["ours"])
    b50, b99 = _percentiles(samples["bare"])
    return QualisysFrameBench(
        p50=p50,
        p99=p99,
        baseline_p50=b50,
        baseline_p99=b99,
        ratio_p50=p50 / b50,
        convert_p50=_percentiles(convert)[0],
        publish_p50=_percentiles(publish)[0],
        peer_p50=peer[0],
        peer_p99=peer[1],
        peer_delivered=peer[2],
        peer_frames=peer_frames,
        frames=frames,
        bodies=len(ARM),
    )


def _peer_run(raw: bytes, names: tuple[str | None, ...], n: int) -> tuple[float, float, int]:
    """The whole path to a subscribing peer over loopback TCP, about 1 kHz."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    keys = Keys("bench")
    session = open_session(ZenohSettings(listen=(endpoint,)))
    received = 0
    lock = threading.Lock()

    def count(_sample: object) -> None:
        nonlocal received
        with lock:
            received += 1

    subscriber = session.declare_subscriber(keys.mocap_frame, count)
    link = BridgeLink(ZenohSettings(connect=(endpoint,)), keys, 1, valves=False)
    try:
        link.start()
        frame = frame_from_packet(QRTPacket(raw), names, 0, 0)
        deadline = time.monotonic() + 10.0
        while received == 0 and time.monotonic() < deadline:  # the route is up
            link.publish_mocap_frame(frame)
            time.sleep(0.01)
        with lock:
            received = 0
        samples = []
        for i in range(n):
            t0 = time.perf_counter_ns()
            link.publish_mocap_frame(frame_from_packet(QRTPacket(raw), names, i, i), checked=True)
            samples.append((time.perf_counter_ns() - t0) / 1e3)
            time.sleep(0.001)
        time.sleep(0.5)  # the last ones in flight
        with lock:
            delivered = received
    finally:
        link.close()
        subscriber.undeclare()
        session.close()
    p50, p99 = _percentiles(samples)
    return p50, p99, delivered


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m webapp.bench.qualisys_frame")
    parser.add_argument("--frames", type=int, default=20_000, help="samples of each kind")
    args = parser.parse_args()
    print(bench_qualisys_frame(args.frames).format_report())


if __name__ == "__main__":
    main()
