"""greedygp._linalg: the recursive triangular solve against scipy's substitution."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import solve_triangular

from greedygp._linalg import solve_lower, solve_upper_from_lower


def lower_factor(rng: np.random.Generator, k: int) -> np.ndarray:
    """A well-conditioned random lower Cholesky factor (k, k)."""
    A = rng.standard_normal((k, k))
    return np.linalg.cholesky(A @ A.T / k + np.eye(k))


@pytest.mark.parametrize("k, r", [(256, 128), (300, 129), (1000, 200), (777, 513)])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_recursive_solve_matches_substitution(k, r, dtype):
    rng = np.random.default_rng(k + r)
    L = lower_factor(rng, k)
    R = rng.standard_normal((k, r))
    reference = solve_triangular(L, R, lower=True)
    X = solve_lower(L.astype(dtype), R.astype(dtype))
    assert X.dtype == dtype and X.shape == (k, r)
    eps = np.finfo(dtype).eps
    err = np.abs(X - reference).max() / np.abs(reference).max()
    assert err < 200 * eps, err
    # the residual is at rounding level, as for trsm
    residual = np.abs(L @ X.astype(np.float64) - R).max()
    assert residual < 100 * eps * k**0.5, residual


@pytest.mark.parametrize("k, r", [(256, 128), (300, 129), (1000, 200), (777, 513)])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_recursive_transposed_solve_matches_substitution(k, r, dtype):
    rng = np.random.default_rng(k * r)
    L = lower_factor(rng, k)
    R = rng.standard_normal((k, r))
    reference = solve_triangular(L, R, lower=True, trans="T")
    X = solve_upper_from_lower(L.astype(dtype), R.astype(dtype))
    assert X.dtype == dtype and X.shape == (k, r)
    eps = np.finfo(dtype).eps
    err = np.abs(X - reference).max() / np.abs(reference).max()
    assert err < 200 * eps, err
    residual = np.abs(L.T @ X.astype(np.float64) - R).max()
    assert residual < 100 * eps * k**0.5, residual


def test_solve_into_a_buffer_leaves_rhs_alone():
    rng = np.random.default_rng(5)
    L = lower_factor(rng, 400)
    R = rng.standard_normal((400, 300))
    R_before = R.copy()
    buffer = np.full((400, 300), np.nan)
    X = solve_lower(L, R, out=buffer)
    np.testing.assert_array_equal(R, R_before)
    np.testing.assert_allclose(X, solve_triangular(L, R, lower=True), rtol=0, atol=1e-12)
    # the buffer may be used again for another right-hand side
    X2 = solve_lower(L, 2.0 * R, out=buffer)
    np.testing.assert_allclose(X2, 2.0 * solve_triangular(L, R, lower=True), atol=1e-12)
