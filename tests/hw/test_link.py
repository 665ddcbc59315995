"""Link and BridgeLink over real Zenoh sessions on loopback (peer, no multicast)."""

import asyncio
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
import zenoh
from sopra_test_support import WakeCountingLoop

from hw.keys import Keys
from hw.link import POLL_GRACE_NS, BridgeLink, Link, LinkError
from hw.messages import (
    MessageError,
    MocapBody,
    MocapFrame,
    TelemetryEvent,
    TelemetryState,
    ValveCommand,
    ValveState,
    decode_telemetry_event,
    decode_telemetry_state,
    encode,
)
from hw.session import ZenohSettings, open_session

N = 8
KEYS = Keys()
Closer = Callable[[BridgeLink | Link | zenoh.Session], None]


@pytest.fixture
def endpoint() -> str:
    """A loopback TCP endpoint on a port that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


@pytest.fixture
def closing() -> Iterator[Closer]:
    """Register links and sessions; they are closed (in reverse order) after the test."""
    opened: list[BridgeLink | Link | zenoh.Session] = []
    yield opened.append
    for thing in reversed(opened):
        thing.close()


def payload(sample: zenoh.Sample) -> bytes:
    return sample.payload.to_bytes()


def port_of(endpoint: str) -> int:
    return int(endpoint.rsplit(":", 1)[1])


def cmd(seq: int) -> ValveCommand:
    p = [1e4 * seq] * N
    return ValveCommand(seq=seq, t_ns=time.monotonic_ns(), pressure_pa=p, gripper_closed=True)


def frame(seq: int, mount_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> MocapFrame:
    """A capture of the mount at `mount_m` (unturned) and the tip 0.5 m below it."""
    x, y, z = mount_m
    mount = MocapBody(name="mount", position_m=[x, y, z], wxyz=[1.0, 0, 0, 0], valid=True)
    p_tip = [x, y + 0.01 * seq, z - 0.5]
    tip = MocapBody(name="tip", position_m=p_tip, wxyz=[1.0, 0, 0, 0], valid=True)
    return MocapFrame(seq=seq, t_ns=time.monotonic_ns(), bodies=[mount, tip])


def telemetry(t_ns: int) -> TelemetryState:
    return TelemetryState(
        t_ns=t_ns,
        q=[0.0] * 5,
        q_dot=[0.0] * 5,
        tip_position_m=[0.0, 0.0, -0.5],
        target_position_m=[0.0, 0.0, -0.5],
        tip_error_m=0.0,
        pressure_pa=[0.0] * N,
        mode="running",
    )


async def wait_for(pred: Callable[[], bool], what: str, timeout_s: float = 3.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.005)


async def publish_until(
    publish: Callable[[int], None], pred: Callable[[], bool], what: str, timeout_s: float = 3.0
) -> int:
    """Publish with seq 0, 1, … every 10 ms (routes take a moment to form) until pred holds."""
    deadline = time.monotonic() + timeout_s
    seq = 0
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        publish(seq)
        seq += 1
        await asyncio.sleep(0.01)
    return seq


def start_pair(
    endpoint: str, closing: Closer, **link_kwargs: object
) -> tuple[Link, BridgeLink, list[tuple[ValveCommand, int, int]]]:
    """A started Link listening on endpoint (on the running loop) and a BridgeLink connecting."""
    link = Link(ZenohSettings.server(endpoint), KEYS, N, asyncio.get_running_loop(), **link_kwargs)  # type: ignore[arg-type]
    closing(link)
    link.start()
    commands: list[tuple[ValveCommand, int, int]] = []
    bridge = BridgeLink(
        ZenohSettings.bridge(endpoint),
        KEYS,
        N,
        lambda c, arrival_ns: commands.append((c, arrival_ns, threading.get_ident())),
    )
    closing(bridge)
    bridge.start()
    return link, bridge, commands


def test_valve_command_reaches_bridge(endpoint: str, closing: Closer) -> None:
    """A command published by the Link arrives intact at the BridgeLink's callback."""

    async def main() -> None:
        link, bridge, commands = start_pair(endpoint, closing)
        sent: dict[int, ValveCommand] = {}

        def publish(seq: int) -> None:
            sent[seq] = cmd(seq)
            link.publish_valve_command(sent[seq])

        await publish_until(publish, lambda: bool(commands), "a valve command at the bridge")
        got, arrival_ns, thread = commands[0]
        assert got == sent[got.seq]
        assert 0 < arrival_ns <= time.monotonic_ns()
        assert thread != threading.get_ident()  # no loop given: on a Zenoh thread
        assert bridge.latest_command is not None and bridge.stats.received >= 1

    asyncio.run(main())


