"""control.linalg.solve: the fast path agrees with numpy's and a singular system still fails."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from control import linalg
from control.linalg import solve

finite = st.floats(-10.0, 10.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(arrays(np.float64, (5, 5), elements=finite), arrays(np.float64, (5,), elements=finite))
def test_solve_matches_numpy_on_spd_systems(R: np.ndarray, b: np.ndarray) -> None:
    A = R @ R.T + np.eye(5)  # symmetric positive definite, like an inertia matrix
    np.testing.assert_allclose(A @ solve(A, b), b, atol=1e-9)
    np.testing.assert_allclose(solve(A, b), np.linalg.solve(A, b), rtol=1e-12, atol=1e-12)


def test_fast_path_is_the_gufunc() -> None:
    # The speed-up is the point of the module: it must not silently fall back everywhere.
    assert linalg._solve1 is not None


def test_singular_system_raises_numpys_error() -> None:
    with pytest.warns(RuntimeWarning), pytest.raises(np.linalg.LinAlgError):
        solve(np.zeros((4, 4)), np.ones(4))


def test_sub_block_views_are_solved() -> None:
    A = np.diag([2.0, 3.0, 4.0, 5.0, 6.0])
    b = np.arange(5.0)
    np.testing.assert_allclose(solve(A[1:, 1:], b[1:]), b[1:] / np.diag(A)[1:])
