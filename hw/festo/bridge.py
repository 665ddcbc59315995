"""`sopra bridge festo`: the Festo valve terminal behind the valve bridge's Zenoh protocol
(the same keys as `sopra bridge sim`). Register map and facts: docs/hardware.md.

Each tick (`rate_hz`): one FC16 of all `n_valves` setpoints [mbar], one FC03 of the inputs,
then `valves/state` (measured Pa per channel, the seq of the last command written, `fault`,
the regulators' `diagnostic` registers). Safety at this end of the wire:
- every channel is clamped to [0, its limit in the robot description] and rounded to integer
  mbar; valves no channel uses get 0;
- no valid command for `watchdog_s`: zeros and a fault; SIGTERM/SIGINT/return: zeros written
  before it leaves;
- terminal lost (connection refused or dropped, or two answers missing in a row): a fault, the
  `alive/valves` token withdrawn, reconnection with back-off 0.1 s doubling to 2 s; after a
  (re)connection zeros until a command arrives that was received after it;
- a Modbus exception answer (e.g. code 2 from a wrong map): one line naming the function code
  and the wire address, zeros tried, exit code 2.

At start-up it behaves as after a loss: it keeps trying to reach the terminal (fault on
`valves/state`, no token, a log line per outage and every 10 s), so it may start before the
terminal is powered and shows up once it answers. A dry run instead connects once, reads,
prints the map and the actual pressures, writes nothing; it exits 1 if it cannot connect.
"""

from __future__ import annotations

import asyncio
import logging
import signal
import sys
import time
from typing import Final, NamedTuple, TextIO

import msgspec
import zenoh

from control.description import RobotDescription, load_description
from hw.festo.config import NO_GRIPPER, FestoConfigError, FestoSettings
from hw.festo.terminal import (
    MAP_EXCEPTIONS,
    PA_PER_MBAR,
    FestoCycle,
    Readback,
    TerminalError,
    TerminalRefusedError,
    decode_inputs,
    limits_mbar,
    setpoint_registers,
)
from hw.keys import Keys
from hw.link import BridgeLink
from hw.messages import ValveState, decode_valve_command
from hw.session import SessionError, ZenohSettings

_log = logging.getLogger(__name__)
WATCHDOG_FAULT: Final = "command timeout: vented"
NO_COMMAND_FAULT: Final = "no command since the terminal (re)connected: vented"
BACKOFF_MIN_S: Final = 0.1
BACKOFF_MAX_S: Final = 2.0
DEAD_AFTER_MISSES: Final = 2
"""Answers missing in a row that declare the terminal lost (a lost connection does at once)."""
RETRY_LOG_INTERVAL_S: Final = 10.0
EXIT_OK: Final = 0
EXIT_FAILURE: Final = 1
EXIT_MAP: Final = 2
"""Exit code of a map the terminal refuses or one that does not fit the description."""


def channel_names(description: RobotDescription) -> list[str]:
    """Channel names in channel order: segment chambers, then piston and PAM."""
    names = [f"seg{i + 1} chamber {k}" for i in range(description.n_segments) for k in (1, 2, 3)]
    return [*names, "piston", "PAM"]


class TickStats(NamedTuple):
    """Counters of the bridge's loop."""

    ticks: int
    """Ticks run."""
    late: int
    """Ticks whose work ran past the next tick's start (those skipped are not run late)."""
    skipped: int
    """Ticks skipped after late ones."""
    exchanges: int
    """FC16 + FC03 pairs answered."""
    misses: int
    """Exchanges that failed (no answer, connection lost)."""
    connects: int
    """Connections opened to the terminal."""