def test_latest_mocap_is_in_the_mount_frame(endpoint: str, closing: Closer) -> None:
    """A capture with the mount 2 m off the origin: on_mocap gets it as sent, `latest_mocap`
    holds it relative to the mount (the recorder keeps the wire's frame, the loop the mount's)."""

    async def main() -> None:
        delivered: list[MocapFrame] = []
        link, bridge, _ = start_pair(endpoint, closing, on_mocap=lambda f, _a: delivered.append(f))
        await publish_until(
            lambda seq: bridge.publish_mocap_frame(frame(seq, mount_m=(2.0, -1.0, 1.5))),
            lambda: bool(delivered),
            "a mocap frame at the link",
        )
        assert delivered[0].bodies[0].position_m == [2.0, -1.0, 1.5]
        latest = link.latest_mocap
        assert latest is not None
        mount, tip = latest[0].bodies
        assert mount.position_m == [0.0, 0.0, 0.0]
        assert tip.position_m == pytest.approx([0.0, 0.01 * latest[0].seq, -0.5], abs=1e-12)

    asyncio.run(main())


def test_mocap_frame_is_delivered_on_the_loop_thread(endpoint: str, closing: Closer) -> None:
    """A frame from the bridge reaches the Link's loop thread, with its arrival time."""

    async def main() -> None:
        loop_thread = threading.get_ident()
        delivered: list[tuple[MocapFrame, int, int]] = []
        link, bridge, _ = start_pair(
            endpoint,
            closing,
            on_mocap=lambda f, a: delivered.append((f, a, threading.get_ident())),
        )
        assert link.latest_mocap is None and link.mocap_age_s() is None
        sent: dict[int, MocapFrame] = {}

        def publish(seq: int) -> None:
            sent[seq] = frame(seq)
            bridge.publish_mocap_frame(sent[seq])

        t0 = time.monotonic_ns()
        await publish_until(publish, lambda: bool(delivered), "a mocap frame at the link")
        got, arrival_ns, thread = delivered[0]
        assert thread == loop_thread
        assert got == sent[got.seq]
        assert t0 <= arrival_ns <= time.monotonic_ns()
        latest = link.latest_mocap
        assert latest is not None and latest[0] == delivered[-1][0]  # the mount at the origin
        age = link.mocap_age_s()
        assert age is not None and 0 <= age < 1.0
        assert link.stats.received == len(delivered) and link.stats.malformed == 0

    asyncio.run(main())


def test_valve_state_is_delivered_on_the_loop_thread(endpoint: str, closing: Closer) -> None:
    """Measured valve state from the bridge reaches the Link's loop thread."""

    async def main() -> None:
        loop_thread = threading.get_ident()
        threads: list[int] = []
        link, bridge, _ = start_pair(
            endpoint, closing, on_valve_state=lambda s, a: threads.append(threading.get_ident())
        )

        def publish(seq: int) -> None:
            state = ValveState(seq=seq, t_ns=1, pressure_pa=[2e4] * N, fault="vented")
            bridge.publish_valve_state(state)

        await publish_until(publish, lambda: bool(threads), "a valve state at the link")
        assert set(threads) == {loop_thread}
        latest = link.latest_valve_state
        assert latest is not None and latest[0].fault == "vented"

    asyncio.run(main())


