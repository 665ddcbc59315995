"""The emulated Festo valve terminal's Modbus TCP side: pymodbus' own server on the register
map of a `FestoSettings` (docs/hardware.md), for the hardware emulator and the bridge's tests.

Registers (raw wire addresses, pymodbus' `SimData` data model):
- outputs `out_address` … `out_address + out_offset + n_valves - 1` (holding registers; the
  first `out_offset` belong to the modules before the valves), valve v's setpoint [mbar] at
  `out_address + out_offset + v`;
- inputs `in_address` … `in_address + in_offset + n_valves * in_stride - 1`, read-only; per
  valve actual [mbar, two's complement], setpoint echo, diagnostic (0: no fault).
Any other address answers exception 2 (illegal data address), a write to the inputs too, and
function codes other than 3, 6, 16, 23 answer exception 1, as the bus module does.

Actual pressures come from the plant (`set_actual_mbar`), or with `tau_s` from a built-in
first-order lag toward the setpoints for standalone use.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray
from pymodbus.constants import ExcCodes
from pymodbus.pdu import ModbusPDU
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from hw.festo.config import FestoSettings

SUPPORTED_FUNCTION_CODES = frozenset({3, 6, 16, 23})
"""What the CPX-E bus module answers (its manual); FC04 is not among them."""


class ServedRequest(NamedTuple):
    """One request the server received."""

    t_ns: int
    """Arrival [ns], time.monotonic_ns."""
    unit_id: int
    function_code: int
    address: int
    """Raw wire address."""
    count: int
    values: tuple[int, ...] | None
    """Registers written (FC06, FC16), else None."""


class FestoTerminal:
    """The terminal as a Modbus TCP server on `host:port` (0: a free port, see `port`).

    `start()` / `stop()` run on an asyncio loop; `setpoints_mbar`, `set_actual_mbar` and
    `requests` may be called from any thread.
    """

    def __init__(
        self,
        settings: FestoSettings | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        tau_s: float | None = None,
        on_setpoints: Callable[[NDArray[np.int64]], None] | None = None,
        record: bool = True,
    ) -> None:
        """tau_s: time constant of the built-in lag [s] (None: actuals only from the plant).
        on_setpoints: called on the server's loop with the new setpoints [mbar] after a write.
        record: keep every request in `requests` (tests)."""
        self.settings = settings or FestoSettings()
        if tau_s is not None and not (math.isfinite(tau_s) and tau_s > 0):
            raise ValueError(f"tau_s must be > 0 s, got {tau_s}")
        self.host = host
        self._port = port
        self.tau_s = tau_s
        self.on_setpoints = on_setpoints
        self.record = record
        n = self.settings.n_valves
        self._lock = threading.Lock()
        self._setpoint_mbar = np.zeros(n, dtype=np.int64)
        self._actual_mbar = np.zeros(n, dtype=float)
        self._diagnostic = np.zeros(n, dtype=np.int64)
        self._lag_t_s = time.monotonic()
        self._requests: list[ServedRequest] = []
        self._server: ModbusTcpServer | None = None
        self._thawed = asyncio.Event()
        self._thawed.set()
        self._busy_answers = 0

    # --- the device --------------------------------------------------------------------
    def _device(self) -> SimDevice:
        s = self.settings
        outputs = SimData(
            address=s.out_address,
            count=s.out_offset + s.n_valves,
            values=0,
            datatype=DataType.REGISTERS,
        )
        inputs = SimData(
            address=s.in_address,
            count=s.in_offset + s.in_count,
            values=0,
            datatype=DataType.REGISTERS,
            readonly=True,
        )
        return SimDevice(id=0, simdata=[outputs, inputs], action=self._action)

    async def _action(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        """pymodbus calls this before storing a write and before answering a read; it may
        change `registers` (the whole block, `registers[0]` at `start_address`)."""
        if function_code not in SUPPORTED_FUNCTION_CODES:
            return ExcCodes.ILLEGAL_FUNCTION
        await self._thawed.wait()
        with self._lock:
            if self._busy_answers > 0:
                self._busy_answers -= 1
                return ExcCodes.DEVICE_BUSY
        s = self.settings
        if set_values is not None and function_code in (6, 16, 23):
            first = s.out_wire_address
            lo, hi = max(address, first), min(address + len(set_values), first + s.n_valves)
            if lo < hi:
                with self._lock:
                    self._advance_lag()
                    for a in range(lo, hi):
                        self._setpoint_mbar[a - first] = int(set_values[a - address])
                    new = self._setpoint_mbar.copy()
                if self.on_setpoints is not None:
                    self.on_setpoints(new)
        self._fill_inputs(start_address, registers)
        return None

    def _fill_inputs(self, start_address: int, registers: list[int]) -> None:
        s = self.settings
        base = s.in_wire_address - start_address
        with self._lock:
            self._advance_lag()
            actual = np.rint(self._actual_mbar).astype(np.int64)
            setpoint, diagnostic = self._setpoint_mbar.tolist(), self._diagnostic.tolist()
        for v in range(s.n_valves):
            i = base + v * s.in_stride
            registers[i] = int(actual[v]) & 0xFFFF  # two's complement on the wire
            if s.in_stride >= 2:
                registers[i + 1] = setpoint[v]
            if s.in_stride >= 3:
                registers[i + 2] = diagnostic[v]

    def _advance_lag(self) -> None:
        now = time.monotonic()
        dt, self._lag_t_s = now - self._lag_t_s, now
        if self.tau_s is not None and dt > 0:
            self._actual_mbar += (self._setpoint_mbar - self._actual_mbar) * (
                1.0 - math.exp(-dt / self.tau_s)
            )

    def _trace(self, sending: bool, pdu: ModbusPDU) -> ModbusPDU:
        if not sending and self.record:
            fc = pdu.function_code
            values = tuple(pdu.registers) if fc in (6, 16) else None
            count = len(pdu.registers) if fc == 6 else getattr(pdu, "count", 0)
            self._requests.append(
                ServedRequest(time.monotonic_ns(), pdu.dev_id, fc, pdu.address, count, values)
            )
        return pdu

    # --- life ---------------------------------------------------------------------------
    async def start(self) -> None:
        """Listen and serve in the background (on the running loop)."""
        if self._server is not None:
            raise RuntimeError("FestoTerminal is already started")
        self._thawed = asyncio.Event()
        self._thawed.set()
        self._server = ModbusTcpServer(
            self._device(), address=(self.host, self._port), trace_pdu=self._trace
        )
        await self._server.serve_forever(background=True)
        self._port = int(self._server.transport.sockets[0].getsockname()[1])  # type: ignore[attr-defined]

    async def stop(self) -> None:
        """Close the listener and every connection (clients see the connection drop)."""
        server, self._server = self._server, None
        if server is not None:
            self._thawed.set()
            await server.shutdown()

    @property
    def port(self) -> int:
        """The bound TCP port (after `start()` when asked for port 0)."""
        return self._port

    def freeze(self) -> None:
        """Stop answering (a hung device: the connection stays up, requests time out); call
        `freeze` and `thaw` on the server's loop."""
        self._thawed.clear()

    def thaw(self) -> None:
        """Answer again (the held requests are answered late)."""
        self._thawed.set()

    def busy(self, answers: int) -> None:
        """Answer the next `answers` requests with Modbus exception 6 (device busy), storing
        nothing, as a bus module does while it is occupied (any thread)."""
        with self._lock:
            self._busy_answers = answers

    # --- state ---------------------------------------------------------------------------
    def setpoints_mbar(self) -> NDArray[np.int64]:
        """The setpoint registers [mbar], shape (n_valves,)."""
        with self._lock:
            return self._setpoint_mbar.copy()

    def actual_mbar(self) -> NDArray[np.float64]:
        """Actual pressures [mbar], shape (n_valves,)."""
        with self._lock:
            self._advance_lag()
            return self._actual_mbar.copy()

    def set_actual_mbar(self, values: Sequence[float] | NDArray[np.float64]) -> None:
        """Actual pressures [mbar] per valve, shape (n_valves,), e.g. from the plant's valves;
        the wire carries them rounded, within int16."""
        a = np.asarray(values, dtype=float)
        if a.shape != self._actual_mbar.shape or not np.all(np.isfinite(a)):
            raise ValueError(f"need {self._actual_mbar.size} finite values, got {a!r}")
        with self._lock:
            self._advance_lag()
            self._actual_mbar[:] = np.clip(a, -0x8000, 0x7FFF)

    def set_diagnostic(self, values: Sequence[int]) -> None:
        """The diagnostic register per valve (0 = no fault), shape (n_valves,)."""
        d = np.asarray(values, dtype=np.int64)
        if d.shape != self._diagnostic.shape or np.any((d < 0) | (d > 0xFFFF)):
            raise ValueError(f"need {self._diagnostic.size} values in [0, 65535], got {d!r}")
        with self._lock:
            self._diagnostic[:] = d

    @property
    def requests(self) -> list[ServedRequest]:
        """Every request received so far (a copy), oldest first."""
        return list(self._requests)

    def clear_requests(self) -> None:
        self._requests.clear()
