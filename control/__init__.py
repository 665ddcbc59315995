"""The math of sopra-teleop: robot description, PCC/augmented-rigid-body model, dynamics.

Pure computation: no I/O beyond reading the description, no asyncio, no web.
"""

from control.description import DescriptionError, RobotDescription, load_description
from control.model import Dynamics, ModelUpdate, Robot, load_robot

__all__ = [
    "DescriptionError",
    "Dynamics",
    "ModelUpdate",
    "Robot",
    "RobotDescription",
    "load_description",
    "load_robot",
]
