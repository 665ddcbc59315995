"""The compiler for the hot scalar math (numba, nopython mode).

The chain map and the pull-back of Pinocchio's terms to q-space run several times per
control step and per simulator step. Written as Python they cost 3–4× the Pinocchio calls
they feed, most of it interpreter and numpy call overhead on 5- and 17-element arrays;
compiled they cost about a tenth of those calls (docs/architecture.md, "Control loop").
Compiled code is cached beside the module (`__pycache__`), so only the first process after
an install or an edit compiles (seconds); later ones load it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import numba

F = TypeVar("F", bound=Callable[..., object])


def jit(function: F) -> F:
    """Compile `function` to machine code on its first call (types from that call).

    nogil: compiled code releases the GIL, so a thread in it never holds up another.
    No fastmath: results equal the Python expressions' to the last bit.
    """
    return numba.njit(cache=True, nogil=True)(function)  # type: ignore[no-any-return]
