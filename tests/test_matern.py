"""The stationary ARD kernels (SE, Matern-5/2, Matern-3/2) against dense formulas and
finite differences, through the model file and the C predictor."""

from __future__ import annotations

import math

import numpy as np
import pytest

from greedygp import realtime
from greedygp.kernels import (
    KERNELS,
    Hyperparameters,
    Matern32ARD,
    Matern52ARD,
    SquaredExponentialARD,
    kernel_class,
)
from greedygp.model_file import ModelFileContents, ModelFileError, decode_model, encode_model
from greedygp.predictor import OutputPredictor
from greedygp.predictor import predict as predict_output

needs_c = pytest.mark.skipif(not realtime.is_available(), reason="C library greedygp_rt not built")
ALL_KERNELS = sorted(KERNELS)


def dense_kernel(name: str, X1: np.ndarray, X2: np.ndarray, ell: np.ndarray, sf2: float):
    """The textbook formulas by explicit differences in long double."""
    A = X1.astype(np.longdouble) / ell.astype(np.longdouble)
    B = X2.astype(np.longdouble) / ell.astype(np.longdouble)
    diff = A[:, None, :] - B[None, :, :]
    r2 = np.sum(diff * diff, axis=-1)
    r = np.sqrt(r2)
    sf2 = np.longdouble(sf2)
    if name == "se":
        return sf2 * np.exp(-r2 / 2)
    if name == "matern52":
        s = np.sqrt(np.longdouble(5)) * r
        return sf2 * (1 + s + s * s / 3) * np.exp(-s)
    if name == "matern32":
        s = np.sqrt(np.longdouble(3)) * r
        return sf2 * (1 + s) * np.exp(-s)
    raise AssertionError(name)


