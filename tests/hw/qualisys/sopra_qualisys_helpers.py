"""Helpers of the Qualisys bridge's tests: the arm's true poses in QTM's frame, a Zenoh peer
that records the wire, and the asyncio plumbing to run a bridge beside the emulated QTM."""

from __future__ import annotations

import asyncio
import math
import threading
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from typing import Any

import numpy as np
import zenoh
from qtm_rt.packet import QRTPacket
from sopra_test_support import free_port

from control.description import RobotDescription, load_description
from control.estimator import Body
from control.kinematics import body_transforms
from control.rotations import exp_so3
from hw.keys import Keys
from hw.messages import MocapFrame, decode_mocap_frame
from hw.qualisys.bridge import QualisysBridge
from hw.qualisys.config import LAB_BODIES, QualisysSettings
from hw.session import ZenohSettings, open_session
from hw.sim.qtm_packets import data_packet, qtm_body_values
from hw.sim.qtm_server import BodyPose, QtmServer

KEYS = Keys()
DESCRIPTION = load_description()
LAB = dict(LAB_BODIES)  # "0" mount, "1" stage, "2" seg1, "3" tip
QTM_OF = {wire: qtm for qtm, wire in LAB.items()}
# The capture frame: the mount 0.7 m off the origin, 0.3 m up, turned 40° about z.
T_QTM_WORLD = np.eye(4)
T_QTM_WORLD[:3, :3] = exp_so3(np.array([0.0, 0.0, math.radians(40.0)]))
T_QTM_WORLD[:3, 3] = [0.7, -0.2, 0.3]


def column_major(R: np.ndarray) -> list[float]:
    """QTM's layout of a rotation: m[3c + r] = R[r][c]."""
    return np.asarray(R, dtype=float).flatten(order="F").tolist()


def same_rotation(a: list[float], b: np.ndarray, tol: float) -> bool:
    """Quaternions equal up to sign."""
    return min(np.abs(np.asarray(a) - b).max(), np.abs(np.asarray(a) + b).max()) < tol


def arm_poses(q: np.ndarray, T_qtm_world: np.ndarray = T_QTM_WORLD) -> list[BodyPose]:
    """True poses of the arm's bodies in QTM's frame under the lab's QTM names."""
    poses = []
    for name, T_world_body in body_transforms(DESCRIPTION, q).items():
        if name not in QTM_OF:
            continue  # seg2 is the tip's frame
        T = T_qtm_world @ T_world_body
        poses.append(BodyPose(QTM_OF[name], T[:3, 3], T[:3, :3]))
    return poses


def random_q(rng: np.random.Generator, description: RobotDescription = DESCRIPTION) -> np.ndarray:
    q = rng.uniform(-0.6, 0.6, description.nq)
    q[0] = rng.uniform(0.0, description.prismatic.stroke_m)
    return q


def estimator_bodies(frame: MocapFrame) -> dict[str, Body]:
    return {b.name: Body(b.position_m, b.wxyz, b.valid) for b in frame.bodies}


def packet_of(server_bodies: list[str], poses: list[BodyPose], frame: int = 1) -> QRTPacket:
    """The QRTPacket qtm-rt makes of the emulator's data packet for these poses."""
    given_poses = {p.name: p for p in poses}
    values = [
        qtm_body_values(given_poses[n].position_m, given_poses[n].R)
        if n in given_poses
        else qtm_body_values(None)
        for n in server_bodies
    ]
    return QRTPacket(data_packet(1_000 * frame, frame, values)[8:])


class Wire:
    """A Zenoh peer listening on a free loopback port; records mocap frames and alive/mocap."""

    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.session = open_session(ZenohSettings(listen=(self.endpoint,)))
        self.frames: list[MocapFrame] = []
        self.alive_changes: list[bool] = []
        self._lock = threading.Lock()
        self._subscriber = self.session.declare_subscriber(KEYS.mocap_frame, self._frame)
        self._liveliness = self.session.liveliness().declare_subscriber(
            KEYS.alive_mocap, self._alive, history=True
        )

    def _frame(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.frames.append(decode_mocap_frame(sample.payload.to_bytes()))

    def _alive(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.alive_changes.append(sample.kind == zenoh.SampleKind.PUT)

    @property
    def alive(self) -> bool:
        with self._lock:
            return bool(self.alive_changes) and self.alive_changes[-1]

    def count(self) -> int:
        with self._lock:
            return len(self.frames)

    def close(self) -> None:
        self._liveliness.undeclare()
        self._subscriber.undeclare()
        self.session.close()


def run(scenario: Callable[[], Awaitable[Any]]) -> Any:
    return asyncio.run(asyncio.wait_for(scenario(), 100))


async def until(predicate: Callable[[], Any], what: str, timeout: float = 20.0) -> Any:
    """Poll on the loop until `predicate()` is truthy; AssertionError naming `what`."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while not (value := predicate()):
        if loop.time() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(0.01)
    return value


def bridge_settings(server: QtmServer, **kwargs: Any) -> QualisysSettings:
    return QualisysSettings(
        host="127.0.0.1",
        port=server.port,
        timeout_s=kwargs.pop("timeout_s", 1.0),
        reconnect_min_s=0.05,
        reconnect_max_s=0.4,
        **kwargs,
    )


@asynccontextmanager
async def running(bridge: QualisysBridge) -> AsyncIterator[asyncio.Task[int]]:
    """The bridge as a task; stopped (exit 0 expected) on leaving."""
    stop = asyncio.Event()
    task = asyncio.create_task(bridge.run(stop))
    try:
        yield task
    finally:
        stop.set()
        code = await asyncio.wait_for(task, 20)
        assert code == 0 or task.done()


async def publish_and_wait(server: QtmServer, wire: Wire, poses: list[BodyPose]) -> MocapFrame:
    """Publish one QTM frame and return the wire frame it became."""
    n = wire.count()
    assert server.publish(poses) == 1
    await until(lambda: wire.count() > n, "the frame on the wire")
    return wire.frames[-1]


async def stream_up(
    server: QtmServer, wire: Wire, bridge: QualisysBridge, poses: list[BodyPose], session: int
) -> None:
    """Wait until the bridge's `session`-th QTM connection streams: its stream request is
    answered by a first frame (QTM answers `streamframes` with data), the token is up."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + 20.0
    while not (bridge.stats.sessions >= session and wire.alive):
        if loop.time() > deadline:
            raise AssertionError(f"session {session} not streaming: {bridge.stats}")
        if server.streaming_clients:
            server.publish(poses)
        await asyncio.sleep(0.02)
    await until(lambda: wire.count() >= bridge.stats.frames, "the answering frames on the wire")


class ServerThread:
    """A QtmServer on its own loop in a thread, for a bridge run as a subprocess."""

    def __init__(self, bodies: list[str], **kwargs: Any) -> None:
        self.server = QtmServer(bodies, **kwargs)
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, daemon=True)

    def __enter__(self) -> QtmServer:
        self._thread.start()
        asyncio.run_coroutine_threadsafe(self.server.start(), self.loop).result(10)
        return self.server

    def __exit__(self, *_exc: object) -> None:
        asyncio.run_coroutine_threadsafe(self.server.stop(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(10)
        self.loop.close()