class ValveLink(BridgeLink):
    """The valve role of `BridgeLink` with its `alive/valves` token under the bridge's control:
    declared only while the terminal answers."""

    def __init__(self, settings: ZenohSettings, keys: Keys, n_channels: int) -> None:
        super().__init__(settings, keys, n_channels, valves=True, mocap=False)
        self._token_entity: zenoh.LivelinessToken | None = None

    def _declare(self) -> None:
        k, n = self.keys, self.n_channels
        self._subscribe(k.valves_cmd, lambda b: decode_valve_command(b, n), self._got_command)
        self._publisher(k.valves_state, zenoh.Priority.INTERACTIVE_HIGH, express=True)

    @property
    def alive(self) -> bool:
        """True while the token is declared."""
        return self._token_entity is not None

    def set_alive(self, alive: bool) -> None:
        """Declare or withdraw the `alive/valves` token (no-op if already so)."""
        if alive and self._token_entity is None:
            self._token_entity = (
                self._require_session().liveliness().declare_token(self.keys.alive_valves)
            )
        elif not alive and self._token_entity is not None:
            token, self._token_entity = self._token_entity, None
            try:
                token.undeclare()
            except zenoh.ZError as exc:
                _log.debug("token undeclare failed: %s", exc)

    def close(self) -> None:
        if self.is_open:
            self.set_alive(False)
        super().close()