def clustered(rng, n: int, d: int, spread: float) -> np.ndarray:
    centres = rng.standard_normal((max(n // 4, 1), d))
    return centres[rng.integers(0, centres.shape[0], n)] + spread * rng.standard_normal((n, d))


def test_registry_names_classes_and_file_ids():
    assert KERNELS == {"se": SquaredExponentialARD, "matern52": Matern52ARD,
                       "matern32": Matern32ARD}
    assert [KERNELS[k].file_id for k in ("se", "matern52", "matern32")] == [1, 2, 3]
    with pytest.raises(ValueError, match="unknown kernel 'rbf'"):
        kernel_class("rbf")
    with pytest.raises(ValueError, match="unknown kernel"):
        Hyperparameters(np.zeros(2), 0.0, 0.0, "matern")


def test_hyperparameters_know_their_kernel():
    hyp = Hyperparameters.from_values([1.0, 2.0], 1.5, 0.1, 2, "matern52")
    assert isinstance(hyp.kernel(), Matern52ARD)
    moved = hyp.with_vector(hyp.to_vector() + 0.1)
    assert moved.kernel_name == "matern52"
    np.testing.assert_allclose(moved.to_vector(), hyp.to_vector() + 0.1)
    assert Hyperparameters.from_vector(hyp.to_vector()).kernel_name == "se"
    assert isinstance(Hyperparameters(np.zeros(2), 0.0, 0.0).kernel(), SquaredExponentialARD)


@pytest.mark.parametrize("name", ALL_KERNELS)
def test_kernel_matches_the_dense_formula(name):
    rng = np.random.default_rng(0)
    d = 4
    X1, X2 = rng.standard_normal((25, d)), rng.standard_normal((17, d))
    X2[:3] = X1[:3]  # r = 0 pairs
    ell, sf2 = rng.uniform(0.4, 2.0, d), 1.7
    kernel = kernel_class(name)(np.log(ell), math.log(sf2))
    ref = dense_kernel(name, X1, X2, ell, sf2)
    np.testing.assert_allclose(kernel.evaluate(X1, X2), ref.astype(float), rtol=1e-13, atol=0)
    K, K_prime = kernel.evaluate_with_derivative(X1, X2)
    np.testing.assert_allclose(K, ref.astype(float), rtol=1e-13, atol=0)
    assert (K_prime is K) == (name == "se")
    np.testing.assert_allclose(kernel.diag(X1), sf2)
    # K' = -2 dk/dr^2 from a central difference of the dense formula in r^2 (scaling ell)
    h = 1e-6
    up = dense_kernel(name, X1, X2, ell * math.exp(-h / 2), sf2)  # r^2 * e^h
    down = dense_kernel(name, X1, X2, ell * math.exp(h / 2), sf2)
    r2 = np.sum((X1[:, None] / ell - X2[None] / ell) ** 2, axis=-1)
    d_dr2 = (up - down).astype(float) / np.maximum(r2 * 2 * math.sinh(h), 1e-300)
    far = r2 > 1e-3
    np.testing.assert_allclose(K_prime[far], -2 * d_dr2[far], rtol=1e-6)
    at_zero = {"se": sf2, "matern52": 5 / 3 * sf2, "matern32": 3 * sf2}[name]
    # Matern-3/2's K' = 3 sf2 exp(-sqrt(3 r^2)) has a kink at r = 0, so the GEMM's rounding of
    # r^2 ~ eps ||z||^2 moves it by ~sqrt(eps): 1e-7 relative, harmless for a gradient
    rtol = 1e-6 if name == "matern32" else 1e-14
    np.testing.assert_allclose(K_prime[np.arange(3), np.arange(3)], at_zero, rtol=rtol)


@pytest.mark.parametrize("name", ALL_KERNELS)
@pytest.mark.parametrize("ell, spread", [(1e-3, 1e-3), (1e-10, 1e-10), (0.3, 0.3)])
def test_kernel_matches_long_double_at_small_lengthscales(name, ell, spread):
    """The close-pair repair of squared_distances is tuned to each kernel's profile."""
    rng = np.random.default_rng(1)
    d = 21
    X = clustered(rng, 120, d, 0.1 * spread)
    kernel = kernel_class(name)(np.full(d, math.log(ell)), math.log(2.0))
    Z1, Z2 = kernel.scale(X[:80]), kernel.scale(X[80:])
    K = kernel.evaluate_scaled(Z1, Z2)
    # exact differences of the same scaled inputs (x / ell itself rounds by eps |x| / ell)
    ref = dense_kernel(name, Z1, Z2, np.ones(d), 2.0)
    assert np.count_nonzero(ref > 1e-3) > 10
    err = np.abs(K - ref) / np.maximum(ref, 1e-20 * kernel.signal_var)
    assert float(err.max()) < 1e-12, float(err.max())


def weighted_sum(name: str, theta: np.ndarray, W: np.ndarray, X1, X2) -> float:
    kernel = kernel_class(name)(theta[:-1], theta[-1])
    return float(np.sum(W * kernel.evaluate(X1, X2)))


@pytest.mark.parametrize("name", ALL_KERNELS)
def test_contracted_hyper_and_input_gradients_match_finite_differences(name):
    rng = np.random.default_rng(2)
    d = 3
    X1, X2 = rng.standard_normal((9, d)), rng.standard_normal((7, d))
    X2[0] = X1[0]  # an r = 0 pair: its input derivative is 0 for every kernel here
    W = rng.standard_normal((9, 7))
    theta = np.concatenate([np.log(rng.uniform(0.5, 2.0, d)), [0.3]])
    kernel = kernel_class(name)(theta[:-1], theta[-1])
    K, K_prime = kernel.evaluate_with_derivative(X1, X2)
    E, E_prime = kernel.weighted(W, K, K_prime)
    grad = kernel.contract_hyper_gradient(E, X1, X2, E_prime)
    h = 1e-6
    fd = np.array([
        (weighted_sum(name, theta + h * e, W, X1, X2)
         - weighted_sum(name, theta - h * e, W, X1, X2)) / (2 * h)
        for e in np.eye(d + 1)
    ])
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-8)
    g_x = kernel.contract_input_gradient(E_prime, X1, X2)
    fd_x = np.zeros_like(X1)
    for i in range(X1.shape[0]):
        for k in range(d):
            step = np.zeros_like(X1)
            step[i, k] = h
            fd_x[i, k] = (weighted_sum(name, theta, W, X1 + step, X2)
                          - weighted_sum(name, theta, W, X1 - step, X2)) / (2 * h)
    # Matern-3/2 is not differentiable twice at r = 0, but once: the FD is still exact to O(h)
    np.testing.assert_allclose(g_x, fd_x, rtol=1e-5, atol=1e-6)


def test_matern_contraction_without_derivative_weights_is_refused():
    kernel = Matern52ARD(np.zeros(2), 0.0)
    X = np.eye(2)
    with pytest.raises(ValueError, match="pass E_prime"):
        kernel.contract_hyper_gradient(kernel.evaluate(X, X), X, X)
    # SE: E' = E is exact and allowed
    se = SquaredExponentialARD(np.zeros(2), 0.0)
    K = se.evaluate(X, X)
    np.testing.assert_array_equal(se.contract_hyper_gradient(K, X, X),
                                  se.contract_hyper_gradient(K, X, X, K))


def random_predictor(rng, name: str, m: int, d: int, ell: float, spread: float) -> OutputPredictor:
    active = clustered(rng, m, d, spread)
    hyp = Hyperparameters.from_values(ell * rng.uniform(0.7, 1.4, d), 1.7, 0.01, d, name)
    K = hyp.kernel().evaluate(active, active) + 1e-8 * np.eye(m)
    L = np.linalg.cholesky(K)
    V = 0.3 * rng.standard_normal((m, 3 * m))
    L_M = np.linalg.cholesky(hyp.noise_var * np.eye(m) + V @ V.T)
    return OutputPredictor(hyp, active, rng.standard_normal(m), L, L_M, 0.3, 2.0)


@pytest.mark.parametrize("name", ALL_KERNELS)
def test_model_file_round_trip_keeps_the_kernel(name):
    rng = np.random.default_rng(3)
    out = random_predictor(rng, name, 12, 3, 1.0, 1.0)
    blob = encode_model(ModelFileContents(np.zeros(3), np.ones(3), [out, out], {}))
    assert int.from_bytes(blob[24:28], "little") == KERNELS[name].file_id
    back = decode_model(blob)
    for o in back.outputs:
        assert o.hyperparameters.kernel_name == name
        np.testing.assert_array_equal(o.hyperparameters.to_vector(),
                                      out.hyperparameters.to_vector())


def test_model_file_refuses_mixed_and_unknown_kernels():
    rng = np.random.default_rng(4)
    se = random_predictor(rng, "se", 5, 2, 1.0, 1.0)
    matern = random_predictor(rng, "matern52", 5, 2, 1.0, 1.0)
    with pytest.raises(ValueError, match="one kernel for all outputs"):
        encode_model(ModelFileContents(np.zeros(2), np.ones(2), [se, matern], {}))
    blob = bytearray(encode_model(ModelFileContents(np.zeros(2), np.ones(2), [matern], {})))
    blob[24:28] = (4).to_bytes(4, "little")
    import zlib

    blob[-8:-4] = (zlib.crc32(bytes(blob[:-8])) & 0xFFFFFFFF).to_bytes(4, "little")
    with pytest.raises(ModelFileError, match="unknown kernel id 4"):
        decode_model(bytes(blob))
    if realtime.is_available():
        with pytest.raises(realtime.RealtimeError, match="unknown kernel id 4"):
            realtime.RealtimePredictor.from_bytes(bytes(blob))


@needs_c
@pytest.mark.parametrize("name", ALL_KERNELS)
@pytest.mark.parametrize("ell", [1.0, 1e-3])
def test_c_predictor_equals_python(name, ell):
    """The documented agreement (docs/realtime.md): 1e-12 of the summed terms for the mean,
    1e-12 y_scale^2 (sf2 + sn2) for the variances."""
    rng = np.random.default_rng(5)
    d, m = 6, 40
    out = random_predictor(rng, name, m, d, ell, 0.3 * ell)
    x_mean, x_scale = rng.standard_normal(d), rng.uniform(0.5, 2.0, d)
    contents = ModelFileContents(x_mean, x_scale, [out], {})
    Z = out.active_inputs[rng.integers(0, m, 30)] + 0.3 * ell * rng.standard_normal((30, d))
    Z[0] = out.active_inputs[0]  # r = 0
    X = x_mean + x_scale * Z
    mean, var = predict_output(out, Z, return_var=True)
    assert var is not None
    with realtime.RealtimePredictor.from_bytes(encode_model(contents)) as rt:
        c = [rt.predict(x, variance=True) for x in X]
    c_mean = np.array([r[0][0] for r in c])
    c_latent = np.array([r[1][0] for r in c])
    c_noisy = np.array([r[2][0] for r in c])
    k = out.hyperparameters.kernel().evaluate(Z, out.active_inputs)
    size = abs(out.y_mean) + out.y_scale * np.abs(k) @ np.abs(out.alpha)
    np.testing.assert_array_less(np.abs(c_mean - (out.y_mean + out.y_scale * mean)),
                                 1e-12 * size + 1e-300)
    hyp = out.hyperparameters
    vscale = out.y_scale**2 * (hyp.signal_var + hyp.noise_var)
    np.testing.assert_allclose(c_latent, out.y_scale**2 * var, rtol=0, atol=1e-12 * vscale)
    np.testing.assert_allclose(c_noisy - c_latent, out.y_scale**2 * hyp.noise_var,
                               rtol=1e-12)


# ------------------------------------------------------------------ the models
def _data(n: int = 120, d: int = 3, seed: int = 0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d)) * np.array([1.0, 2.0, 0.5])[:d]
    # a kink (|x|) that the SE kernel's smoothness fits worse than a Matern
    y = np.abs(X[:, 0]) + 0.3 * X[:, 1] + 0.1 * rng.normal(size=n)
    return X, y, rng.normal(size=(40, d))


def central_differences(f, theta: np.ndarray, h: float = 1e-5) -> np.ndarray:
    return np.array([(f(theta + h * e) - f(theta - h * e)) / (2 * h) for e in np.eye(theta.size)])


@pytest.mark.parametrize("nu, name", [(2.5, "matern52"), (1.5, "matern32")])
def test_exact_gp_equals_sklearn_matern_ard(nu, name):
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

    from greedygp import ExactGPRegressor
    from greedygp.exact import exact_nll_and_grad

    X, y, Xt = _data()
    ell, sf2, sn2 = np.array([1.1, 2.3, 0.7]), 1.7, 0.02
    ours = ExactGPRegressor(optimizer=None, lengthscale=ell, signal_var=sf2, noise_var=sn2,
                            kernel=name, standardize=False).fit(X, y)
    ref = GaussianProcessRegressor(
        ConstantKernel(sf2, "fixed") * Matern(ell, "fixed", nu=nu) + WhiteKernel(sn2, "fixed"),
        alpha=0.0, optimizer=None,
    ).fit(X, y)
    mu_r, std_r = ref.predict(Xt, return_std=True)
    mu, std = ours.predict(Xt, return_std=True, include_noise=True)
    np.testing.assert_allclose(mu, mu_r, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(std, std_r, rtol=1e-8)
    hyp = ours.predictors_[0].hyperparameters
    assert hyp.kernel_name == name
    nll, grad = exact_nll_and_grad(hyp, X, y)
    assert -nll == pytest.approx(ref.log_marginal_likelihood_value_, rel=1e-10)
    # sklearn's gradient is in log(sf2), log(ell), log(sn2) order: ConstantKernel, Matern, White
    free = GaussianProcessRegressor(
        ConstantKernel(sf2) * Matern(ell, nu=nu) + WhiteKernel(sn2), alpha=0.0, optimizer=None
    ).fit(X, y)
    lml, g_ref = free.log_marginal_likelihood(free.kernel_.theta, eval_gradient=True)
    assert -nll == pytest.approx(lml, rel=1e-10)
    np.testing.assert_allclose(-grad, np.concatenate([g_ref[1:4], [g_ref[0]], [g_ref[4]]]),
                               rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("name", ALL_KERNELS)
def test_exact_nll_gradient_matches_finite_differences(name):
    from greedygp.exact import exact_nll_and_grad

    X, y, _ = _data(n=50)
    hyp = Hyperparameters(np.log([0.9, 1.5, 0.8]), 0.2, float(np.log(0.05)), name)
    _, grad = exact_nll_and_grad(hyp, X, y)
    fd = central_differences(lambda t: exact_nll_and_grad(hyp.with_vector(t), X, y)[0],
                             hyp.to_vector())
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-7)


def test_exact_gp_fits_a_matern_model_and_saves_it(tmp_path):
    import greedygp
    from greedygp import ExactGPRegressor

    X, y, Xt = _data(n=150)
    model = ExactGPRegressor(kernel="matern52", max_iter=30, random_state=0).fit(X, y)
    assert model.predictors_[0].hyperparameters.kernel_name == "matern52"
    path = tmp_path / "m.ggp"
    model.save(path)
    loaded = greedygp.load(path)
    np.testing.assert_allclose(loaded.predict(Xt), model.predict(Xt), rtol=1e-12, atol=1e-12)
    assert loaded.predictors_[0].hyperparameters.kernel_name == "matern52"
    with pytest.raises(ValueError, match="kernel"):
        ExactGPRegressor(kernel="rbf").fit(X, y)


def dense_kernel_matrix(hyp: Hyperparameters, X1: np.ndarray, X2: np.ndarray) -> np.ndarray:
    return dense_kernel(hyp.kernel_name, X1, X2, hyp.lengthscale, hyp.signal_var).astype(float)


def gaussian_nll(y: np.ndarray, cov: np.ndarray) -> float:
    L = np.linalg.cholesky(cov)
    a = np.linalg.solve(L, y)
    return float(0.5 * a @ a + np.sum(np.log(np.diag(L))) + 0.5 * y.size * math.log(2 * math.pi))


def _sparse_problem(name: str, n: int = 40, m: int = 8, d: int = 3, seed: int = 0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d))
    y = np.abs(X[:, 0]) + np.sin(X[:, 1]) + 0.1 * rng.normal(size=n)
    hyp = Hyperparameters(np.log(rng.uniform(0.8, 2.0, d)), float(np.log(1.3)),
                          float(np.log(0.05)), name)
    return X, y, rng.normal(size=(m, d)), hyp


@pytest.mark.parametrize("name", ALL_KERNELS)
@pytest.mark.parametrize("chunk", [7, 8192])
def test_dtc_nll_equals_dense_and_its_gradient_finite_differences(name, chunk):
    from greedygp.dtc import negative_log_likelihood

    X, y, _, hyp = _sparse_problem(name)
    active = np.arange(0, 40, 5)
    K_nI = dense_kernel_matrix(hyp, X, X[active])
    Q = K_nI @ np.linalg.solve(dense_kernel_matrix(hyp, X[active], X[active]), K_nI.T)
    dense = gaussian_nll(y, Q + hyp.noise_var * np.eye(X.shape[0]))

    def nll(theta: np.ndarray) -> float:
        return negative_log_likelihood(theta, X, y, active, chunk_size=chunk, kernel_name=name)[0]

    value, grad = negative_log_likelihood(hyp.to_vector(), X, y, active, chunk_size=chunk,
                                          kernel_name=name)
    assert value == pytest.approx(dense, rel=1e-9)
    np.testing.assert_allclose(grad, central_differences(nll, hyp.to_vector()),
                               rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", ALL_KERNELS)
def test_fitc_nll_gradients_match_finite_differences(name):
    from greedygp.fitc import KMM_JITTER, fitc_nll, fitc_nll_and_grad

    X, y, Z, hyp = _sparse_problem(name, n=30, m=6, d=2, seed=1)
    # the dense FITC NLL of this kernel: Q + diag(K - Q) + sn2 I
    K_mm = dense_kernel_matrix(hyp, Z, Z) + KMM_JITTER * hyp.signal_var * np.eye(6)
    K_mn = dense_kernel_matrix(hyp, Z, X)
    Q = K_mn.T @ np.linalg.solve(K_mm, K_mn)
    C = Q + np.diag(hyp.signal_var - np.diag(Q)) + hyp.noise_var * np.eye(30)
    nll, g_theta, g_Z = fitc_nll_and_grad(hyp, Z, X, y, chunk_size=7)
    assert nll == pytest.approx(gaussian_nll(y, C), rel=1e-9)
    fd_theta = central_differences(lambda t: fitc_nll(hyp.with_vector(t), Z, X, y),
                                   hyp.to_vector(), h=1e-6)
    np.testing.assert_allclose(g_theta, fd_theta, rtol=1e-5, atol=1e-6)
    fd_Z = central_differences(lambda z: fitc_nll(hyp, z.reshape(Z.shape), X, y),
                               Z.ravel(), h=1e-6).reshape(Z.shape)
    np.testing.assert_allclose(g_Z, fd_Z, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", ["matern52", "matern32"])
def test_active_set_of_all_points_is_the_exact_gp(name):
    from greedygp import ExactGPRegressor, SparseGPRegressor

    X, y, Xt = _data(n=60)
    settings = dict(lengthscale=[1.1, 2.3, 0.7], signal_var=1.7, noise_var=0.05, kernel=name)
    sparse = SparseGPRegressor(n_active=60, n_em_iter=0, batch_size=8, **settings).fit(X, y)
    exact = ExactGPRegressor(optimizer=None, **settings).fit(X, y)
    assert sparse.n_active_.tolist() == [60]
    mu_s, std_s = sparse.predict(Xt, return_std=True)
    mu_e, std_e = exact.predict(Xt, return_std=True)
    np.testing.assert_allclose(mu_s, mu_e, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(std_s, std_e, rtol=1e-5, atol=1e-8)


@pytest.mark.parametrize("estimator", ["SparseGPRegressor", "FITCRegressor"])
def test_sparse_estimators_fit_save_and_predict_in_c(estimator, tmp_path):
    import greedygp

    X, y, Xt = _data(n=300)
    cls = getattr(greedygp, estimator)
    kwargs = (dict(n_active=40, n_em_iter=2, batch_size=8) if estimator == "SparseGPRegressor"
              else dict(n_active=15, n_steps=20))
    model = cls(kernel="matern52", random_state=0, **kwargs).fit(X, y)
    assert model.predictors_[0].hyperparameters.kernel_name == "matern52"
    assert model.get_params()["kernel"] == "matern52"
    path = tmp_path / "m.ggp"
    model.save(path)
    assert int.from_bytes(path.read_bytes()[24:28], "little") == 2
    loaded = greedygp.load(path)
    assert loaded.get_params()["kernel"] == "matern52"
    np.testing.assert_allclose(loaded.predict(Xt), model.predict(Xt), rtol=1e-12, atol=1e-12)
    if realtime.is_available():
        mean, std = model.predict(Xt, return_std=True)
        with realtime.RealtimePredictor.load(path) as rt:
            got = [rt.predict(x, variance=True) for x in Xt]
        np.testing.assert_allclose([g[0][0] for g in got], mean, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(np.sqrt([g[1][0] for g in got]), std, rtol=1e-6, atol=1e-8)
    with pytest.raises(ValueError, match="kernel"):
        cls(kernel="periodic", **kwargs).fit(X, y)


def test_partial_fit_and_online_m_step_keep_the_kernel():
    from greedygp import SparseGPRegressor

    X, y, Xt = _data(n=400)
    model = SparseGPRegressor(n_active=30, n_em_iter=1, batch_size=8, kernel="matern52",
                              buffer_size=200, random_state=0).fit(X[:200], y[:200])
    model.partial_fit(X[200:], y[200:])
    assert model.predictors_[0].hyperparameters.kernel_name == "matern52"
    before = model.predictors_[0].hyperparameters.to_vector()
    model.online_m_step(max_iter=5)
    hyp = model.predictors_[0].hyperparameters
    assert hyp.kernel_name == "matern52"
    assert not np.array_equal(hyp.to_vector(), before)  # the M-step moved them
    assert np.all(np.isfinite(model.predict(Xt)))
