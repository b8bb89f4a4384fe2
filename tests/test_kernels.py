"""The SE-ARD kernel: accuracy at small length scales against long double and the C library."""

from __future__ import annotations

import math

import numpy as np
import pytest

from greedygp import SparseGPRegressor, realtime
from greedygp.kernels import Hyperparameters, SquaredExponentialARD, squared_distances
from greedygp.model_file import ModelFileContents, OutputPredictor, encode_model
from greedygp.predictor import predict as predict_output

needs_c = pytest.mark.skipif(not realtime.is_available(), reason="C library greedygp_rt not built")


def exact_kernel(kernel: SquaredExponentialARD, Z1: np.ndarray, Z2: np.ndarray) -> np.ndarray:
    """sf2 exp(-||z1 - z2||^2 / 2) from exact differences in long double."""
    A, B = Z1.astype(np.longdouble), Z2.astype(np.longdouble)
    diff = A[:, None, :] - B[None, :, :]
    return np.longdouble(kernel.signal_var) * np.exp(-np.sum(diff * diff, axis=-1) / 2)


def clustered(rng, n: int, d: int, spread: float) -> np.ndarray:
    """Standardised-looking inputs with many pairs only ``spread`` apart."""
    centres = rng.standard_normal((max(n // 4, 1), d))
    return centres[rng.integers(0, centres.shape[0], n)] + spread * rng.standard_normal((n, d))


@pytest.mark.parametrize("ell, spread", [(1e-3, 1e-3), (1e-10, 1e-10), (0.05, 0.05), (0.3, 0.3)])
def test_kernel_matches_long_double_at_small_lengthscales(ell, spread):
    rng = np.random.default_rng(1)
    d = 21
    X = clustered(rng, 120, d, 0.1 * spread)
    kernel = SquaredExponentialARD(np.full(d, math.log(ell)), math.log(2.0))
    Z1, Z2 = kernel.scale(X[:80]), kernel.scale(X[80:])
    K = kernel.evaluate_scaled(Z1, Z2)
    ref = exact_kernel(kernel, Z1, Z2)
    assert np.count_nonzero(ref > 1e-3) > 10  # the test has close pairs
    # relative to each value, or to 1e-20 sf2 for values that cannot matter
    err = np.abs(K - ref) / np.maximum(ref, 1e-20 * kernel.signal_var)
    assert float(err.max()) < 1e-12, float(err.max())


def test_the_plain_gemm_formula_is_kept_at_ordinary_lengthscales():
    """No row qualifies for repair at sqrt(d): the result is the GEMM formula's, bit for bit."""
    rng = np.random.default_rng(2)
    d = 21
    Z1 = rng.standard_normal((50, d)) / math.sqrt(d)
    Z2 = rng.standard_normal((30, d)) / math.sqrt(d)
    gemm = np.maximum(
        (Z1 * Z1).sum(1)[:, None] + (Z2 * Z2).sum(1)[None, :] - 2.0 * Z1 @ Z2.T, 0.0
    )
    np.testing.assert_allclose(squared_distances(Z1, Z2), gemm, rtol=0, atol=1e-15)


def test_squared_distances_of_empty_and_float32_inputs():
    assert squared_distances(np.zeros((0, 3)), np.ones((4, 3))).shape == (0, 4)
    rng = np.random.default_rng(3)
    Z = (rng.standard_normal((20, 4)) * 1e3).astype(np.float32)
    D = squared_distances(Z, Z + np.float32(1e-1))
    assert D.dtype == np.float32
    exact = ((Z.astype(np.float64)[:, None] - (Z + np.float32(1e-1))[None]) ** 2).sum(-1)
    near = exact < 50
    np.testing.assert_allclose(D[near], exact[near], rtol=1e-5)


def test_defect4_a_point_next_to_an_active_point_gets_its_value_not_the_prior():
    """Issue 9, defect 4: ell = 1e-10 and a test point 5e-13 from an active point."""
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (60, 3))
    y = np.sin(3 * X[:, 0]) + X[:, 1]
    model = SparseGPRegressor(n_active=10, n_em_iter=0, lengthscale=1e-10, noise_var=1e-4)
    model.fit(X, y)
    active = model.active_set_[0][0]
    x = X[active] + 5e-13
    mean = model.predict(x[None])[0]
    # the exact answer: this point's kernel row is sf2 exp(-d2/2) with d2 from exact differences
    out = model.predictors_[0]
    z = (x - model.x_mean_) / model.x_scale_
    kernel = out.hyperparameters.kernel()
    k = exact_kernel(kernel, kernel.scale(z[None]), kernel.scale(out.active_inputs))[0]
    expected = out.y_mean + out.y_scale * float(np.sum(k * out.alpha.astype(np.longdouble)))
    assert abs(expected - out.y_mean) > 0.1  # far from the prior mean
    assert mean == pytest.approx(expected, rel=1e-12)


def random_predictor(rng, m: int, d: int, ell: float, spread: float) -> OutputPredictor:
    active = clustered(rng, m, d, spread)
    hyp = Hyperparameters.from_values(ell, 1.7, 0.01, d)
    K = hyp.kernel().evaluate(active, active) + 1e-8 * np.eye(m)
    L = np.linalg.cholesky(K)
    return OutputPredictor(hyp, active, rng.standard_normal(m), L, 2.0 * L, 0.3, 2.0)


@needs_c
@pytest.mark.parametrize("ell", [1e-3, 1e-10])
def test_python_and_c_agree_at_the_lengthscale_bounds(ell):
    """The documented agreement (docs/realtime.md) at EM's lower bound and far below it.

    Both implementations divide the inputs by the length scale before taking
    differences, and ``z = x / ell`` is rounded to ``eps |z|``: at ell = 1e-3 that
    is 1e-13 of a length scale and the two agree to the documented 1e-12; at
    ell = 1e-10 it is 1e-6 (for |x| ~ 1), which bounds what two implementations
    that scale first (with different roundings) can agree to. Each is also checked against exact
    differences of its own scaled inputs.
    """
    rng = np.random.default_rng(4)
    d, m = 21, 40
    out = random_predictor(rng, m, d, ell, 0.1 * ell)
    contents = ModelFileContents(np.zeros(d), np.ones(d), [out], {})
    tests = out.active_inputs[rng.integers(0, m, 30)] + ell * 0.1 * rng.standard_normal((30, d))
    with realtime.RealtimePredictor.from_bytes(encode_model(contents)) as rt:
        c_mean = np.array([rt.predict(x)[0] for x in tests])
    py_mean, _ = predict_output(out, tests)
    py_mean = out.y_mean + out.y_scale * py_mean
    kernel = out.hyperparameters.kernel()
    k = exact_kernel(kernel, kernel.scale(tests), kernel.scale(out.active_inputs))
    assert np.count_nonzero(k > 1e-3) >= 30  # every test point has a close active point
    terms = np.abs(k * out.alpha).sum(axis=1).astype(float)
    size = abs(out.y_mean) + out.y_scale * terms
    exact_mean = (out.y_mean + out.y_scale * (k * out.alpha).sum(axis=1)).astype(float)
    assert np.all(np.abs(py_mean - exact_mean) <= 1e-12 * size)
    if ell >= 1e-3:
        tolerance = 1e-12  # docs/realtime.md
    else:
        # the rounding of z = x / ell, in length scales, times the distances involved
        z_rounding = np.finfo(np.float64).eps * np.abs(tests).max() / ell
        tolerance = 8 * math.sqrt(d) * z_rounding
        assert tolerance < 1e-3
    assert np.all(np.abs(py_mean - c_mean) <= tolerance * size)


@pytest.mark.parametrize("kernel_name", ["matern52", "matern32"])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_matern_far_from_the_data_is_zero_not_nan(kernel_name, dtype):
    # 1e160-1e200 length scales apart the distance GEMM overflows (inf, or inf - inf =
    # nan) and the profile's polynomial times e^-s was inf * 0 = nan: predictions far
    # from the data were nan instead of the prior
    from greedygp import ExactGPRegressor
    from greedygp.kernels import kernel_class

    kernel = kernel_class(kernel_name)(np.zeros(2), 0.0)
    near = np.array([[0.0, 0.0], [1.0, -1.0]])
    far = np.array([[1e200, -1e200], [1e160, 0.0]])
    K, K_prime = kernel.evaluate_with_derivative(near.astype(dtype), far.astype(dtype))
    assert np.all(K == 0) and np.all(K_prime == 0)
    # below the cap nothing changes: the value at a moderate distance is the formula's
    s = math.sqrt(5.0 if kernel_name == "matern52" else 3.0) * 30.0
    poly = 1 + s + s * s / 3 if kernel_name == "matern52" else 1 + s
    value = kernel.evaluate(np.zeros((1, 2)), np.array([[30.0, 0.0]]))[0, 0]
    assert value == pytest.approx(poly * math.exp(-s), rel=1e-12)

    rng = np.random.default_rng(0)
    X = rng.standard_normal((40, 2))
    y = np.sin(X[:, 0])
    model = ExactGPRegressor(optimizer=None, kernel=kernel_name).fit(X, y)
    mean, std = model.predict(far, return_std=True)
    prior_mean, prior_std = model.predict(np.full((1, 2), 1e3), return_std=True)
    np.testing.assert_allclose(mean, prior_mean[0], rtol=1e-12)
    np.testing.assert_allclose(std, prior_std[0], rtol=1e-12)


@pytest.mark.parametrize("kernel_name", ["se", "matern52", "matern32"])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_a_point_far_out_is_itself_at_distance_zero_and_far_from_the_rest(kernel_name, dtype):
    # ~1e154 length scales from the origin ||z||^2 overflows and the distance GEMM gives
    # inf - inf = nan: SE gave nan for the pair of a point and itself (the covariance
    # return_cov=True gives), and nan for far pairs past ~1e308 (predictions nan without
    # an error); the Matern cap made the point's own kernel value 0 instead of sf2
    from greedygp import ExactGPRegressor
    from greedygp.kernels import kernel_class

    big = float(np.finfo(dtype).max) / 2
    far = np.array([[big, 0.0], [0.0, -big], [big / 1e10, big / 1e10]], dtype=dtype)
    near = np.array([[0.0, 0.0], [1.0, -1.0]], dtype=dtype)
    kernel = kernel_class(kernel_name)(np.zeros(2), math.log(2.0))
    np.testing.assert_array_equal(kernel.evaluate(far, far), 2.0 * np.eye(3))
    np.testing.assert_array_equal(kernel.evaluate(near, far), np.zeros((2, 3)))
    if dtype is np.float32:
        return
    rng = np.random.default_rng(0)
    X = rng.standard_normal((40, 2))
    model = ExactGPRegressor(optimizer=None, kernel=kernel_name).fit(X, np.sin(X[:, 0]))
    far = np.array([[1.7e308, 0.0], [0.0, -1.7e308], [1e200, 1e200]])
    mean, std = model.predict(far, return_std=True)
    _, cov = model.predict(far, return_cov=True)
    prior_mean, prior_std = model.predict(np.full((1, 2), 1e3), return_std=True)
    np.testing.assert_allclose(mean, prior_mean[0], rtol=1e-12)
    np.testing.assert_allclose(std, prior_std[0], rtol=1e-12)
    np.testing.assert_allclose(cov, prior_std[0] ** 2 * np.eye(3), rtol=1e-12, atol=0)
    samples = model.sample_y(far, 3)
    assert np.all(np.isfinite(samples))
