"""Settings of the Festo valve-terminal bridge: the `[bridge.festo]` table of the robot
description (`urdf/sopra.toml`). Every default is the lab's value unless marked chosen;
the register map and its sources are in docs/hardware.md."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Final

from control.description import DescriptionError, read_description_document
from hw.messages import VALVE_STATE_MIN_HZ

TABLE: Final = "bridge.festo"
LAB_CHANNEL_VALVES: Final = (2, 5, 3, 4, 1, 0, 15, 7)
"""The lab's valve of each channel (seg1 chambers 1-3, seg2 chambers 1-3, piston, PAM)."""
NO_GRIPPER: Final = -1
"""`gripper_valve` value of an arm without a gripper valve."""
FC16_MAX_REGISTERS: Final = 123
FC03_MAX_REGISTERS: Final = 125


class FestoConfigError(DescriptionError):
    """A `[bridge.festo]` value is missing, of the wrong type or out of range; the message is
    one line naming the key (`bridge.festo.port: must be an integer in [1, 65535], got 0`)."""


def _fail(key: str, reason: str) -> FestoConfigError:
    return FestoConfigError(f"{TABLE}.{key}: {reason}")


def _int_in(key: str, value: object, low: int, high: int) -> int:
    if type(value) is not int or not low <= value <= high:
        raise _fail(key, f"must be an integer in [{low}, {high}], got {value!r}")
    return value


def _float_in(key: str, value: object, low: float, high: float, unit: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _fail(key, f"must be a number [{unit}], got {value!r}")
    if not (math.isfinite(value) and low <= value <= high):
        raise _fail(key, f"must be in [{low:g}, {high:g}] {unit}, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class FestoSettings:
    """Where the terminal is, its register map, and the bridge's rates and timeouts.

    Addresses are raw Modbus wire addresses (what goes into the PDU, not 1-based "4xxxx"
    notation): setpoints at `out_address + out_offset` (one FC16 of `n_valves` registers),
    inputs at `in_address + in_offset` (one FC03 of `n_valves * in_stride` registers: per valve
    actual, setpoint echo, diagnostic). Pressures on the terminal are integer mbar.
    """

    host: str = "192.168.0.100"  # the lab's value
    port: int = 502  # the lab's value (Modbus TCP)
    unit_id: int = 255  # the lab's value: libmodbus' default unit id on TCP
    out_address: int = 40001  # the lab's value: first output register of the bus module
    out_offset: int = 2  # the lab's value: output registers of the modules before the valves
    in_address: int = 45392  # the lab's value: first input register of the bus module
    in_offset: int = 3  # the lab's value: input registers of the modules before the valves
    in_stride: int = 3  # the lab's value: actual, setpoint echo, diagnostic per valve
    n_valves: int = 16  # the lab's value: 16 VPPM regulators
    channel_valves: tuple[int, ...] = LAB_CHANNEL_VALVES  # the lab's value
    gripper_valve: int = 6  # the lab's value; NO_GRIPPER (-1) for none
    gripper_closed_mbar: int = 300  # the lab's value (clamped to the gripper's limit)
    rate_hz: float = 200.0  # chosen: the lab ran 100 Hz; one write + one read per tick
    timeout_s: float = 0.05  # chosen: a dead link shows within ~2 timeouts, not 12 s
    watchdog_s: float = 0.1  # chosen: no valid command for this long → zeros

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host or any(c.isspace() for c in self.host):
            raise _fail("host", f"must be a host name or IP address, got {self.host!r}")
        _int_in("port", self.port, 1, 65535)
        _int_in("unit_id", self.unit_id, 0, 255)
        n = _int_in("n_valves", self.n_valves, 1, FC16_MAX_REGISTERS)
        _int_in("in_stride", self.in_stride, 1, FC03_MAX_REGISTERS // n)
        _int_in("out_address", self.out_address, 0, 65535)
        _int_in("in_address", self.in_address, 0, 65535)
        _int_in("out_offset", self.out_offset, 0, 65536 - n - self.out_address)
        _int_in("in_offset", self.in_offset, 0, 65536 - n * self.in_stride - self.in_address)
        valves = self.channel_valves
        if isinstance(valves, list):
            object.__setattr__(self, "channel_valves", valves := tuple(valves))
        if not isinstance(valves, tuple) or not valves:
            raise _fail("channel_valves", f"must be a list of valve indices, got {valves!r}")
        for i, valve in enumerate(valves):
            _int_in(f"channel_valves[{i}]", valve, 0, n - 1)
            if valve in valves[:i]:
                raise _fail(f"channel_valves[{i}]", f"valve {valve} is used twice")
        _int_in("gripper_valve", self.gripper_valve, NO_GRIPPER, n - 1)
        if self.gripper_valve in valves:
            raise _fail("gripper_valve", f"valve {self.gripper_valve} is also a channel's")
        _int_in("gripper_closed_mbar", self.gripper_closed_mbar, 0, 0xFFFF)
        for key, low, high, unit in (
            ("rate_hz", VALVE_STATE_MIN_HZ, 1000.0, "Hz"),  # valves/state's minimum on the wire
            ("timeout_s", 0.001, 5.0, "s"),
            ("watchdog_s", 0.01, 10.0, "s"),
        ):
            object.__setattr__(self, key, _float_in(key, getattr(self, key), low, high, unit))

    @property
    def out_wire_address(self) -> int:
        """Wire address of valve 0's setpoint register (FC16 start)."""
        return self.out_address + self.out_offset

    @property
    def in_wire_address(self) -> int:
        """Wire address of valve 0's actual-pressure register (FC03 start)."""
        return self.in_address + self.in_offset

    @property
    def in_count(self) -> int:
        """Registers read per tick (FC03 count)."""
        return self.n_valves * self.in_stride

    @property
    def used_valves(self) -> tuple[int, ...]:
        """Valves the bridge drives: the channels' and the gripper's."""
        gripper = () if self.gripper_valve == NO_GRIPPER else (self.gripper_valve,)
        return (*self.channel_valves, *gripper)


_KNOWN: Final = {f.name: f for f in fields(FestoSettings)}


def parse_festo_settings(document: dict[str, Any]) -> FestoSettings:
    """The settings of a parsed robot description; the lab's defaults without `[bridge.festo]`.

    Raise FestoConfigError naming the key for an unknown key, a wrong type or a bad value.
    """
    bridge = document.get("bridge")
    if bridge is None:
        return FestoSettings()
    if not isinstance(bridge, dict):
        raise FestoConfigError("bridge: must be a table")
    table = bridge.get("festo")
    if table is None:
        return FestoSettings()
    if not isinstance(table, dict):
        raise FestoConfigError(f"{TABLE}: must be a table")
    values: dict[str, Any] = {}
    for key, value in table.items():
        if key not in _KNOWN:
            raise _fail(key, f"unknown key (known: {', '.join(_KNOWN)})")
        if key == "channel_valves":
            if not isinstance(value, list):
                raise _fail(key, f"must be a list of valve indices, got {value!r}")
            value = tuple(value)
        values[key] = value
    return FestoSettings(**values)


def load_festo_settings(path: str | Path | None = None) -> FestoSettings:
    """Read `[bridge.festo]` of a robot description TOML (default `urdf/sopra.toml`)."""
    document = read_description_document(
        path, lambda where, why: FestoConfigError(f"{where}: {why}")
    )
    return parse_festo_settings(document)
