"""`[bridge.festo]` of the robot description: the lab's defaults, and one clear error naming
the key for anything wrong in it."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import pytest

from control.description import DEFAULT_DESCRIPTION_PATH, load_description
from hw.festo.config import (
    LAB_CHANNEL_VALVES,
    FestoConfigError,
    FestoSettings,
    load_festo_settings,
    parse_festo_settings,
)


def shipped() -> dict[str, Any]:
    return tomllib.loads(DEFAULT_DESCRIPTION_PATH.read_text())


def with_festo(**values: Any) -> dict[str, Any]:
    """The shipped description with these `[bridge.festo]` values changed or added."""
    doc = shipped()
    doc.setdefault("bridge", {}).setdefault("festo", {}).update(values)
    return doc


def test_the_shipped_table_holds_the_lab_values() -> None:
    """urdf/sopra.toml's [bridge.festo] equals the defaults, which are the lab's map."""
    settings = load_festo_settings()
    assert settings == FestoSettings()
    assert (settings.host, settings.port, settings.unit_id) == ("192.168.0.100", 502, 255)
    assert (settings.out_wire_address, settings.in_wire_address) == (40003, 45395)
    assert (settings.n_valves, settings.in_count) == (16, 48)
    assert settings.channel_valves == LAB_CHANNEL_VALVES == (2, 5, 3, 4, 1, 0, 15, 7)
    assert settings.used_valves == (*LAB_CHANNEL_VALVES, 6)


def test_the_robot_description_accepts_the_bridge_tables() -> None:
    """load_description reads a file with [bridge.*] tables as before (they are the bridges')."""
    assert "festo" in shipped()["bridge"]
    assert load_description().n_channels == len(FestoSettings().channel_valves)


def test_no_table_means_the_lab_defaults(tmp_path: Path) -> None:
    """A description without [bridge] or without [bridge.festo] gives the defaults."""
    doc = shipped()
    assert parse_festo_settings({k: v for k, v in doc.items() if k != "bridge"}) == FestoSettings()
    assert parse_festo_settings({"bridge": {"other": {}}}) == FestoSettings()
    path = tmp_path / "arm.toml"
    path.write_text('name = "x"\n')
    assert load_festo_settings(path) == FestoSettings()


def test_values_in_the_table_are_used() -> None:
    """Every key of the table reaches the settings (ints stay ints, rates become floats)."""
    settings = parse_festo_settings(
        with_festo(host="10.0.0.7", port=1502, unit_id=1, rate_hz=100, out_offset=0)
    )
    assert (settings.host, settings.port, settings.unit_id) == ("10.0.0.7", 1502, 1)
    assert settings.rate_hz == 100.0 and isinstance(settings.rate_hz, float)
    assert settings.out_wire_address == 40001


BAD = {
    "unknown key": ({"hots": "x"}, "bridge.festo.hots: unknown key"),
    "port as string": ({"port": "502"}, "bridge.festo.port: must be an integer"),
    "port as bool": ({"port": True}, "bridge.festo.port"),
    "port as float": ({"port": 502.0}, "bridge.festo.port"),
    "port 0": ({"port": 0}, "bridge.festo.port: must be an integer in [1, 65535], got 0"),
    "port too big": ({"port": 70000}, "bridge.festo.port"),
    "unit id": ({"unit_id": 256}, "bridge.festo.unit_id"),
    "empty host": ({"host": ""}, "bridge.festo.host"),
    "host with space": ({"host": "192.168.0.1 0"}, "bridge.festo.host"),
    "negative offset": ({"out_offset": -1}, "bridge.festo.out_offset"),
    "out past 65535": ({"out_address": 65530}, "bridge.festo.out_offset"),
    "in past 65535": ({"in_address": 65500}, "bridge.festo.in_offset"),
    "FC16 limit": ({"n_valves": 124}, "bridge.festo.n_valves"),
    "FC03 limit": ({"in_stride": 8}, "bridge.festo.in_stride: must be an integer in [1, 7]"),
    "valve >= n_valves": (
        {"channel_valves": [2, 5, 3, 4, 1, 0, 16, 7]},
        "bridge.festo.channel_valves[6]: must be an integer in [0, 15], got 16",
    ),
    "negative valve": ({"channel_valves": [-1, 5, 3, 4, 1, 0, 15, 7]}, "channel_valves[0]"),
    "duplicate valve": (
        {"channel_valves": [2, 5, 3, 4, 1, 0, 15, 2]},
        "bridge.festo.channel_valves[7]: valve 2 is used twice",
    ),
    "valves not a list": ({"channel_valves": 2}, "bridge.festo.channel_valves"),
    "valve as string": ({"channel_valves": ["2"] * 8}, "bridge.festo.channel_valves[0]"),
    "empty valves": ({"channel_valves": []}, "bridge.festo.channel_valves"),
    "gripper is a channel": ({"gripper_valve": 2}, "bridge.festo.gripper_valve: valve 2"),
    "gripper >= n_valves": ({"gripper_valve": 16}, "bridge.festo.gripper_valve"),
    "rate 0": ({"rate_hz": 0}, "bridge.festo.rate_hz: must be in [50, 1000] Hz"),
    "rate below the wire's minimum": ({"rate_hz": 49.0}, "bridge.festo.rate_hz: must be in [50,"),
    "rate nan": ({"rate_hz": float("nan")}, "bridge.festo.rate_hz"),
    "rate as string": ({"rate_hz": "200"}, "bridge.festo.rate_hz: must be a number"),
    "timeout 0": ({"timeout_s": 0.0}, "bridge.festo.timeout_s"),
    "watchdog too long": ({"watchdog_s": 60.0}, "bridge.festo.watchdog_s"),
    "gripper pressure": ({"gripper_closed_mbar": -1}, "bridge.festo.gripper_closed_mbar"),
}


@pytest.mark.parametrize(("values", "expected"), BAD.values(), ids=BAD.keys())
def test_a_bad_value_is_refused_with_one_line_naming_the_key(
    values: dict[str, Any], expected: str
) -> None:
    """Unknown key, wrong type, bad range or valve: a ValueError, one line naming the key."""
    with pytest.raises(FestoConfigError) as err:
        parse_festo_settings(with_festo(**values))
    message = str(err.value)
    assert isinstance(err.value, ValueError)
    assert expected in message, message
    assert "\n" not in message


def test_bad_tables_and_files_are_refused(tmp_path: Path) -> None:
    """[bridge] or [bridge.festo] that is not a table, an unreadable or invalid file: named."""
    with pytest.raises(FestoConfigError, match=r"^bridge: must be a table"):
        parse_festo_settings({"bridge": 3})
    with pytest.raises(FestoConfigError, match=r"^bridge\.festo: must be a table"):
        parse_festo_settings({"bridge": {"festo": [1]}})
    with pytest.raises(FestoConfigError, match="cannot read"):
        load_festo_settings(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[bridge.festo\n")
    with pytest.raises(FestoConfigError, match="not valid TOML"):
        load_festo_settings(bad)


def test_the_dataclass_checks_overrides_too() -> None:
    """FestoSettings(...) itself validates, so flag overrides are checked like the TOML."""
    with pytest.raises(FestoConfigError, match=r"^bridge\.festo\.port: "):
        FestoSettings(port=-1)
    assert FestoSettings(channel_valves=[0, 1]).channel_valves == (0, 1)  # type: ignore[arg-type]
