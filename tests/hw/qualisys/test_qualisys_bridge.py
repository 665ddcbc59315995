"""The Qualisys bridge on the real qtm-rt client against the emulated QTM server on loopback,
publishing over real Zenoh sessions: streaming, lost bodies, no frames, reconnections."""

from __future__ import annotations

import asyncio
import time

import numpy as np
from sopra_qualisys_helpers import (
    DESCRIPTION,
    KEYS,
    LAB,
    Wire,
    arm_poses,
    bridge_settings,
    estimator_bodies,
    publish_and_wait,
    random_q,
    run,
    running,
    stream_up,
    until,
)
from sopra_test_support import free_port

from control.estimator import configuration_from_bodies
from hw.qualisys.bridge import QualisysBridge
from hw.qualisys.config import QualisysSettings
from hw.session import ZenohSettings
from hw.sim.qtm_server import BodyPose, QtmServer


def test_bridge_streams_one_wire_frame_per_qtm_frame(wire: Wire) -> None:
    """One wire frame per QTM frame, bodies by wire name, q back to 1e-6; token while streaming."""

    async def scenario() -> None:
        server = QtmServer(["0", "1", "2", "3", "wand"])
        await server.start()
        bridge = QualisysBridge(bridge_settings(server), ZenohSettings.bridge(wire.endpoint), KEYS)
        rng = np.random.default_rng(3)
        try:
            async with running(bridge):
                await stream_up(server, wire, bridge, arm_poses(np.zeros(5)), 1)
                n0 = bridge.stats.frames  # the seq of the next frame
                qs = [random_q(rng) for _ in range(40)]
                for q in qs:
                    server.publish([*arm_poses(q), BodyPose("wand", [0.0, 0.0, 2.0])])
                    await asyncio.sleep(0.002)
                last = n0 + len(qs) - 1
                await until(lambda: wire.frames[-1].seq >= last, f"{len(qs)} frames")
                await asyncio.sleep(0.1)
                frames = [f for f in wire.frames if f.seq >= n0]
                assert [f.seq for f in frames] == list(range(n0, n0 + len(qs)))
                numbers = [f.source_frame for f in frames]
                assert numbers == list(range(numbers[0], numbers[0] + len(qs)))
                for frame, q in zip(frames, qs, strict=True):
                    assert [b.name for b in frame.bodies] == ["mount", "stage", "seg1", "tip"]
                    q_est = configuration_from_bodies(DESCRIPTION, estimator_bodies(frame))
                    np.testing.assert_allclose(q_est, q, atol=1e-6, rtol=0)
                assert bridge.stats.sessions == 1
            await until(lambda: not wire.alive, "the token dropped at stop")
        finally:
            await server.stop()

    run(scenario)


def test_a_body_qtm_lost_goes_out_invalid_never_held(wire: Wire) -> None:
    """A body QTM lost (NaN) or left out goes out invalid in that frame, never its old pose."""

    async def scenario() -> None:
        server = QtmServer(list(LAB))
        await server.start()
        bridge = QualisysBridge(bridge_settings(server), ZenohSettings.bridge(wire.endpoint), KEYS)
        q = np.array([0.03, 0.2, -0.1, 0.3, 0.1])
        try:
            async with running(bridge):
                await stream_up(server, wire, bridge, arm_poses(q), 1)
                seen = await publish_and_wait(server, wire, arm_poses(q))
                lost = [p if p.name != "2" else BodyPose("2", None) for p in arm_poses(q)]
                frame = await publish_and_wait(server, wire, lost)
                by_name = {b.name: b for b in frame.bodies}
                assert not by_name["seg1"].valid
                assert by_name["seg1"].position_m != seen.bodies[2].position_m
                assert all(by_name[n].valid for n in ("mount", "stage", "tip"))
                frame = await publish_and_wait(server, wire, arm_poses(q)[:3])  # "3" absent
                assert [b.valid for b in frame.bodies] == [True, True, True, False]
        finally:
            await server.stop()

    run(scenario)