def test_a_polling_owner_takes_messages_at_its_poll_and_none_wakes_its_loop(
    endpoint: str, closing: Closer
) -> None:
    """The control loop polls every tick: frames then wait for its poll, in order, on its
    thread, and wake nothing. Once nobody has polled for `POLL_GRACE_NS`, each frame wakes
    the loop again and is delivered without a poll."""

    async def main() -> None:
        loop = asyncio.get_running_loop()
        assert isinstance(loop, WakeCountingLoop)
        delivered: list[tuple[int, int]] = []

        def on_mocap(f: MocapFrame, _arrival_ns: int) -> None:
            delivered.append((f.seq, threading.get_ident()))

        link, bridge, _ = start_pair(endpoint, closing, on_mocap=on_mocap)
        await publish_until(
            lambda seq: bridge.publish_mocap_frame(frame(seq)), lambda: bool(delivered), "a frame"
        )

        async def burst(first: int) -> list[int]:
            """100 frames 2 ms apart; the seqs of them delivered within 0.2 s of the last."""
            n0 = len(delivered)
            for seq in range(first, first + 100):
                bridge.publish_mocap_frame(frame(seq))
                await asyncio.sleep(0.002)
            await asyncio.sleep(0.2)
            return [s for s, _ in delivered[n0:] if s >= first]

        async def poll_every_tick() -> None:
            while True:
                link.poll()
                await asyncio.sleep(0.005)

        poller = asyncio.create_task(poll_every_tick())
        await asyncio.sleep(0.05)
        woken = len(loop.wakes)
        got = await burst(1000)
        polled_wakes = len(loop.wakes) - woken
        poller.cancel()
        await asyncio.sleep(2 * POLL_GRACE_NS * 1e-9)
        woken = len(loop.wakes)
        got_unpolled = await burst(2000)
        unpolled_wakes = len(loop.wakes) - woken

        assert len(got) >= 50 and got == sorted(got)  # DROP congestion control may lose some
        assert {t for _, t in delivered} == {threading.get_ident()}
        # a poll more than the grace late (a loaded machine) lets a few frames wake the loop
        assert polled_wakes < len(got) // 2, (polled_wakes, len(got))
        assert len(got_unpolled) >= 50 and got_unpolled == sorted(got_unpolled)
        assert unpolled_wakes >= len(got_unpolled)

    with asyncio.Runner(loop_factory=WakeCountingLoop) as runner:
        runner.run(main())


def test_malformed_payloads_are_counted_dropped_and_the_link_keeps_working(
    endpoint: str, closing: Closer
) -> None:
    """Raw garbage on the Link's subscribed keys is counted per key, never delivered, not fatal."""

    async def main() -> None:
        link, bridge, _ = start_pair(endpoint, closing)
        raw = open_session(ZenohSettings.bridge(endpoint))
        closing(raw)
        bad_state = encode(ValveState(seq=1, t_ns=1, pressure_pa=[1.0] * (N - 1)))

        def publish_garbage(_: int) -> None:
            raw.put(KEYS.mocap_frame, b"\x00not json")
            raw.put(KEYS.valves_state, bad_state)

        await publish_until(
            publish_garbage,
            lambda: (
                link.malformed.count(KEYS.mocap_frame) > 0
                and link.malformed.count(KEYS.valves_state) > 0
            ),
            "malformed messages to be counted",
        )
        assert link.latest_mocap is None and link.latest_valve_state is None
        assert link.stats.malformed >= 2 and link.stats.received == 0
        await publish_until(
            lambda seq: bridge.publish_mocap_frame(frame(seq)),
            lambda: link.latest_mocap is not None,
            "a good frame after the garbage",
        )

    asyncio.run(main())


def test_bridge_drops_malformed_commands_and_keeps_working(endpoint: str, closing: Closer) -> None:
    """A NaN command never reaches the bridge's callback; the next good one does, on its loop."""

    async def main() -> None:
        # Peers do not forward for each other, so the raw sender is the bridge's own peer.
        raw = open_session(ZenohSettings.server(endpoint))
        closing(raw)
        commands: list[tuple[ValveCommand, int]] = []
        bridge = BridgeLink(
            ZenohSettings.bridge(endpoint),
            KEYS,
            N,
            lambda c, _: commands.append((c, threading.get_ident())),
            loop=asyncio.get_running_loop(),
        )
        closing(bridge)
        bridge.start()
        nan_cmd = b'{"seq": 1, "t_ns": 1, "pressure_pa": [NaN], "gripper_closed": true}'
        await publish_until(
            lambda _: raw.put(KEYS.valves_cmd, nan_cmd),
            lambda: bridge.malformed.count(KEYS.valves_cmd) > 0,
            "the NaN command to be counted",
        )
        assert not commands and bridge.latest_command is None
        await publish_until(
            lambda seq: raw.put(KEYS.valves_cmd, encode(cmd(seq))),
            lambda: bool(commands),
            "a good command after the garbage",
        )
        assert bridge.stats.malformed >= 1 and bridge.stats.received >= 1
        assert commands[0][1] == threading.get_ident()  # loop given: on the loop thread

    asyncio.run(main())


