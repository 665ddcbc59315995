"""The emulated QTM RT server against the real qtm-rt 3.1 client (and raw sockets) on loopback."""

from __future__ import annotations

import asyncio
import math
import socket
import struct
import threading
import xml.etree.ElementTree as ET
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
import pytest
import qtm_rt
from qtm_rt.packet import QRTEvent, QRTPacket

from hw.sim.qtm_packets import Event, data_packet, event_packet, qtm_body_values
from hw.sim.qtm_server import GREETING, BodyPose, QtmServer

R_Z90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def run(scenario: Callable[[], Awaitable[Any]]) -> Any:
    return asyncio.run(asyncio.wait_for(scenario(), 60))


async def until(predicate: Callable[[], Any], what: str, timeout: float = 10.0) -> Any:
    """Poll on the loop until `predicate()` is truthy; AssertionError naming `what`."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while not (value := predicate()):
        if loop.time() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(0.005)
    return value


async def connect(server: QtmServer, **kwargs: Any) -> qtm_rt.QRTConnection:
    conn = await qtm_rt.connect("127.0.0.1", port=server.port, version="1.25", **kwargs)
    assert conn is not None
    return conn


def test_handshake_and_text_commands_answer_like_qtm() -> None:
    """qtm-rt connects (greeting, version set) and gets QTM's answers to text commands."""

    async def scenario() -> None:
        server = QtmServer(["0"])
        await server.start()
        try:
            conn = await connect(server)
            assert (await conn.qtm_version()).startswith(b"QTM Version is ")
            assert await conn.byte_order() == b"Byte order is little endian"
            assert await conn.get_state() == QRTEvent.EventCaptureStarted
            assert list(server.commands)[:1] == ["version 1.25"]
            conn.disconnect()
        finally:
            await server.stop()

    run(scenario)


def test_parameters_list_the_bodies_in_order_in_qtm_layout() -> None:
    """`getparameters 6d` is QTM's XML: versioned root, body count, names in order (escaped)."""

    async def scenario() -> None:
        names = ["3", "mount & <base>", "Ä-seg", "tip"]
        server = QtmServer(names)
        await server.start()
        try:
            conn = await connect(server)
            root = ET.fromstring(await conn.get_parameters(["6d"]))
            assert root.tag == "QTM_Parameters_Ver_1.25"
            assert root.findtext("The_6D/Bodies") == "4"
            assert [b.findtext("Name") for b in root.findall("The_6D/Body")] == names
            general = ET.fromstring(await conn.get_parameters(["general"]))
            assert float(general.findtext("General/Frequency") or 0) == server.frequency_hz
            conn.disconnect()
        finally:
            await server.stop()

    run(scenario)


def test_streamed_6d_frames_decode_in_qtm_units_and_layout() -> None:
    """Streamed 6D reaches qtm-rt in mm, column-major, NaN when lost or absent, stamps as given."""

    async def scenario() -> None:
        server = QtmServer(["a", "b", "c"])
        await server.start()
        try:
            conn = await connect(server)
            packets: list[QRTPacket] = []
            started = asyncio.ensure_future(
                conn.stream_frames(components=["6d"], on_packet=packets.append)
            )
            await until(lambda: server.streaming_clients, "the stream request")
            poses = [BodyPose("a", [0.1, -0.2, 0.3], R_Z90), BodyPose("b", None), ("z", [1, 1, 1])]
            assert server.publish(poses, timestamp_us=5_000) == 1
            assert await started == b"Ok"
            server.publish([BodyPose("c", [0.0, 0.0, -0.5])], timestamp_us=10_000)
            await until(lambda: len(packets) == 2, "two frames")
            first, second = packets
            assert (first.timestamp, second.timestamp) == (5_000, 10_000)
            assert second.framenumber == first.framenumber + 1
            info, bodies = first.get_6d()
            assert info.body_count == 3
            (pa, ra), (pb, rb), (pc, _) = bodies
            np.testing.assert_allclose(pa, [100.0, -200.0, 300.0], rtol=1e-6)
            # Column-major: m[3c + r] = R[r][c].
            assert list(ra.matrix) == list(R_Z90.flatten(order="F"))
            assert all(math.isnan(v) for v in (*pb, *rb.matrix))  # lost
            assert all(math.isnan(v) for v in pc)  # not given in this frame
            np.testing.assert_allclose(second.get_6d()[1][2][0], [0.0, 0.0, -500.0])
            await conn.stream_frames_stop()
            await until(lambda: server.streaming_clients == 0, "the stop")
            server.publish([BodyPose("a", [0, 0, 0])])
            await asyncio.sleep(0.1)
            assert len(packets) == 2  # nothing after `streamframes stop`
            conn.disconnect()
        finally:
            await server.stop()

    run(scenario)


