"""The real valve bridge: the Festo valve terminal (CPX/MPA, VPPM regulators) over Modbus TCP.

Facts and the register map: docs/hardware.md. Nothing here imports the simulator (hw/sim).
"""

from hw.festo.bridge import FestoBridge, dry_run_terminal, format_map, run, run_bridge
from hw.festo.config import (
    FestoConfigError,
    FestoSettings,
    load_festo_settings,
    parse_festo_settings,
)
from hw.festo.terminal import FestoCycle, TerminalError, TerminalRefusedError, setpoint_registers

__all__ = [
    "FestoBridge",
    "FestoConfigError",
    "FestoCycle",
    "FestoSettings",
    "TerminalError",
    "TerminalRefusedError",
    "dry_run_terminal",
    "format_map",
    "load_festo_settings",
    "parse_festo_settings",
    "run",
    "run_bridge",
    "setpoint_registers",
]