def test_valves_alive_follows_the_bridge_token(endpoint: str, closing: Closer) -> None:
    """valves_alive turns True when the bridge declares its token and False when it closes;
    valves_alive_since_ns is when the loop saw it appear (None while none is up)."""

    async def main() -> None:
        loop_thread = threading.get_ident()
        changes: list[tuple[str, bool, int]] = []
        link = Link(
            ZenohSettings.server(endpoint),
            KEYS,
            N,
            asyncio.get_running_loop(),
            on_alive=lambda name, alive: changes.append((name, alive, threading.get_ident())),
        )
        closing(link)
        link.start()
        assert not link.valves_alive and not link.mocap_alive
        assert link.valves_alive_since_ns is None
        before_ns = time.monotonic_ns()
        bridge = BridgeLink(ZenohSettings.bridge(endpoint), KEYS, N, mocap=False)
        closing(bridge)
        bridge.start()
        await wait_for(lambda: link.valves_alive, "valves_alive")
        since_ns = link.valves_alive_since_ns
        assert since_ns is not None and before_ns < since_ns <= time.monotonic_ns()
        assert not link.mocap_alive
        bridge.close()
        await wait_for(lambda: not link.valves_alive, "valves_alive to drop")
        assert link.valves_alive_since_ns is None
        assert changes == [("valves", True, loop_thread), ("valves", False, loop_thread)]

    asyncio.run(main())


def test_liveliness_history_reports_a_bridge_that_was_there_first(
    endpoint: str, closing: Closer
) -> None:
    """A Link that joins after the bridge still sees both tokens (liveliness history)."""

    async def main() -> None:
        bridge = BridgeLink(ZenohSettings(listen=(endpoint,)), KEYS, N)
        closing(bridge)
        bridge.start()
        link = Link(ZenohSettings.bridge(endpoint), KEYS, N, asyncio.get_running_loop())
        closing(link)
        link.start()
        await wait_for(lambda: link.valves_alive and link.mocap_alive, "both bridges alive")

    asyncio.run(main())


def test_port_is_free_after_close_and_bridge_reconnects(endpoint: str, closing: Closer) -> None:
    """After Link.close() nothing holds its port; a new Link takes it and the bridge returns."""

    async def main() -> None:
        link, _, _ = start_pair(endpoint, closing)
        await wait_for(lambda: link.valves_alive, "bridge connected")
        link.close()
        assert not link.is_open
        with socket.socket() as s:
            # SO_REUSEADDR as every server (zenoh included) uses: the closed connection may
            # linger in TIME_WAIT, but no listener or live connection may hold the port.
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(("127.0.0.1", port_of(endpoint)))
            s.listen()
        again = Link(ZenohSettings.server(endpoint), KEYS, N, asyncio.get_running_loop())
        closing(again)
        again.start()
        await wait_for(lambda: again.valves_alive, "the bridge to reconnect", timeout_s=4.0)

    asyncio.run(main())


def test_port_is_bindable_after_close_without_peers(endpoint: str) -> None:
    """A Link that had no peer releases its listen port completely on close."""

    async def main() -> None:
        with Link(ZenohSettings.server(endpoint), KEYS, N, asyncio.get_running_loop()) as link:
            assert link.is_open
        with socket.socket() as s:
            s.bind(("127.0.0.1", port_of(endpoint)))

    asyncio.run(main())


def test_telemetry_and_events_reach_a_monitor(endpoint: str, closing: Closer) -> None:
    """A plain Zenoh subscriber decodes the Link's telemetry state and events."""

    async def main() -> None:
        link, _, _ = start_pair(endpoint, closing)
        monitor = open_session(ZenohSettings.bridge(endpoint))
        closing(monitor)
        states: list[bytes] = []
        events: list[bytes] = []
        monitor.declare_subscriber(KEYS.telemetry_state, lambda s: states.append(payload(s)))
        monitor.declare_subscriber(KEYS.telemetry_events, lambda s: events.append(payload(s)))
        await publish_until(
            lambda t: link.publish_telemetry(telemetry(t)), lambda: bool(states), "telemetry"
        )
        got = decode_telemetry_state(states[0], N)
        assert got == telemetry(got.t_ns)
        event = TelemetryEvent(t_ns=5, kind="mode", detail="safe → running", data={"from": "safe"})
        await publish_until(lambda _: link.publish_event(event), lambda: bool(events), "an event")
        assert decode_telemetry_event(events[0]) == event

    asyncio.run(main())