def test_6d_with_residual_and_frequency_decimation() -> None:
    """`6dres` carries a residual per body (NaN when lost); `frequency:N` thins 200 Hz to N."""

    async def scenario() -> None:
        server = QtmServer(["a", "b"])
        await server.start()
        try:
            conn = await connect(server)
            packets: list[QRTPacket] = []
            started = asyncio.ensure_future(
                conn.stream_frames(
                    frames="frequency:50", components=["6dres"], on_packet=packets.append
                )
            )
            await until(lambda: server.streaming_clients, "the stream request")
            for i in range(40):  # 0.2 s of frames at 200 Hz
                server.publish([BodyPose("a", [0.0, 0.0, 0.001 * i])], timestamp_us=5_000 * i)
            await started
            await until(lambda: len(packets) == 10, "10 frames at 50 Hz")
            await asyncio.sleep(0.05)
            assert len(packets) == 10
            assert [p.timestamp for p in packets] == [20_000 * k for k in range(10)]
            _, bodies = packets[3].get_6d_residual()
            (pa, _, res_a), (_, _, res_b) = bodies
            assert pa.z == pytest.approx(12.0) and res_a.residual == 0.0
            assert math.isnan(res_b.residual)
            conn.disconnect()
        finally:
            await server.stop()

    run(scenario)


def test_errors_are_error_packets_and_the_connection_survives() -> None:
    """Unsupported components, parameters and XML get error packets; the connection survives."""

    async def scenario() -> None:
        server = QtmServer(["a"])
        await server.start()
        try:
            conn = await connect(server)
            with pytest.raises(qtm_rt.QRTCommandException):
                await conn.get_current_frame(["3d"])
            with pytest.raises(qtm_rt.QRTCommandException):
                await conn.get_parameters(["analog"])
            with pytest.raises(qtm_rt.QRTCommandException):
                await conn.stream_frames(components=["2d"], on_packet=lambda _p: None)
            with pytest.raises(qtm_rt.QRTCommandException):
                await conn.send_xml("<QTM_Settings/>")
            assert (await conn.qtm_version()).startswith(b"QTM Version")
            conn.disconnect()
        finally:
            await server.stop()

    run(scenario)


def _recv_packet(sock: socket.socket) -> tuple[int, bytes]:
    header = b""
    while len(header) < 8:
        header += sock.recv(8 - len(header))
    size, kind = struct.unpack("<II", header)
    payload = b""
    while len(payload) < size - 8:
        payload += sock.recv(size - 8 - len(payload))
    return kind, payload


def test_raw_wire_bytes_and_case_insensitive_commands() -> None:
    """Exact `<II` packets on the wire; CamelCase commands understood; unknown ones an error."""

    async def scenario() -> None:
        server = QtmServer(["x", "y"])
        await server.start()
        try:

            def talk() -> list[tuple[int, bytes]]:
                with socket.create_connection(("127.0.0.1", server.port), timeout=10) as sock:
                    got = [_recv_packet(sock)]
                    commands = (b"Version 1.19", b"QTMVersion", b"GetParameters 6D", b"Frob 1")
                    for command in commands:
                        sock.sendall(struct.pack("<II", 9 + len(command), 1) + command + b"\0")
                        got.append(_recv_packet(sock))
                    return got

            (greet, version, qtm, xml, unknown) = await asyncio.to_thread(talk)
            assert greet == (1, GREETING.encode() + b"\0")
            assert version == (1, b"Version set to 1.19\0")
            assert qtm[0] == 1 and qtm[1].startswith(b"QTM Version is ")
            assert xml[0] == 2 and xml[1].endswith(b"\0")
            root = ET.fromstring(xml[1][:-1])
            assert root.tag == "QTM_Parameters_Ver_1.19"  # the client's version
            assert unknown == (0, b"Parse error: unknown command 'frob'\0")
            assert event_packet(Event.QTM_SHUTTING_DOWN) == struct.pack("<IIB", 9, 6, 12)
        finally:
            await server.stop()

    run(scenario)


def test_data_packet_layout_matches_the_protocol() -> None:
    """A 6D data packet: `<II`, `<qII`, `<II` type 5, `<ihh`, `<3f9f` per body; qtm-rt parses it."""
    values = [qtm_body_values([0.001, 0.002, 0.003], R_Z90), qtm_body_values(None)]
    raw = data_packet(-7, 42, values, drop_rate=3, out_of_sync_rate=4)
    size, kind = struct.unpack_from("<II", raw)
    assert (size, kind) == (len(raw), 3)
    assert struct.unpack_from("<qII", raw, 8) == (-7, 42, 1)
    c_size, c_type = struct.unpack_from("<II", raw, 24)
    assert (c_type, c_size) == (5, 8 + 8 + 2 * 48)
    assert struct.unpack_from("<ihh", raw, 32) == (2, 3, 4)
    assert struct.unpack_from("<3f", raw, 40) == pytest.approx((1.0, 2.0, 3.0))
    packet = QRTPacket(raw[8:])
    info, bodies = packet.get_6d()
    assert (packet.timestamp, packet.framenumber, info.drop_rate) == (-7, 42, 3)
    assert list(bodies[0][1].matrix) == list(R_Z90.flatten(order="F"))


