"""One Modbus TCP connection to the Festo valve terminal and its register map: the write of
all setpoints (FC16) and the read of all inputs (FC03) that make one bridge tick.

Nothing here knows about Zenoh; `hw/festo/bridge.py` drives it. Facts: docs/hardware.md.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Final, NamedTuple

from pymodbus.client import AsyncModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException
from pymodbus.pdu import ModbusPDU

from hw.festo.config import NO_GRIPPER, FestoSettings

_log = logging.getLogger(__name__)
PA_PER_MBAR: Final = 100.0
FC_READ_HOLDING: Final = 3
FC_WRITE_MULTIPLE: Final = 16
_FC_NAMES: Final = {FC_READ_HOLDING: "read holding registers", FC_WRITE_MULTIPLE: "write registers"}
_FC_KEYS: Final = {
    FC_READ_HOLDING: "in_address/in_offset/in_stride/n_valves",
    FC_WRITE_MULTIPLE: "out_address/out_offset/n_valves",
}
EXCEPTION_NAMES: Final = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "device failure",
    5: "acknowledge",
    6: "device busy",
    8: "memory parity error",
    10: "gateway path unavailable",
    11: "gateway target failed to respond",
}


class TerminalError(RuntimeError):
    """The terminal did not answer: no connection, a lost one, or no answer in time.

    lost: the connection is gone (reconnect) rather than one answer missing.
    """

    def __init__(self, message: str, *, lost: bool) -> None:
        super().__init__(message)
        self.lost = lost


MAP_EXCEPTIONS = frozenset({1, 2, 3})
"""Modbus exceptions that mean the map or request is wrong (illegal function, data address,
data value): the bridge stops (exit 2). Others (acknowledge, busy, gateway) are a missed
answer."""


class TerminalRefusedError(RuntimeError):
    """The terminal answered a request with a Modbus exception (e.g. code 2 for an address
    its map does not have): the register map is wrong; the message says which request."""

    def __init__(
        self, settings: FestoSettings, function_code: int, address: int, count: int, code: int
    ) -> None:
        self.function_code = function_code
        self.wire_address = address
        self.count = count
        self.exception_code = code
        super().__init__(
            f"Festo terminal {settings.host}:{settings.port} refused FC{function_code:02d} "
            f"({_FC_NAMES.get(function_code, '?')}) at wire address {address} ({count} "
            f"registers) with Modbus exception {code} ({EXCEPTION_NAMES.get(code, 'unknown')}); "
            f"check {_FC_KEYS.get(function_code, 'the map')} in [bridge.festo] (raw wire "
            "addresses, not 1-based)"
        )


class Readback(NamedTuple):
    """The input registers of one FC03, per valve (index = valve)."""

    actual_mbar: list[int]
    """Actual pressure [mbar], two's complement (a regulator may read a little below 0)."""
    echo_mbar: list[int] | None
    """Setpoint echo [mbar]; None when `in_stride` < 2."""
    diagnostic: list[int] | None
    """Raw diagnostic register; None when `in_stride` < 3."""


def limits_mbar(limits_pa: Sequence[float]) -> list[int]:
    """Largest register value per channel [mbar]: the limit [Pa] rounded down, ≤ 65535."""
    return [max(0, min(0xFFFF, math.floor(limit / PA_PER_MBAR))) for limit in limits_pa]


def setpoint_registers(
    settings: FestoSettings,
    pressure_pa: Sequence[float],
    limit_mbar: Sequence[int],
    gripper_mbar: int = 0,
) -> list[int]:
    """The FC16 values of all `n_valves` registers [mbar] for channel setpoints [Pa].

    Each channel is clamped to [0, its limit] and rounded to integer mbar (NaN → 0); unused
    valves are 0; the gripper valve (if any) gets `gripper_mbar` (0 = open).
    """
    registers = [0] * settings.n_valves
    for valve, p_pa, limit in zip(settings.channel_valves, pressure_pa, limit_mbar, strict=True):
        mbar = p_pa / PA_PER_MBAR
        if mbar >= limit:  # also +inf, which round() refuses
            registers[valve] = limit
        elif mbar > 0:  # False for NaN and anything ≤ 0
            registers[valve] = round(mbar)
    if settings.gripper_valve != NO_GRIPPER:
        registers[settings.gripper_valve] = max(0, min(0xFFFF, gripper_mbar))
    return registers


