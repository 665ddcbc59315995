"""Zenoh key expressions of one robot's namespace `sopra/<robot>` (docs/architecture.md, "Wire")."""

import re
from dataclasses import dataclass
from typing import Final

DEFAULT_ROBOT: Final = "arm0"
NAMESPACE: Final = "sopra"
_FORBIDDEN: Final = re.compile(r"[/*$?#\s]")


def validate_robot_id(robot: str) -> str:
    """Return `robot` if it is usable as one key-expression chunk, else raise ValueError."""
    if not isinstance(robot, str):
        raise ValueError(f"robot id must be a string, got {type(robot).__name__}")
    if not robot:
        raise ValueError("robot id must not be empty")
    if bad := _FORBIDDEN.search(robot):
        raise ValueError(
            f"robot id {robot!r} contains {bad.group()!r}; "
            "it must not contain '/', '*', '$', '?', '#' or whitespace"
        )
    return robot


@dataclass(frozen=True)
class Keys:
    """All key expressions of robot `robot`; e.g. `Keys("arm0").valves_cmd`."""

    robot: str = DEFAULT_ROBOT

    def __post_init__(self) -> None:
        validate_robot_id(self.robot)

    @property
    def prefix(self) -> str:
        """`sopra/<robot>`."""
        return f"{NAMESPACE}/{self.robot}"

    @property
    def valves_cmd(self) -> str:
        """Pressure setpoints, server → valve bridge."""
        return f"{self.prefix}/hw/valves/cmd"

    @property
    def valves_state(self) -> str:
        """Measured pressures, valve bridge → server."""
        return f"{self.prefix}/hw/valves/state"

    @property
    def mocap_frame(self) -> str:
        """Mocap frames, mocap bridge → server."""
        return f"{self.prefix}/hw/mocap/frame"

    @property
    def telemetry_state(self) -> str:
        """Server state, server → anyone."""
        return f"{self.prefix}/telemetry/state"

    @property
    def telemetry_events(self) -> str:
        """Mode changes, faults, task transitions, server → anyone."""
        return f"{self.prefix}/telemetry/events"

    @property
    def alive_server(self) -> str:
        """Liveliness token of the server."""
        return f"{self.prefix}/alive/server"

    @property
    def alive_valves(self) -> str:
        """Liveliness token of the valve bridge."""
        return f"{self.prefix}/alive/valves"

    @property
    def alive_mocap(self) -> str:
        """Liveliness token of the mocap bridge."""
        return f"{self.prefix}/alive/mocap"

    @property
    def sim_fault(self) -> str:
        """Fault injection requests to the SIMULATED bridge only (hw/sim/faults.py)."""
        return f"{self.prefix}/sim/fault"

    @property
    def info(self) -> str:
        """Queryable of the server: how to reach its page and API (JSON)."""
        return f"{self.prefix}/info"

    @property
    def alive_all(self) -> str:
        """Every liveliness token of this robot (for monitors)."""
        return f"{self.prefix}/alive/*"


ALL_SERVERS_ALIVE: Final = f"{NAMESPACE}/*/alive/server"
"""Liveliness tokens of every robot's server."""
ALL_ALIVE: Final = f"{NAMESPACE}/*/alive/*"
"""Every liveliness token of every robot (servers and bridges)."""


def robot_of_key(key: str) -> str | None:
    """The robot id of a key `sopra/<robot>/…`, None for a key outside the namespace."""
    parts = key.split("/")
    return parts[1] if len(parts) >= 3 and parts[0] == NAMESPACE and parts[1] else None