class FestoBridge:
    """The bridge's loop: commands in, registers out, state back. `run(stop)` returns the
    exit code (0 after `stop`, 2 when the terminal refuses the map, 1 on other failures)."""

    def __init__(
        self,
        settings: FestoSettings,
        description: RobotDescription,
        zenoh_settings: ZenohSettings,
        keys: Keys,
    ) -> None:
        n = description.n_channels
        if len(settings.channel_valves) != n:
            raise FestoConfigError(
                f"bridge.festo.channel_valves: need {n} valves, one per channel "
                f"({', '.join(channel_names(description))}), got {len(settings.channel_valves)}"
            )
        self.settings = settings
        self.description = description
        self.limit_mbar = limits_mbar(description.pressure_limits_pa)
        self.gripper_mbar = min(
            settings.gripper_closed_mbar, limits_mbar([description.gripper.pressure_limit_pa])[0]
        )
        self.link = ValveLink(zenoh_settings, keys, n)
        self.cycle = FestoCycle(settings)
        self.zeros = [0] * settings.n_valves
        self.applied_seq = 0
        self.readback: Readback | None = None
        self._command_fault: str | None = NO_COMMAND_FAULT
        self._terminal_fault: str | None = None
        self._connected_ns: int | None = None  # monotonic; None while the terminal is down
        self._misses_in_row = 0
        self._backoff_s = 0.0
        self._next_attempt = 0.0
        self._last_retry_log = -float("inf")
        self._stats = dict.fromkeys(TickStats._fields, 0)

    @property
    def stats(self) -> TickStats:
        return TickStats(**self._stats)

    @property
    def fault(self) -> str | None:
        """What `valves/state` reports: the terminal's trouble first, then the watchdog's."""
        return self._terminal_fault or self._command_fault

    # --- decisions ----------------------------------------------------------------------
    def registers_now(self, now_ns: int) -> tuple[list[int], int | None]:
        """Registers to write at `now_ns` (monotonic) and the seq they apply (None: zeros for
        safety — no command since the connection, or the newest one older than the watchdog)."""
        latest = self.link.latest_command
        connected_ns = self._connected_ns
        if latest is None or connected_ns is None or latest[1] < connected_ns:
            self._command_fault = NO_COMMAND_FAULT
            return self.zeros, None
        cmd, arrival_ns = latest
        if now_ns - arrival_ns > self.settings.watchdog_s * 1e9:
            if self._command_fault != WATCHDOG_FAULT:
                _log.warning(
                    "no valid command for %.0f ms: zeros to every valve",
                    (now_ns - arrival_ns) * 1e-6,
                )
            self._command_fault = WATCHDOG_FAULT
            return self.zeros, None
        if self._command_fault == WATCHDOG_FAULT:
            _log.info("valid command seq %d: resuming", cmd.seq)
        self._command_fault = None
        gripper = self.gripper_mbar if cmd.gripper_closed else 0
        return setpoint_registers(self.settings, cmd.pressure_pa, self.limit_mbar, gripper), cmd.seq

    # --- the terminal's connection ------------------------------------------------------
    async def _try_connect(self, now: float) -> None:
        s = self.settings
        try:
            await self.cycle.connect()
        except TerminalError as exc:
            self._backoff_s = min(max(2 * self._backoff_s, BACKOFF_MIN_S), BACKOFF_MAX_S)
            self._next_attempt = time.monotonic() + self._backoff_s
            self._terminal_fault = f"Festo terminal unreachable: {exc}; retrying"
            if now - self._last_retry_log >= RETRY_LOG_INTERVAL_S:
                self._last_retry_log = now
                _log.warning("%s; retrying (back-off up to %g s)", exc, BACKOFF_MAX_S)
            return
        self._stats["connects"] += 1
        self._connected_ns = time.monotonic_ns()
        self._misses_in_row = 0
        _log.info("connected to the Festo terminal at %s:%d", s.host, s.port)

    def _lost(self, exc: TerminalError) -> None:
        self.cycle.close()
        self.link.set_alive(False)
        self._connected_ns = None
        self._backoff_s = BACKOFF_MIN_S
        self._next_attempt = time.monotonic() + self._backoff_s
        self._last_retry_log = time.monotonic()
        self._terminal_fault = f"Festo terminal lost: {exc}; reconnecting"
        self.readback = None  # no pressures reported that the terminal no longer stands for
        _log.error("%s: alive token withdrawn, reconnecting", exc)

    async def _tick(self) -> int | None:
        """One tick; an exit code if the bridge must stop."""
        now = time.monotonic()
        if self._connected_ns is None and now >= self._next_attempt:
            await self._try_connect(now)
        if self._connected_ns is not None:
            registers, seq = self.registers_now(time.monotonic_ns())
            try:
                await self.cycle.write(registers)
                if seq is not None:
                    self.applied_seq = seq
                raw = await self.cycle.read()
            except TerminalRefusedError as exc:
                if exc.exception_code in MAP_EXCEPTIONS:
                    _log.error("%s", exc)
                    return EXIT_MAP
                # Busy, acknowledge, gateway trouble: the map is fine; a missed answer.
                exc = TerminalError(str(exc), lost=False)
                self._stats["misses"] += 1
                self._misses_in_row += 1
                if self._misses_in_row >= DEAD_AFTER_MISSES:
                    self._lost(exc)
                elif self._terminal_fault is None:
                    self._terminal_fault = f"Festo terminal not answering: {exc}"
            except TerminalError as exc:
                self._stats["misses"] += 1
                self._misses_in_row += 1
                if exc.lost or self._misses_in_row >= DEAD_AFTER_MISSES:
                    self._lost(exc)
                elif self._terminal_fault is None:  # an outage's fault stays until an answer
                    self._terminal_fault = f"Festo terminal not answering: {exc}"
            else:
                self._stats["exchanges"] += 1
                self._misses_in_row = 0
                self._terminal_fault = None
                self.readback = decode_inputs(self.settings, raw)
                if not self.link.alive:
                    self.link.set_alive(True)
                    _log.info("terminal answering: alive token declared")
        self._publish()
        return None

    def _publish(self) -> None:
        valves = self.settings.channel_valves
        rb = self.readback
        pressure_pa = [rb.actual_mbar[v] * PA_PER_MBAR if rb else 0.0 for v in valves]
        diagnostic: list[int] | msgspec.UnsetType = msgspec.UNSET
        if rb is not None and rb.diagnostic is not None and self._terminal_fault is None:
            diagnostic = [rb.diagnostic[v] for v in valves]
        self.link.publish_valve_state(
            ValveState(
                seq=self.applied_seq,
                t_ns=time.time_ns(),
                pressure_pa=pressure_pa,
                fault=self.fault,
                diagnostic=diagnostic,
            )
        )

    # --- the loop -----------------------------------------------------------------------
    async def run(self, stop: asyncio.Event) -> int:
        """Serve until `stop` is set, then write zeros; the exit code."""
        try:
            await asyncio.to_thread(self.link.start)
        except SessionError as exc:
            _log.error("%s", exc)
            return EXIT_FAILURE
        try:
            return await self._loop(stop)
        finally:
            await self._vent()
            self.cycle.close()
            self.link.close()

    async def _loop(self, stop: asyncio.Event) -> int:
        period_ns = round(1e9 / self.settings.rate_hz)
        tick_ns = time.monotonic_ns()
        while not stop.is_set():
            if (code := await self._tick()) is not None:
                return code
            self._stats["ticks"] += 1
            # Late ticks are skipped, not run late to catch up (the control loop's rule).
            tick_ns += period_ns
            end_ns = time.monotonic_ns()
            if end_ns > tick_ns:
                skipped = (end_ns - tick_ns) // period_ns
                self._stats["late"] += 1
                self._stats["skipped"] += skipped
                tick_ns += skipped * period_ns
            await asyncio.sleep(max(0, tick_ns - time.monotonic_ns()) * 1e-9)
        return EXIT_OK

    async def _vent(self) -> None:
        """Zeros to every valve before leaving (reconnecting if the link is down)."""
        error: Exception | None = None
        for _attempt in range(3):
            try:
                if not self.cycle.connected:
                    await self.cycle.connect()
                await self.cycle.write(self.zeros)
            except (TerminalError, TerminalRefusedError) as exc:
                error = exc
                if isinstance(exc, TerminalRefusedError):
                    break
                continue
            _log.info("zeros written to all %d valves", self.settings.n_valves)
            return
        _log.error("could not write zeros (%s): the valves may keep their last setpoints", error)