def test_events_and_shutdown_reach_the_client() -> None:
    """Events reach on_event; `qtm_shutdown` sends "QTM shutting down", then the disconnect."""

    async def scenario() -> None:
        server = QtmServer(["a"])
        await server.start()
        events: list[QRTEvent] = []
        lost: list[Exception | None] = []
        try:
            conn = await connect(server, on_event=events.append, on_disconnect=lost.append)
            server.send_event(Event.CAMERA_SETTINGS_CHANGED)
            server.set_bodies(["a", "b"])  # notifies too
            await until(lambda: len(events) == 2, "two events")
            await server.qtm_shutdown()
            await until(lambda: lost, "the disconnect")
            assert events == [
                QRTEvent.EventCameraSettingsChanged,
                QRTEvent.EventCameraSettingsChanged,
                QRTEvent.EventQTMShuttingDown,
            ]
            assert not conn.has_transport()
        finally:
            await server.stop()

    run(scenario)


def test_not_measuring_answers_the_stream_request_and_sends_nothing() -> None:
    """Not measuring: streamframes answered by NoMoreData, no frames; frames flow after a start."""

    async def scenario() -> None:
        server = QtmServer(["a"])
        await server.start()
        try:
            server.stop_measurement()
            events: list[QRTEvent] = []
            conn = await connect(server, on_event=events.append)
            packets: list[QRTPacket] = []
            assert await conn.stream_frames(components=["6d"], on_packet=packets.append) == b"Ok"
            assert server.publish([BodyPose("a", [0, 0, 0])]) == 0
            await asyncio.sleep(0.1)
            assert packets == []
            server.start_measurement()
            server.publish([BodyPose("a", [0, 0, 0])])
            await until(lambda: packets, "a frame after the capture started")
            assert events == [QRTEvent.EventCaptureStarted]
            conn.disconnect()
        finally:
            await server.stop()

    run(scenario)


def test_restart_on_the_same_port_and_dropped_connections() -> None:
    """stop() frees the port, start() takes it again; drop_connections aborts, keeps listening."""

    async def scenario() -> None:
        server = QtmServer(["a"])
        port = await server.start()
        try:
            lost: list[Exception | None] = []
            await connect(server, on_disconnect=lost.append)
            await server.stop()
            await until(lambda: lost, "the disconnect at stop")
            assert await qtm_rt.connect("127.0.0.1", port=port, timeout=1) is None
            assert await server.start() == port
            lost.clear()
            await connect(server, on_disconnect=lost.append)
            await until(lambda: server.clients == 1, "the client")
            server.drop_connections()
            await until(lambda: lost, "the aborted connection")
            again = await connect(server)  # still listening
            assert (await again.qtm_version()).startswith(b"QTM")
            again.disconnect()
        finally:
            await server.stop()

    run(scenario)


def test_frame_source_polled_at_rate_and_threadsafe_publish() -> None:
    """A frame source is polled at no more than rate_hz; publish_threadsafe works from a thread."""

    async def scenario() -> None:
        calls = 0

        def source() -> list[BodyPose] | None:
            nonlocal calls
            calls += 1
            return None if calls % 2 else [BodyPose("a", [0.0, 0.0, -0.001 * calls])]

        server = QtmServer(["a"], frame_source=source, rate_hz=100.0)
        await server.start()
        try:
            conn = await connect(server)
            packets: list[QRTPacket] = []
            await conn.stream_frames(components=["6d"], on_packet=packets.append)
            t0, n0 = asyncio.get_running_loop().time(), len(packets)
            await asyncio.sleep(1.0)
            elapsed = asyncio.get_running_loop().time() - t0
            rate = (len(packets) - n0) / elapsed
            # Half of 100 Hz (every other call is None), never faster; a loaded machine may
            # run it slower.
            assert len(packets) - n0 >= 5 and rate <= 55, rate
            await server.stop()
            await server.start()
            conn = await connect(server)
            packets.clear()
            streaming = asyncio.ensure_future(
                conn.stream_frames(components=["6d"], on_packet=packets.append)
            )
            await until(lambda: server.streaming_clients, "the stream request")
            server.frame_source = None
            thread = threading.Thread(
                target=server.publish_threadsafe, args=([BodyPose("a", [1.0, 2.0, 3.0])],)
            )
            thread.start()
            thread.join()
            await streaming
            await until(lambda: any(p.get_6d()[1][0][0].x == 1000.0 for p in packets), "the frame")
            conn.disconnect()
        finally:
            await server.stop()

    run(scenario)


def test_event_enum_matches_qtm_rt() -> None:
    """The emulator's event numbers are qtm-rt's."""
    for event in Event:
        name = "Event" + "".join(w.capitalize() for w in event.name.split("_"))
        name = name.replace("Qtm", "QTM").replace("RtFromFile", "RTfromFile")
        assert QRTEvent[name].value == event.value