def test_no_qtm_frames_means_nothing_published(wire: Wire) -> None:
    """No QTM frames (not measuring): nothing on the wire, probe after probe, nothing repeated."""

    async def scenario() -> None:
        server = QtmServer(list(LAB))
        server.stop_measurement()
        await server.start()
        bridge = QualisysBridge(
            bridge_settings(server, timeout_s=0.6), ZenohSettings.bridge(wire.endpoint), KEYS
        )
        q = np.zeros(DESCRIPTION.nq)
        try:
            async with running(bridge):
                await until(lambda: bridge.stats.sessions == 1 and wire.alive, "streaming")
                await asyncio.sleep(1.5)  # 2 probe periods
                assert wire.count() == 0 and bridge.stats.sessions == 1
                server.start_measurement()  # the bridge reads the bodies, asks for frames again
                await stream_up(server, wire, bridge, arm_poses(q), 1)
                for _ in range(3):
                    await publish_and_wait(server, wire, arm_poses(q))
                n = wire.count()
                server.stop_measurement()
                await asyncio.sleep(1.5)
                assert wire.count() == n and wire.alive
                assert bridge.stats.sessions == 1  # all in one QTM connection
        finally:
            await server.stop()

    run(scenario)


def test_restarted_qtm_is_reconnected_and_its_bodies_read_again(wire: Wire) -> None:
    """QTM restarted, bodies reordered: token drops, the bridge reconnects, maps by a new read."""

    async def scenario() -> None:
        server = QtmServer(list(LAB))
        await server.start()
        bridge = QualisysBridge(bridge_settings(server), ZenohSettings.bridge(wire.endpoint), KEYS)
        q = np.array([0.04, 0.3, 0.1, -0.2, 0.2])
        poses = arm_poses(q)
        try:
            async with running(bridge):
                await stream_up(server, wire, bridge, poses, 1)
                first = await publish_and_wait(server, wire, poses)
                await server.stop()
                await until(lambda: not wire.alive, "the token dropped while QTM is gone")
                await asyncio.sleep(0.5)  # a few failed reconnections
                server.set_bodies(["extra", "3", "2", "1", "0"], notify=False)
                await server.start()
                poses2 = [*poses, BodyPose("extra", [5.0, 5.0, 5.0])]
                await stream_up(server, wire, bridge, poses2, 2)
                second = await publish_and_wait(server, wire, poses2)
                assert [b.name for b in second.bodies] == ["tip", "seg1", "stage", "mount"]
                want = {b.name: b for b in first.bodies}
                for body in second.bodies:  # each name still carries its own body's pose
                    np.testing.assert_allclose(body.position_m, want[body.name].position_m)
                assert second.seq > first.seq
                assert bridge.stats.sessions == 2 and bridge.qtm_names[0] == "extra"
        finally:
            await server.stop()

    run(scenario)


def test_qtm_events_reconnect_or_read_the_bodies_again(wire: Wire) -> None:
    """Settings events, odd packets: re-read; shutdown, abort: reconnect; a lost body: retried."""

    async def scenario() -> None:
        server = QtmServer(list(LAB))
        await server.start()
        bridge = QualisysBridge(bridge_settings(server), ZenohSettings.bridge(wire.endpoint), KEYS)
        q = np.array([0.01, -0.3, 0.2, 0.1, -0.1])
        poses = arm_poses(q)
        mount = poses[0].position_m
        try:
            async with running(bridge) as task:
                await stream_up(server, wire, bridge, poses, 1)
                reads = bridge.stats.parameter_reads
                server.set_bodies(["1", "0", "2", "3"])  # sends "camera settings changed"
                await until(lambda: bridge.stats.parameter_reads > reads, "the re-read")
                frame = await publish_and_wait(server, wire, poses)
                assert frame.bodies[1].name == "mount"
                np.testing.assert_allclose(frame.bodies[1].position_m, mount, atol=1e-7)
                assert bridge.stats.sessions == 1

                # Bodies changed without an event: the first packet of the new count is
                # dropped, the bodies read again, the next frames mapped by the new list.
                server.set_bodies(["9", "1", "0", "2", "3"], notify=False)
                reads, dropped = bridge.stats.parameter_reads, bridge.stats.dropped_packets
                server.publish(poses)
                await until(lambda: bridge.stats.parameter_reads > reads, "the re-read")
                assert bridge.stats.dropped_packets == dropped + 1
                frame = await publish_and_wait(server, wire, poses)
                assert [b.name for b in frame.bodies] == ["stage", "mount", "seg1", "tip"]
                assert bridge.stats.sessions == 1

                await server.qtm_shutdown()
                await until(lambda: not wire.alive, "the token dropped at shutdown")
                await server.start()
                await stream_up(server, wire, bridge, poses, 2)

                server.drop_connections()
                await stream_up(server, wire, bridge, poses, 3)

                server.set_bodies(["0", "1", "2"], notify=False)
                reads = bridge.stats.parameter_reads
                server.drop_connections()
                await until(lambda: bridge.stats.parameter_reads >= reads + 2, "reads without 3")
                assert not task.done() and not wire.alive and bridge.stats.sessions == 3
                server.set_bodies(list(LAB), notify=False)
                await stream_up(server, wire, bridge, poses, 4)
                await publish_and_wait(server, wire, poses)
        finally:
            await server.stop()

    run(scenario)


