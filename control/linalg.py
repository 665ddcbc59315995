"""Small dense linear algebra without `numpy.linalg`'s per-call overhead.

`np.linalg.solve` spends ~3 µs per call on argument checks around a ~1 µs LAPACK gufunc;
the plant solves its 5×5 system every 1 ms step, so `solve` calls the gufunc directly
(numpy is pinned) and takes the checked public path only when that fails. `matvec` is the
product compiled code uses.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from control.jit import jit

try:
    from numpy.linalg._umath_linalg import solve1 as _solve1
except ImportError:  # a numpy without the private gufunc: the public path only
    _solve1 = None

Array = NDArray[np.float64]


def solve(A: Array, b: Array) -> Array:
    """x with A·x = b for float64 A (n, n) and b (n,); LinAlgError if A is singular."""
    if _solve1 is not None:
        x = _solve1(A, b, signature="dd->d")  # singular A: NaN and a RuntimeWarning
        if math.isfinite(x @ x):
            return x
    return np.linalg.solve(A, b)  # singular or non-finite: numpy's own error or result


@jit("f8[:](f8[:, :], f8[:])")
def matvec(A: Array, x: Array) -> Array:
    """A·x for compiled code (numba's `@` needs SciPy's BLAS; these are 3- to 17-vectors)."""
    out = np.zeros(A.shape[0])
    for r in range(A.shape[0]):
        acc = 0.0
        for k in range(A.shape[1]):
            acc += A[r, k] * x[k]
        out[r] = acc
    return out
