"""Helpers for the control tests: arms built from the default TOML, sample configurations."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from control.description import RobotDescription, parse_description
from control.model import Robot

DEFAULT_TOML = Path(__file__).resolve().parents[2] / "urdf" / "sopra.toml"

with DEFAULT_TOML.open("rb") as _file:
    _DEFAULT_DATA: dict[str, Any] = tomllib.load(_file)


def default_data() -> dict[str, Any]:
    """A fresh, mutable copy of the parsed default TOML."""
    return copy.deepcopy(_DEFAULT_DATA)


def arm_data(n_segments: int = 2, sections: int | None = None) -> dict[str, Any]:
    """Default TOML with `n_segments` segments (the default two, then copies of the last)."""
    data = default_data()
    segs = data["segments"]
    data["segments"] = [copy.deepcopy(segs[min(i, len(segs) - 1)]) for i in range(n_segments)]
    if sections is not None:
        for seg in data["segments"]:
            seg["sections"] = sections
    return data


def make_robot(n_segments: int = 2, sections: int | None = None) -> Robot:
    """A Robot built through parse_description from a modified default TOML."""
    description: RobotDescription = parse_description(arm_data(n_segments, sections))
    return Robot(description)


ARMS = {
    "default": (2, None),
    "1seg": (1, None),
    "3seg": (3, None),
    "4seg": (4, None),
    "2seg_3sections": (2, 3),
}


def random_q(
    robot: Robot, rng: np.random.Generator, n: int, max_bend_rad: float = 1.5
) -> np.ndarray:
    """`n` configurations (n, nq): q_p in the stroke, each bend vector of norm ≤ max_bend_rad."""
    n_seg = robot.description.n_segments
    Q = np.empty((n, robot.nq))
    Q[:, 0] = rng.uniform(0.0, robot.description.prismatic.stroke_m, n)
    theta = max_bend_rad * np.sqrt(rng.uniform(0.0, 1.0, (n, n_seg)))
    phi = rng.uniform(-np.pi, np.pi, (n, n_seg))
    Q[:, 1::2] = theta * np.cos(phi)
    Q[:, 2::2] = theta * np.sin(phi)
    return Q


def small_bend_qs(robot: Robot) -> list[np.ndarray]:
    """Configurations with every bend of norm 0, 1e-9 or 1e-3 in several directions."""
    out = []
    n_seg = robot.description.n_segments
    for theta in (0.0, 1e-9, 1e-3):
        for phi in (0.0, np.pi / 2, 2.0, -2.7):
            q = np.zeros(robot.nq)
            q[0] = 0.03
            for i in range(n_seg):
                # Turn each segment's plane a little so segments differ.
                q[1 + 2 * i] = theta * np.cos(phi + 0.7 * i)
                q[2 + 2 * i] = theta * np.sin(phi + 0.7 * i)
            out.append(q)
    return out
