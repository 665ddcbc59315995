"""The emulated Festo terminal (hw/sim/festo_terminal.py) seen through a real pymodbus
client on loopback: its register map, its exception answers, its lag and its request log."""

from __future__ import annotations

import asyncio
import dataclasses
import socket
import time
from collections.abc import Awaitable, Callable

import numpy as np
import pytest
from pymodbus.client import AsyncModbusTcpClient
from pymodbus.exceptions import ModbusIOException

from hw.festo.config import FestoSettings
from hw.sim.festo_terminal import FestoTerminal

LAB = FestoSettings(host="127.0.0.1")
OUT, IN = LAB.out_wire_address, LAB.in_wire_address  # 40003, 45395


def serve(
    test: Callable[[FestoTerminal, AsyncModbusTcpClient], Awaitable[None]],
    settings: FestoSettings = LAB,
    **kwargs: object,
) -> None:
    """Run `test(terminal, client)` against a terminal on a free port and a connected client."""

    async def main() -> None:
        terminal = FestoTerminal(settings, **kwargs)  # type: ignore[arg-type]
        await terminal.start()
        client = AsyncModbusTcpClient("127.0.0.1", port=terminal.port, timeout=1.0, retries=0)
        try:
            assert await client.connect()
            await test(terminal, client)
        finally:
            client.close()
            await terminal.stop()

    asyncio.run(main())


def test_setpoints_and_inputs_sit_at_the_lab_wire_addresses() -> None:
    """FC16×16 at 40003 sets valves; FC03×48 at 45395 reads actual, echo, diagnostic."""

    async def test(terminal: FestoTerminal, client: AsyncModbusTcpClient) -> None:
        values = [100 * v for v in range(16)]
        assert not (await client.write_registers(OUT, values, device_id=255)).isError()
        np.testing.assert_array_equal(terminal.setpoints_mbar(), values)
        terminal.set_actual_mbar(np.arange(16) * 10.0)
        terminal.set_diagnostic([7] * 15 + [0])
        rr = await client.read_holding_registers(IN, count=48, device_id=255)
        assert not rr.isError()
        regs = np.array(rr.registers).reshape(16, 3)
        np.testing.assert_array_equal(regs[:, 0], np.arange(16) * 10)  # actual
        np.testing.assert_array_equal(regs[:, 1], values)  # setpoint echo
        np.testing.assert_array_equal(regs[:, 2], [7] * 15 + [0])  # diagnostic
        back = await client.read_holding_registers(OUT, count=16, device_id=1)
        assert back.registers == values  # any unit id answers, like the bus module

    serve(test)


ILLEGAL = {
    "before the outputs": (3, 40000, 1),
    "past the valves' outputs": (3, OUT + 16, 1),
    "one based by mistake": (3, 2, 16),
    "before the inputs": (3, 45391, 1),
    "past the inputs": (3, 45392 + 3 + 48, 1),
    "input block one too long": (3, IN, 49),
    "between the blocks": (3, 42000, 4),
    "write past the valves": (16, OUT, 17),
    "write to the inputs": (16, IN, 16),
    "write one based": (16, 2, 16),
}


@pytest.mark.parametrize(("fc", "address", "count"), ILLEGAL.values(), ids=ILLEGAL.keys())
def test_anything_outside_the_map_answers_exception_2(fc: int, address: int, count: int) -> None:
    """Any access outside the map (or a write to the inputs) answers exception 2, no change."""

    async def test(terminal: FestoTerminal, client: AsyncModbusTcpClient) -> None:
        if fc == 16:
            rr = await client.write_registers(address, [1] * count, device_id=255)
        else:
            rr = await client.read_holding_registers(address, count=count, device_id=255)
        assert rr.isError() and rr.exception_code == 2, rr
        assert not terminal.setpoints_mbar().any()

    serve(test)


def test_function_codes_the_bus_module_lacks_answer_exception_1() -> None:
    """FC04 (read input registers) and the coil codes answer exception 1, illegal function."""

    async def test(terminal: FestoTerminal, client: AsyncModbusTcpClient) -> None:
        rr = await client.read_input_registers(IN, count=3, device_id=255)
        assert rr.isError() and rr.exception_code == 1
        rr = await client.read_coils(OUT, count=1, device_id=255)
        assert rr.isError() and rr.exception_code == 1
        assert not (await client.write_register(OUT + 2, 321, device_id=255)).isError()  # FC06
        assert terminal.setpoints_mbar()[2] == 321

    serve(test)