def test_invalid_publishes_and_lifecycle_errors(endpoint: str) -> None:
    """Bad messages never leave; using a link before start or after close raises LinkError."""

    async def main() -> None:
        link = Link(ZenohSettings.server(endpoint), KEYS, N, asyncio.get_running_loop())
        with pytest.raises(LinkError, match=r"not started|does not publish"):
            link.publish_valve_command(cmd(1))
        link.start()
        with pytest.raises(LinkError, match="once"):
            link.start()
        nan_cmd = ValveCommand(seq=1, t_ns=1, pressure_pa=[float("nan")] * N, gripper_closed=False)
        with pytest.raises(MessageError, match="pressure_pa"):
            link.publish_valve_command(nan_cmd)
        short = ValveCommand(seq=1, t_ns=1, pressure_pa=[0.0] * (N - 2), gripper_closed=False)
        with pytest.raises(MessageError, match="expected 8 values"):
            link.publish_valve_command(short)
        link.publish_valve_command(cmd(1))
        link.close()
        link.close()
        with pytest.raises(LinkError):
            link.publish_telemetry(telemetry(1))
        with pytest.raises(LinkError, match="once"):
            link.start()
        with pytest.raises(ValueError, match="n_channels"):
            Link(ZenohSettings.server(endpoint), KEYS, 0, asyncio.get_running_loop())

    asyncio.run(main())


def test_messages_after_the_loop_closed_are_dropped_not_raised(
    endpoint: str, closing: Closer
) -> None:
    """If the event loop is gone, arriving frames are counted as dropped and nothing breaks."""
    loop = asyncio.new_event_loop()
    link = Link(ZenohSettings.server(endpoint), KEYS, N, loop)
    closing(link)
    link.start()
    loop.close()
    bridge = BridgeLink(ZenohSettings.bridge(endpoint), KEYS, N)
    closing(bridge)
    bridge.start()
    deadline = time.monotonic() + 3.0
    seq = 0
    while link.stats.dropped == 0:
        assert time.monotonic() < deadline, "no frame was dropped"
        bridge.publish_mocap_frame(frame(seq))
        seq += 1
        time.sleep(0.01)
    assert link.stats.received == 0 and link.latest_mocap is None
    assert not link._inbox  # nothing is kept for a loop that will never drain it


def test_a_failing_callback_is_reported_and_later_messages_still_come(
    endpoint: str, closing: Closer
) -> None:
    """An exception in on_mocap reaches the loop's exception handler (as a failed asyncio
    callback would), and the messages after it are still delivered, polled or not."""

    async def main() -> None:
        reported: list[dict[str, Any]] = []
        asyncio.get_running_loop().set_exception_handler(lambda _l, ctx: reported.append(ctx))
        seqs: list[int] = []

        def on_mocap(f: MocapFrame, _arrival_ns: int) -> None:
            seqs.append(f.seq)
            if len(seqs) == 1:
                raise ValueError("a bug in a callback")

        link, bridge, _ = start_pair(endpoint, closing, on_mocap=on_mocap)
        await publish_until(
            lambda seq: bridge.publish_mocap_frame(frame(seq)), lambda: len(seqs) >= 3, "frames"
        )
        link.poll()
        n = len(seqs)
        await publish_until(
            lambda seq: bridge.publish_mocap_frame(frame(seq)),
            lambda: link.poll() or len(seqs) >= n + 3,
            "frames while polled",
        )
        assert len(reported) == 1 and isinstance(reported[0]["exception"], ValueError)
        assert link.latest_mocap is not None and link.latest_mocap[0].seq == seqs[-1]

    asyncio.run(main())