def format_map(
    settings: FestoSettings, description: RobotDescription, readback: Readback | None = None
) -> str:
    """The map as a table: channel → valve → wire registers, limit, and actuals if read."""
    s = settings
    lines = [
        f"Festo terminal {s.host}:{s.port}, unit id {s.unit_id}: FC16 of {s.n_valves} registers "
        f"at wire address {s.out_wire_address}, FC03 of {s.in_count} at {s.in_wire_address}",
        f"{'channel':<16}{'valve':>6}{'setpoint reg':>14}{'actual reg':>12}{'limit mbar':>12}"
        f"{'actual mbar':>13}",
    ]
    rows = list(
        zip(
            channel_names(description),
            s.channel_valves,
            limits_mbar(description.pressure_limits_pa),
            strict=True,
        )
    )
    if s.gripper_valve != NO_GRIPPER:
        gripper_limit = limits_mbar([description.gripper.pressure_limit_pa])[0]
        rows.append(("gripper", s.gripper_valve, min(s.gripper_closed_mbar, gripper_limit)))
    for name, valve, limit in rows:
        actual = f"{readback.actual_mbar[valve]:>13d}" if readback else f"{'-':>13}"
        lines.append(
            f"{name:<16}{valve:>6d}{s.out_wire_address + valve:>14d}"
            f"{s.in_wire_address + valve * s.in_stride:>12d}{limit:>12d}{actual}"
        )
    return "\n".join(lines)


async def dry_run_terminal(
    settings: FestoSettings, description: RobotDescription, out: TextIO | None = None
) -> int:
    """Connect, read once, print the map and the actual pressures; write nothing. Exit code."""
    out = out or sys.stdout
    cycle = FestoCycle(settings)
    try:
        await cycle.connect()
        readback = decode_inputs(settings, await cycle.read())
    except TerminalRefusedError as exc:
        _log.error("%s", exc)
        return EXIT_MAP
    except TerminalError as exc:
        _log.error("%s", exc)
        return EXIT_FAILURE
    finally:
        cycle.close()
    print(format_map(settings, description, readback), file=out, flush=True)
    return EXIT_OK


async def run_bridge(
    settings: FestoSettings,
    zenoh: ZenohSettings,
    keys: Keys,
    *,
    description: RobotDescription | None = None,
    dry_run: bool = False,
    stop: asyncio.Event | None = None,
) -> int:
    """Run the bridge (or a dry run) until `stop` is set; the exit code (0 ok, 2 a map the
    terminal refuses or one that does not fit the description, 1 anything else)."""
    description = description or load_description()
    try:
        bridge = FestoBridge(settings, description, zenoh, keys)
    except FestoConfigError as exc:
        _log.error("%s", exc)
        return EXIT_MAP
    if dry_run:
        return await dry_run_terminal(settings, description)
    return await bridge.run(stop or asyncio.Event())


def run(
    settings: FestoSettings,
    zenoh: ZenohSettings,
    keys: Keys,
    *,
    description: RobotDescription | None = None,
    dry_run: bool = False,
) -> int:
    """`run_bridge` in a fresh event loop; SIGTERM and SIGINT stop it (zeros, then exit 0)."""

    async def main() -> int:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        try:
            return await run_bridge(
                settings, zenoh, keys, description=description, dry_run=dry_run, stop=stop
            )
        finally:
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(sig)

    return asyncio.run(main())