def test_the_map_follows_the_settings() -> None:
    """Another offset and stride move the registers: the layout is built from FestoSettings."""
    settings = dataclasses.replace(
        LAB,
        out_offset=0,
        in_offset=0,
        in_stride=2,
        n_valves=4,
        channel_valves=(0, 1),
        gripper_valve=-1,
    )

    async def test(terminal: FestoTerminal, client: AsyncModbusTcpClient) -> None:
        assert not (await client.write_registers(40001, [1, 2, 3, 4], device_id=255)).isError()
        rr = await client.read_holding_registers(45392, count=8, device_id=255)
        assert rr.registers[1::2] == [1, 2, 3, 4]  # echo beside each actual
        rr = await client.read_holding_registers(45400, count=1, device_id=255)
        assert rr.isError() and rr.exception_code == 2

    serve(test, settings)


def test_the_built_in_lag_follows_the_setpoints() -> None:
    """With tau_s the actuals follow a setpoint step as a first-order lag."""
    tau_s = 0.05

    async def test(terminal: FestoTerminal, client: AsyncModbusTcpClient) -> None:
        await client.write_registers(OUT, [1000] + [0] * 15, device_id=255)
        t0 = time.monotonic()
        early = (await client.read_holding_registers(IN, count=3, device_id=255)).registers[0]
        elapsed = time.monotonic() - t0
        await asyncio.sleep(5 * tau_s)
        late = (await client.read_holding_registers(IN, count=3, device_id=255)).registers[0]
        print(f"\nlag: {early} mbar after {elapsed * 1e3:.1f} ms, {late} mbar after 5 τ")
        assert early < 1000 * (1 - np.exp(-(elapsed + 0.01) / tau_s)) + 1
        assert late >= 990

    serve(test, tau_s=tau_s)


def test_without_a_lag_the_plant_sets_the_actuals() -> None:
    """Without tau_s the actuals are set_actual_mbar's, rounded, two's complement below 0."""

    async def test(terminal: FestoTerminal, client: AsyncModbusTcpClient) -> None:
        await client.write_registers(OUT, [500] * 16, device_id=255)
        rr = await client.read_holding_registers(IN, count=48, device_id=255)
        assert rr.registers[0::3] == [0] * 16  # no lag: nothing moves by itself
        terminal.set_actual_mbar([-2.0, 123.4] + [0.0] * 14)
        rr = await client.read_holding_registers(IN, count=6, device_id=255)
        assert rr.registers[0::3] == [0xFFFE, 123]
        with pytest.raises(ValueError):
            terminal.set_actual_mbar([np.nan] * 16)

    serve(test)


def test_every_request_is_recorded_with_code_address_count_and_values() -> None:
    """`requests` logs unit, FC, wire address, count, values in order; on_setpoints fires."""
    seen: list[list[int]] = []

    async def test(terminal: FestoTerminal, client: AsyncModbusTcpClient) -> None:
        await client.write_registers(OUT, list(range(16)), device_id=255)
        await client.read_holding_registers(IN, count=48, device_id=7)
        await client.read_holding_registers(40000, count=1, device_id=255)  # refused, logged
        got = [
            (r.unit_id, r.function_code, r.address, r.count, r.values) for r in terminal.requests
        ]
        assert got == [
            (255, 16, OUT, 16, tuple(range(16))),
            (7, 3, IN, 48, None),
            (255, 3, 40000, 1, None),
        ]
        assert seen == [list(range(16))]
        times = [r.t_ns for r in terminal.requests]
        assert times == sorted(times)

    serve(test, on_setpoints=lambda s: seen.append(s.tolist()))


def test_port_0_binds_a_free_port_and_stop_frees_it() -> None:
    """Port 0 → the bound port is reported; stop() drops clients and frees the port."""

    async def main() -> None:
        terminal = FestoTerminal(LAB)
        await terminal.start()
        port = terminal.port
        assert port > 0
        client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=0.5, retries=0)
        assert await client.connect()
        await terminal.stop()
        await asyncio.sleep(0.05)
        assert not client.connected
        client.close()
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(("127.0.0.1", port))
        again = FestoTerminal(LAB, port=port)
        await again.start()
        assert again.port == port
        await again.stop()

    asyncio.run(main())


def test_a_frozen_terminal_keeps_the_connection_but_does_not_answer() -> None:
    """freeze(): requests time out on an open connection (a hung device); thaw(): answers."""

    async def main() -> None:
        terminal = FestoTerminal(LAB)
        await terminal.start()
        client = AsyncModbusTcpClient("127.0.0.1", port=terminal.port, timeout=0.1, retries=0)
        try:
            assert await client.connect()
            terminal.freeze()
            with pytest.raises(ModbusIOException):
                await client.read_holding_registers(IN, count=48, device_id=255)
            assert client.connected
            terminal.thaw()
            await asyncio.sleep(0.05)  # the held answer arrives late and is dropped
            rr = await client.read_holding_registers(IN, count=48, device_id=255)
            assert not rr.isError()
        finally:
            client.close()
            await terminal.stop()

    asyncio.run(main())
