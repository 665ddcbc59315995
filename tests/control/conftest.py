"""Shared fixtures for the control tests: the default arm and non-default arms built from it."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from sopra_control_helpers import ARMS, default_data, make_robot

from control.model import Robot


@pytest.fixture(scope="session", params=list(ARMS), ids=list(ARMS))
def arm(request: pytest.FixtureRequest) -> Robot:
    """Each test arm: default, 1, 3 and 4 segments, and 2 segments of 3 sections each."""
    n_segments, sections = ARMS[request.param]
    return make_robot(n_segments, sections)


@pytest.fixture(scope="session")
def robot() -> Robot:
    """The default robot (urdf/sopra.toml) through the public loader."""
    from control import load_robot

    return load_robot()


@pytest.fixture
def toml_data() -> dict[str, Any]:
    """A fresh mutable copy of the default TOML document."""
    return default_data()


@pytest.fixture
def rng() -> np.random.Generator:
    """Seeded generator so the random-configuration tests are reproducible."""
    return np.random.default_rng(20240613)
