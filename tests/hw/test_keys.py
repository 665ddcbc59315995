"""Key expressions of a robot's namespace."""

import dataclasses

import pytest

from hw.keys import Keys, robot_of_key, validate_robot_id


def test_default_robot_keys_match_design() -> None:
    """The default robot arm0 uses the exact key expressions of docs/architecture.md, "Wire"."""
    k = Keys()
    assert k.robot == "arm0"
    assert k.prefix == "sopra/arm0"
    assert k.valves_cmd == "sopra/arm0/hw/valves/cmd"
    assert k.valves_state == "sopra/arm0/hw/valves/state"
    assert k.mocap_frame == "sopra/arm0/hw/mocap/frame"
    assert k.telemetry_state == "sopra/arm0/telemetry/state"
    assert k.telemetry_events == "sopra/arm0/telemetry/events"
    assert k.alive_server == "sopra/arm0/alive/server"
    assert k.alive_valves == "sopra/arm0/alive/valves"
    assert k.alive_mocap == "sopra/arm0/alive/mocap"
    assert k.alive_all == "sopra/arm0/alive/*"
    assert k.sim_fault == "sopra/arm0/sim/fault"  # simulated bridge only


def test_robot_id_goes_into_every_key() -> None:
    """Another robot id changes the namespace of every key, so robots never cross-talk."""
    a, b = Keys("arm0"), Keys("lab-arm_2")
    names = [p for p in dir(Keys) if isinstance(getattr(Keys, p), property)]
    assert len(names) == 12
    for name in names:
        assert getattr(b, name).startswith("sopra/lab-arm_2")
        assert getattr(a, name) != getattr(b, name)


@pytest.mark.parametrize(
    "robot", ["", "a/b", "arm*", "arm$", "arm?", "arm#1", "arm 0", "arm\t", "\n", "**"]
)
def test_bad_robot_id_raises_clear_value_error(robot: str) -> None:
    """Ids that would break or widen a key expression are refused with a clear message."""
    with pytest.raises(ValueError, match="robot id"):
        Keys(robot)


def test_non_string_robot_id_is_refused() -> None:
    """A robot id must be a string."""
    with pytest.raises(ValueError, match="string"):
        validate_robot_id(3)  # type: ignore[arg-type]


def test_keys_are_frozen_and_hashable() -> None:
    """Keys is an immutable value."""
    k = Keys("arm1")
    with pytest.raises(dataclasses.FrozenInstanceError):
        k.robot = "arm2"  # type: ignore[misc]
    assert {k, Keys("arm1")} == {k}


def test_the_robot_of_a_key() -> None:
    """`robot_of_key` reads the robot id back out of any key of the namespace."""
    keys = Keys("lab-arm_2")
    assert robot_of_key(keys.alive_server) == "lab-arm_2"
    assert robot_of_key(keys.info) == "lab-arm_2"
    assert robot_of_key("other/arm0/x") is None and robot_of_key("sopra//x") is None
