"""Fixtures of the Qualisys bridge's tests: a Zenoh peer recording the wire, always closed."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from sopra_qualisys_helpers import Wire


@pytest.fixture
def wire() -> Iterator[Wire]:
    w = Wire()
    try:
        yield w
    finally:
        w.close()