def decode_inputs(settings: FestoSettings, registers: Sequence[int]) -> Readback:
    """Split one FC03 answer (`in_count` registers) into actual, echo and diagnostic."""
    stride = settings.in_stride

    def column(k: int) -> list[int]:
        return [registers[v * stride + k] for v in range(settings.n_valves)]

    actual = [r - 0x10000 if r >= 0x8000 else r for r in column(0)]
    return Readback(actual, column(1) if stride >= 2 else None, column(2) if stride >= 3 else None)


class FestoCycle:
    """One connection to the terminal: `connect()`, then `exchange()` (FC16 + FC03) per tick.

    pymodbus' own retries and reconnection are off (retries=0, reconnect_delay=0): the caller
    decides, so a dead link shows within a timeout instead of seconds.
    """

    def __init__(self, settings: FestoSettings) -> None:
        self.settings = settings
        self._client: AsyncModbusTcpClient | None = None

    @property
    def connected(self) -> bool:
        """True while the TCP connection is up."""
        return self._client is not None and self._client.connected

    async def connect(self) -> None:
        """Open a fresh connection; raise TerminalError (lost=True) if that fails."""
        self.close()
        s = self.settings
        client = AsyncModbusTcpClient(
            s.host, port=s.port, timeout=s.timeout_s, retries=0, reconnect_delay=0
        )
        try:
            ok = await client.connect()
        except (OSError, ModbusException) as exc:  # pymodbus returns False for most
            _log.debug("connect raised %r", exc)
            ok = False
        if not ok:
            client.close()
            raise TerminalError(
                f"cannot connect to {s.host}:{s.port} (refused, or no answer within "
                f"{s.timeout_s * 1e3:.0f} ms)",
                lost=True,
            )
        self._client = client

    def close(self) -> None:
        """Close the connection (idempotent)."""
        client, self._client = self._client, None
        if client is not None:
            client.close()

    def _failed(self, function_code: int, address: int, what: str, lost: bool) -> TerminalError:
        s = self.settings
        return TerminalError(
            f"Festo terminal {s.host}:{s.port}: FC{function_code:02d} at wire address "
            f"{address}: {what}",
            lost=lost,
        )

    async def _answer(
        self, function_code: int, address: int, count: int, values: list[int]
    ) -> ModbusPDU:
        """Send one request and return its answer; raise TerminalError or TerminalRefusedError."""
        s, client = self.settings, self._client
        if client is None or not client.connected:
            raise self._failed(function_code, address, "connection closed", lost=True)
        try:
            if function_code == FC_WRITE_MULTIPLE:
                response = await client.write_registers(address, values, device_id=s.unit_id)
            else:
                response = await client.read_holding_registers(
                    address, count=count, device_id=s.unit_id
                )
        except ConnectionException:
            raise self._failed(function_code, address, "connection lost", lost=True) from None
        except ModbusIOException:
            raise self._failed(
                function_code,
                address,
                f"no answer within {s.timeout_s * 1e3:.0f} ms",
                lost=not client.connected,
            ) from None
        except ModbusException as exc:
            raise self._failed(
                function_code, address, str(exc), lost=not client.connected
            ) from None
        if response.isError():
            raise TerminalRefusedError(s, function_code, address, count, response.exception_code)
        return response

    async def write(self, registers: list[int]) -> None:
        """One FC16 of all `n_valves` setpoint registers [mbar] at `out_wire_address`."""
        s = self.settings
        if len(registers) != s.n_valves or not all(0 <= r <= 0xFFFF for r in registers):
            raise ValueError(f"need {s.n_valves} registers in [0, 65535], got {registers!r}")
        await self._answer(FC_WRITE_MULTIPLE, s.out_wire_address, s.n_valves, registers)

    async def read(self) -> list[int]:
        """One FC03 of `in_count` input registers at `in_wire_address`."""
        s = self.settings
        response = await self._answer(FC_READ_HOLDING, s.in_wire_address, s.in_count, [])
        registers = list(response.registers)
        if len(registers) != s.in_count:
            raise self._failed(
                FC_READ_HOLDING,
                s.in_wire_address,
                f"answered {len(registers)} registers, asked {s.in_count}",
                lost=False,
            )
        return registers

    async def exchange(self, registers: list[int]) -> list[int]:
        """One tick: write all setpoints, then read all inputs (raw registers)."""
        await self.write(registers)
        return await self.read()
