"""float32 working precision: against float64 and dense references, within dtype-keyed tolerances.

float32 runs the n-sized products (``V``, ``K_c``, ``W_c``) in single precision and
keeps factorisations and sums over rows in float64, so results agree with float64
to a few float32 ulps times the problem's conditioning: the tolerances below are
multiples of ``eps32 = 1.2e-7`` (the float64 tests use ~1e-10).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from reference import DenseDTC, smooth_problem
from reference_fitc import fitc_nll_dense

from greedygp import FITCRegressor, SparseGPRegressor
from greedygp._linalg import precision_for_factor, working_dtype
from greedygp.dtc import DTCState, negative_log_likelihood
from greedygp.em import m_step
from greedygp.fitc import fitc_nll, fitc_nll_and_grad
from greedygp.kernels import Hyperparameters


def rough_problem(n, seed=0, d=3):
    """Shorter length scales than smooth_problem, so that 40 active points are usable."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, d))
    f = np.sin(3 * X[:, 0]) * np.cos(2 * X[:, 1]) + 0.5 * np.sin(4 * X[:, 2])
    return X, f + 0.05 * rng.standard_normal(n)


EPS32 = float(np.finfo(np.float32).eps)
ELL = np.array([0.9, 1.3, 1.7])
SF2, SN2 = 1.4, 0.05


def hyp():
    return Hyperparameters.from_values(ELL, SF2, SN2, 3)


def test_working_dtype_accepts_only_the_two_precisions():
    assert working_dtype(None) == np.float64
    assert working_dtype("float32") == np.float32
    with pytest.raises(ValueError, match="float64' or 'float32"):
        working_dtype("float16")


def test_float32_state_matches_dense_dtc():
    X, y = smooth_problem(150)
    order = np.random.default_rng(0).permutation(150)[:40]
    state = DTCState(X, y, hyp(), capacity=40, dtype="float32")
    for start in range(0, 40, 8):
        state.insert(order[start : start + 8])
    assert state.V.dtype == np.float32 and state.L.dtype == np.float64
    ref = DenseDTC(X, y, state.active_set, ELL, SF2, SN2)
    scale = np.abs(ref.c).max()
    np.testing.assert_allclose(state.c, ref.c, atol=1e4 * EPS32 * scale)
    np.testing.assert_allclose(state.posterior_var, ref.s, atol=1e4 * EPS32 * SF2)
    np.testing.assert_allclose(state.negative_log_likelihood(), ref.nll(), rtol=1e3 * EPS32)
    # the rebuild too
    state.rebuild(hyp(), block_size=16)
    np.testing.assert_allclose(state.c, ref.c, atol=1e4 * EPS32 * scale)


def test_float32_nll_and_gradient_match_float64_and_dense():
    X, y = smooth_problem(200)
    active = np.arange(0, 200, 5)
    theta = hyp().to_vector() + np.random.default_rng(1).normal(0, 0.1, 5)
    nll64, g64 = negative_log_likelihood(theta, X, y, active, chunk_size=64)
    nll32, g32 = negative_log_likelihood(theta, X, y, active, chunk_size=64, dtype="float32")
    h = Hyperparameters.from_vector(theta)
    dense = DenseDTC(X, y, active, h.lengthscale, h.signal_var, h.noise_var).nll()
    np.testing.assert_allclose(nll64, dense, rtol=1e-10)
    np.testing.assert_allclose(nll32, dense, rtol=1e3 * EPS32)
    np.testing.assert_allclose(g32, g64, atol=1e4 * EPS32 * np.abs(g64).max())


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_float32_nll_of_a_well_conditioned_set_stays_float32():
    # the set above: smallest pivot above sqrt(eps32) sf2, so no float64 fallback
    X, y = smooth_problem(200)
    theta = hyp().to_vector()
    nll32, _ = negative_log_likelihood(theta, X, y, np.arange(0, 200, 5), dtype="float32")
    nll64, _ = negative_log_likelihood(theta, X, y, np.arange(0, 200, 5))
    assert nll32 != nll64  # really computed in float32


def test_float32_nll_of_an_ill_conditioned_set_runs_in_float64_and_warns():
    # two active points 1e-3 length scales apart: pivot ~1e-6 sf2, below sqrt(eps32) sf2,
    # where float32's L^-1 K would lose the gradient
    X, y = smooth_problem(200)
    X = X.copy()
    X[1] = X[0] + 1e-3 * ELL
    active = np.arange(0, 200, 1)[:40]
    theta = hyp().to_vector()
    with pytest.warns(RuntimeWarning, match="float32 cannot hold this active set"):
        nll32, g32 = negative_log_likelihood(theta, X, y, active, dtype="float32")
    nll64, g64 = negative_log_likelihood(theta, X, y, active)
    assert nll32 == nll64
    np.testing.assert_array_equal(g32, g64)


def test_the_float32_fallback_in_an_m_step_warns_at_the_caller():
    # the evaluation runs inside SciPy's L-BFGS-B: a fixed stacklevel pointed into greedygp
    X, y = smooth_problem(200)
    X = X.copy()
    X[1] = X[0] + 1e-3 * ELL
    with pytest.warns(RuntimeWarning, match="float32 cannot hold this active set") as record:
        m_step(X, y, np.arange(40), hyp(), max_iter=2, chunk_size=64, dtype="float32")
    assert record and {w.filename for w in record} == {__file__}


