"""The compiler for the hot scalar math (numba, nopython mode).

The chain map, the pull-back of Pinocchio's terms to q-space and the controller's small
linear algebra run several times per control step and per simulator step. Written as Python
they cost several times the Pinocchio calls they feed, most of it interpreter and numpy call
overhead on 3- to 17-element arrays; compiled, a fraction of them (docs/architecture.md,
"Control loop").

Each function is compiled for one explicit signature when its module is imported, with
arrays of any layout (`f8[:]`): no call, whatever views it is given, ever compiles in a
control period. The machine code is cached beside the module (`__pycache__`), so only the
first import after an install or an edit compiles (seconds); later ones load it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import numba

F = TypeVar("F", bound=Callable[..., object])


def jit(signature: str) -> Callable[[F], F]:
    """Compile the decorated function now for `signature` (numba's notation, e.g.
    ``"f8[:](f8[:, :], f8[:])"``), to machine code that releases the GIL while it runs.

    No fastmath: results equal the Python expressions' up to the math library's rounding.
    """

    def compile_(function: F) -> F:
        return numba.njit(signature, cache=True, nogil=True)(function)  # type: ignore[no-any-return]

    return compile_