def test_hung_qtm_is_noticed_and_reconnected(wire: Wire) -> None:
    """QTM silent on an open connection: the probe fails, the token drops; streaming resumes."""

    async def scenario() -> None:
        server = QtmServer(list(LAB))
        await server.start()
        bridge = QualisysBridge(
            bridge_settings(server, timeout_s=0.5), ZenohSettings.bridge(wire.endpoint), KEYS
        )
        poses = arm_poses(np.zeros(DESCRIPTION.nq))
        try:
            async with running(bridge):
                await stream_up(server, wire, bridge, poses, 1)
                server.answering = False
                started = time.monotonic()
                await until(lambda: not wire.alive, "the token dropped")
                assert time.monotonic() - started > 0.5  # one silent period at least
                assert bridge.stats.sessions == 1
                server.answering = True
                await stream_up(server, wire, bridge, poses, 2)
                await publish_and_wait(server, wire, poses)
        finally:
            await server.stop()

    run(scenario)


def test_missing_configured_body_at_start_returns_2(wire: Wire) -> None:
    """A configured body QTM lacks at the first read: exit 2, one-line reason, no token."""

    async def scenario() -> None:
        server = QtmServer(["0", "1", "2", "ball"])
        await server.start()
        bridge = QualisysBridge(bridge_settings(server), ZenohSettings.bridge(wire.endpoint), KEYS)
        try:
            code = await asyncio.wait_for(bridge.run(asyncio.Event()), 20)
            assert code == 2
            assert bridge.error == (
                "QTM does not offer configured body '3' (tip); QTM offers '0', '1', '2', 'ball'"
            )
            await asyncio.sleep(0.2)
            assert wire.alive_changes == []
        finally:
            await server.stop()

    run(scenario)


def test_unreachable_or_silent_qtm_retries_and_stops_promptly(wire: Wire) -> None:
    """Refused or silent QTM: retried with back-off, no token ever; stops at once, exit 0."""

    async def scenario() -> None:
        port = free_port()
        settings = QualisysSettings(
            host="127.0.0.1", port=port, timeout_s=0.3, reconnect_min_s=0.05, reconnect_max_s=0.2
        )
        accepted: list[asyncio.StreamWriter] = []

        async def silent(_r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
            accepted.append(w)

        bridge = QualisysBridge(settings, ZenohSettings.bridge(wire.endpoint), KEYS)
        stop = asyncio.Event()
        task = asyncio.create_task(bridge.run(stop))
        await asyncio.sleep(0.5)  # refused connections
        listener = await asyncio.start_server(silent, "127.0.0.1", port)
        try:
            await until(lambda: len(accepted) >= 2, "two attempts on the silent listener")
            stop.set()
            started = time.monotonic()
            assert await asyncio.wait_for(task, 10) == 0
            assert time.monotonic() - started < 5.0  # no wait for a timeout or back-off
            assert wire.alive_changes == [] and bridge.stats.sessions == 0
        finally:
            listener.close()
            for w in accepted:
                w.close()
            await listener.wait_closed()

    run(scenario)


def test_zenoh_failure_returns_1(wire: Wire) -> None:
    """A Zenoh session that cannot open (listen port taken) ends the bridge with exit 1."""

    async def scenario() -> None:
        server = QtmServer(list(LAB))
        await server.start()
        busy = ZenohSettings(listen=(wire.endpoint,))  # the wire's peer holds that port
        bridge = QualisysBridge(bridge_settings(server), busy, KEYS)
        try:
            assert await asyncio.wait_for(bridge.run(asyncio.Event()), 30) == 1
            assert bridge.error is not None and "SessionError" in bridge.error
            assert bridge.stats.parameter_reads == 1 and bridge.stats.sessions == 0
        finally:
            await server.stop()

    run(scenario)