def test_float32_fitc_nll_and_gradient_match_float64_and_dense():
    rng = np.random.default_rng(2)
    X = rng.normal(size=(120, 3))
    y = np.sin(X @ rng.normal(size=3)) + 0.1 * rng.normal(size=120)
    Z = rng.normal(size=(10, 3))
    h = hyp()
    dense = fitc_nll_dense(h, Z, X, y)
    nll64, t64, z64 = fitc_nll_and_grad(h, Z, X, y, chunk_size=32)
    nll32, t32, z32 = fitc_nll_and_grad(h, Z, X, y, chunk_size=32, dtype="float32")
    np.testing.assert_allclose(nll64, dense, rtol=1e-10)
    np.testing.assert_allclose(nll32, dense, rtol=1e3 * EPS32)
    np.testing.assert_allclose(fitc_nll(h, Z, X, y, dtype="float32"), dense, rtol=1e3 * EPS32)
    np.testing.assert_allclose(t32, t64, atol=1e4 * EPS32 * np.abs(t64).max())
    np.testing.assert_allclose(z32, z64, atol=1e4 * EPS32 * np.abs(z64).max())


def test_float32_m_step_matches_float64():
    X, y = rough_problem(300, seed=7)
    active = np.arange(0, 300, 6)
    start = Hyperparameters.from_values(1.0, 1.0, 0.1, 3)
    h64, before64, after64, ok64 = m_step(X, y, active, start, max_iter=4, chunk_size=64)
    h32, before32, after32, ok32 = m_step(
        X, y, active, start, max_iter=4, chunk_size=64, dtype="float32"
    )
    assert ok64 and ok32
    np.testing.assert_allclose(before32, before64, rtol=1e3 * EPS32)
    np.testing.assert_allclose(after32, after64, rtol=1e3 * EPS32)
    np.testing.assert_allclose(h32.to_vector(), h64.to_vector(), atol=1e-3)


def nmse(model, X, Y):
    return np.mean((model.predict(X) - Y) ** 2, axis=0) / np.var(Y, axis=0)


@pytest.mark.parametrize("batch_size", [1, 8])
def test_float32_estimator_is_as_accurate_as_float64(batch_size):
    X, y = rough_problem(500, seed=3)
    Y = np.column_stack([y, np.cos(3 * X[:, 1])])
    Xt, yt = rough_problem(200, seed=4)
    Yt = np.column_stack([yt, np.cos(3 * Xt[:, 1])])
    kwargs = dict(n_active=60, batch_size=batch_size, n_em_iter=3, random_state=0)
    f64 = SparseGPRegressor(**kwargs).fit(X, Y)
    f32 = SparseGPRegressor(dtype="float32", **kwargs).fit(X, Y)
    assert np.all(nmse(f32, Xt, Yt) <= 1.1 * nmse(f64, Xt, Yt) + 2e-3)


def test_float32_fitc_estimator_is_as_accurate_as_float64():
    X, y = rough_problem(400, seed=5)
    Xt, yt = rough_problem(150, seed=6)
    kwargs = dict(n_active=30, n_steps=40, random_state=0)
    f64 = FITCRegressor(**kwargs).fit(X, y)
    f32 = FITCRegressor(dtype="float32", **kwargs).fit(X, y)
    assert nmse(f32, Xt, yt) <= 1.1 * nmse(f64, Xt, yt) + 2e-3


@pytest.mark.parametrize("estimator", [SparseGPRegressor, FITCRegressor])
def test_unknown_dtype_is_rejected(estimator):
    X, y = smooth_problem(50)
    with pytest.raises(ValueError, match="'dtype' parameter of \\w+ must be a str among"):
        estimator(dtype="float16").fit(X, y)


def test_one_float32_rule_keyed_by_dtype():
    """precision_for_factor: float32 while p_min >= sqrt(eps32) sf2, float64 otherwise."""
    sf2 = 2.5
    threshold = np.sqrt(EPS32) * sf2
    for p_min, expected in ((1.01 * threshold, np.float32), (0.99 * threshold, np.float64)):
        factor = np.diag(np.sqrt([sf2, p_min, 0.5 * sf2]))
        assert precision_for_factor(np.dtype(np.float32), factor, sf2) == expected
    # float64 is never changed, however small the pivot
    tiny = np.diag([1.0, 1e-12])
    assert precision_for_factor(np.dtype(np.float64), tiny, 1.0) == np.float64


@pytest.mark.parametrize("r2, falls_back", [(2e-4, True), (6e-4, False)])
def test_dtc_and_fitc_fall_back_on_the_same_active_set(r2, falls_back):
    """Two active points r^2 length scales apart: pivot ~ r^2 sf2 for SE, so 2e-4 sf2 is
    below sqrt(eps32) sf2 = 3.5e-4 sf2 for both models (FITC's former rule kept float32
    down to 1.2e-4 sf2) and 6e-4 sf2 is above it for both."""
    X, y = smooth_problem(200)
    X = X.copy()
    X[1] = X[0] + np.sqrt(r2 / 3.0) * ELL  # ||(x1 - x0) / ell||^2 = r2
    active = np.array([0, 1, 50, 100, 150])
    h = hyp()
    L = np.linalg.cholesky(h.kernel().evaluate(X[active], X[active]))
    pivots = np.diag(L) ** 2 / SF2
    assert pivots.min() == pytest.approx(r2, rel=0.05) and np.sort(pivots)[1] > 1e-2
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        nll32, _ = negative_log_likelihood(h.to_vector(), X, y, active, dtype="float32")
        fitc32, _, _ = fitc_nll_and_grad(h, X[active], X, y, dtype="float32")
    messages = [str(w.message) for w in caught]
    dtc_warned = any("float32 cannot hold this active set" in text for text in messages)
    fitc_warned = any("ran in float64 instead of float32" in text for text in messages)
    assert dtc_warned == fitc_warned == falls_back, messages
    nll64, _ = negative_log_likelihood(h.to_vector(), X, y, active)
    fitc64, _, _ = fitc_nll_and_grad(h, X[active], X, y)
    assert (nll32 == nll64) == falls_back
    assert (fitc32 == fitc64) == falls_back