def test_close_while_frames_stream_in_returns_promptly(endpoint: str, closing: Closer) -> None:
    """Closing the Link under a flood of frames neither hangs nor raises."""

    async def main() -> None:
        link, bridge, _ = start_pair(endpoint, closing)
        await publish_until(
            lambda seq: bridge.publish_mocap_frame(frame(seq)),
            lambda: link.latest_mocap is not None,
            "the stream to flow",
        )
        stop = threading.Event()

        def flood() -> None:
            seq = 0
            while not stop.is_set():
                bridge.publish_mocap_frame(frame(seq))
                seq += 1

        flooder = threading.Thread(target=flood, daemon=True)
        flooder.start()
        await asyncio.sleep(0.1)
        t0 = time.monotonic()
        link.close()
        assert time.monotonic() - t0 < 1.0
        stop.set()
        await asyncio.to_thread(flooder.join, 2.0)
        assert not flooder.is_alive()

    asyncio.run(main())


def test_robots_do_not_cross_talk(endpoint: str, closing: Closer) -> None:
    """A bridge of robot arm1 is invisible to the Link of robot arm0."""

    async def main() -> None:
        link = Link(ZenohSettings.server(endpoint), KEYS, N, asyncio.get_running_loop())
        closing(link)
        link.start()
        other = BridgeLink(ZenohSettings.bridge(endpoint), Keys("arm1"), N)
        closing(other)
        other.start()
        for seq in range(30):
            other.publish_mocap_frame(frame(seq))
            await asyncio.sleep(0.01)
        assert not link.valves_alive and link.latest_mocap is None

    asyncio.run(main())


def test_robots_follow_the_servers_liveliness_and_never_wait_for_an_answer(
    endpoint: str, closing: Closer, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`Link.robots()` lists every server whose token is up, with its `info` once it
    answered. A server slow to answer is listed without it and the call does not wait for
    it; one that has not answered in `INFO_TIMEOUT_S` is asked again; a token of an unusable
    robot id is not listed; a server that closes leaves the list."""
    monkeypatch.setattr("hw.link.INFO_TIMEOUT_S", 2.0)
    answer_after_s = 1.0

    async def until(cond: Callable[[], bool], what: str) -> None:
        deadline = time.monotonic() + 30
        while not cond():
            assert time.monotonic() < deadline, what
            await asyncio.sleep(0.05)

    async def main() -> None:
        loop = asyncio.get_running_loop()
        link = Link(ZenohSettings.server(endpoint), KEYS, N, loop, info={"api_port": 8000})
        closing(link)
        link.start()
        other = Link(ZenohSettings.bridge(endpoint), Keys("arm1"), N, loop, info={"api_port": 8001})
        closing(other)
        other.start()
        await until(
            lambda: link.robots() == {KEYS.robot: {"api_port": 8000}, "arm1": {"api_port": 8001}},
            f"both servers with their info: {link.robots()}",
        )

        def answer(query: zenoh.Query) -> None:  # a server that takes a while
            time.sleep(answer_after_s)
            query.reply(Keys("slow").info, b'{"api_port": 8002}')

        slow = open_session(ZenohSettings.bridge(endpoint))
        closing(slow)
        kept = [slow.declare_queryable(Keys("slow").info, answer)]  # undeclared when dropped
        kept.append(slow.liveliness().declare_token(Keys("slow").alive_server))
        await until(lambda: "slow" in link.robots(), "the slow server's token")
        t0 = time.monotonic()
        assert link.robots()["slow"] == {}
        assert time.monotonic() - t0 < answer_after_s  # the call did not wait for the answer
        await until(lambda: link.robots()["slow"] == {"api_port": 8002}, "the slow answer")

        # A server that answers nothing at first, then answers: it is asked again. Before
        # it, a token whose robot id no server could use (a space): never listed.
        mute = open_session(ZenohSettings.bridge(endpoint))
        closing(mute)
        kept.append(mute.liveliness().declare_token("sopra/bad id/alive/server"))
        kept.append(mute.liveliness().declare_token(Keys("mute").alive_server))
        await until(lambda: "mute" in link.robots(), "the mute server's token")
        assert "bad id" not in link.robots()
        reply = b'{"api_port": 8003}'
        kept.append(mute.declare_queryable(Keys("mute").info, lambda q: q.reply(q.key_expr, reply)))
        await until(lambda: link.robots()["mute"] == {"api_port": 8003}, "asked again")

        other.close()
        await until(lambda: "arm1" not in link.robots(), "arm1 leaves when it closes")
        mute.close()
        slow.close()
        await until(lambda: set(link.robots()) == {KEYS.robot}, "only this server is left")

    asyncio.run(main())
