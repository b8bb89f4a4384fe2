"""FITC against dense references, finite differences and the model-file formula."""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest
from reference_fitc import exact_gp_dense, fitc_nll_dense, fitc_predict_dense

from greedygp._linalg import tolerances
from greedygp.estimator import FITCRegressor
from greedygp.fitc import fitc_fit_state, fitc_nll, fitc_nll_and_grad
from greedygp.kernels import Hyperparameters
from greedygp.model_file import decode_model, encode_model
from greedygp.predictor import predict


def _problem(n=40, m=7, d=3, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d))
    y = np.sin(X @ rng.normal(size=d)) + 0.1 * rng.normal(size=n)
    Z = rng.normal(size=(m, d))
    hyp = Hyperparameters(
        np.log(rng.uniform(0.8, 2.0, size=d)), float(np.log(1.3)), float(np.log(0.05))
    )
    return X, y, Z, hyp


@pytest.mark.parametrize("chunk", [5, 4096])
def test_nll_equals_dense_gaussian_density(chunk):
    X, y, Z, hyp = _problem()
    dense = fitc_nll_dense(hyp, Z, X, y)
    assert fitc_nll(hyp, Z, X, y, chunk_size=chunk) == pytest.approx(dense, rel=1e-10)
    nll, _, _ = fitc_nll_and_grad(hyp, Z, X, y, chunk_size=chunk)
    assert nll == pytest.approx(dense, rel=1e-10)


@pytest.mark.parametrize("chunk", [6, 4096])
def test_gradient_matches_finite_differences(chunk):
    X, y, Z, hyp = _problem(n=30, m=6, d=2, seed=1)
    _, g_t, g_Z = fitc_nll_and_grad(hyp, Z, X, y, chunk_size=chunk)
    theta = hyp.to_vector()
    h = 1e-6
    fd_t = np.empty_like(theta)
    for i in range(theta.size):
        e = np.zeros_like(theta)
        e[i] = h
        fd_t[i] = (
            fitc_nll(Hyperparameters.from_vector(theta + e), Z, X, y)
            - fitc_nll(Hyperparameters.from_vector(theta - e), Z, X, y)
        ) / (2 * h)
    np.testing.assert_allclose(g_t, fd_t, rtol=1e-5, atol=1e-7)
    fd_Z = np.empty_like(Z)
    for i in range(Z.shape[0]):
        for k in range(Z.shape[1]):
            E = np.zeros_like(Z)
            E[i, k] = h
            fd_Z[i, k] = (fitc_nll(hyp, Z + E, X, y) - fitc_nll(hyp, Z - E, X, y)) / (2 * h)
    np.testing.assert_allclose(g_Z, fd_Z, rtol=1e-5, atol=1e-7)


def test_prediction_equals_dense_fitc():
    X, y, Z, hyp = _problem(seed=2)
    Xs = np.random.default_rng(3).normal(size=(15, X.shape[1]))
    st = fitc_fit_state(hyp, Z, X, y, chunk_size=9)
    mu, var = predict(st.predictor(), Xs, return_var=True, chunk_size=4)
    mu_d, var_d = fitc_predict_dense(hyp, Z, X, y, Xs)
    np.testing.assert_allclose(mu, mu_d, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(var, var_d, rtol=1e-7, atol=1e-10)


def test_pseudo_inputs_at_training_inputs_give_exact_gp():
    # Z = X: Q = K, diag(K - Q) = 0, so FITC is the exact GP (up to the 1e-8 jitter)
    X, y, _, hyp = _problem(n=15, d=2, seed=4)
    Xs = np.random.default_rng(5).normal(size=(10, 2))
    st = fitc_fit_state(hyp, X, X, y)
    mu, var = predict(st.predictor(), Xs, return_var=True)
    mu_e, var_e, nll_e = exact_gp_dense(hyp, X, y, Xs)
    np.testing.assert_allclose(mu, mu_e, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(var, var_e, rtol=1e-5, atol=1e-6)
    assert st.nll == pytest.approx(nll_e, rel=1e-6)


def test_fixed_pseudo_inputs_at_all_training_inputs_fit_the_exact_gp():
    # m = n and no pseudo-input optimisation: the hyperparameter fit is an exact-GP fit
    rng = np.random.default_rng(6)
    X = rng.uniform(-2, 2, size=(30, 1))
    y = np.sin(2 * X[:, 0]) + 0.05 * rng.normal(size=30)
    est = FITCRegressor(n_active=30, n_steps=40, optimize_inducing=False, random_state=0)
    est.fit(X, y)
    out = est.predictors_[0]
    Z = out.active_inputs
    Xs_std = (X - est.x_mean_) / est.x_scale_
    np.testing.assert_allclose(np.sort(Z[:, 0]), np.sort(Xs_std[:, 0]))
    Xt = np.linspace(-2, 2, 9)[:, None]
    mu, std = est.predict(Xt, return_std=True, include_noise=True)
    hyp = out.hyperparameters
    ys = (y - out.y_mean) / out.y_scale
    mu_e, var_e, _ = exact_gp_dense(hyp, Xs_std, ys, (Xt - est.x_mean_) / est.x_scale_)
    np.testing.assert_allclose(mu, out.y_mean + out.y_scale * mu_e, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        std, out.y_scale * np.sqrt(var_e + hyp.noise_var), rtol=1e-4, atol=1e-5
    )


def test_model_file_formula_gives_fitc_variance(tmp_path):
    rng = np.random.default_rng(7)
    X = rng.normal(size=(60, 3))
    Y = np.column_stack([np.sin(X[:, 0]), np.cos(X[:, 1]) + X[:, 2]])
    Y = Y + 0.1 * rng.normal(size=Y.shape)
    est = FITCRegressor(n_active=8, n_steps=15, random_state=1).fit(X, Y)
    path = tmp_path / "fitc.ggp"
    est.save(path)
    contents = decode_model(path.read_bytes())
    assert contents.has_variance
    Xt = rng.normal(size=(11, 3))
    mean, std = est.predict(Xt, return_std=True, include_noise=True)
    # the stored factors give FITC's own variance (fitc_fit_state, checked densely above)
    for j, out in enumerate(est.predictors_):
        h = out.hyperparameters
        Xstd = (X - est.x_mean_) / est.x_scale_
        ys = (Y[:, j] - out.y_mean) / out.y_scale
        zt = (Xt - est.x_mean_) / est.x_scale_
        mu_d, var_d = fitc_predict_dense(h, out.active_inputs, Xstd, ys, zt)
        # (optimized pseudo-inputs make K_mm ill-conditioned for the dense inverse)
        np.testing.assert_allclose(
            mean[:, j], out.y_mean + out.y_scale * mu_d, rtol=1e-4, atol=1e-5
        )
        np.testing.assert_allclose(
            std[:, j], out.y_scale * np.sqrt(var_d + h.noise_var), rtol=1e-4
        )
    z = (Xt - contents.x_mean) / contents.x_scale
    for j, out in enumerate(contents.outputs):
        h = out.hyperparameters
        D = (z[:, None, :] - out.active_inputs[None]) / h.lengthscale
        k = h.signal_var * np.exp(-0.5 * np.sum(D * D, axis=-1)).T  # [m, n*]
        mu = out.y_mean + out.y_scale * (k.T @ out.alpha)
        w = np.linalg.solve(out.chol_active, k)
        u = np.linalg.solve(out.chol_m, w)
        latent = out.y_scale**2 * np.maximum(
            h.signal_var - np.sum(w * w, 0) + h.noise_var * np.sum(u * u, 0), 0
        )
        noisy = latent + out.y_scale**2 * h.noise_var
        np.testing.assert_allclose(mu, mean[:, j], rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(np.sqrt(noisy), std[:, j], rtol=1e-7)
    # round trip through encode is byte-stable, and load() predicts the same
    assert encode_model(contents) == path.read_bytes()
    from greedygp.base import load

    again = load(path)
    assert type(again) is FITCRegressor
    np.testing.assert_allclose(again.predict(Xt), mean, rtol=1e-12)


def test_regressor_learns_and_lowers_nll():
    rng = np.random.default_rng(8)
    X = rng.uniform(-3, 3, size=(300, 2))
    y = np.sin(X[:, 0]) * np.cos(X[:, 1]) + 0.05 * rng.normal(size=300)
    est = FITCRegressor(n_active=20, n_steps=60, random_state=0).fit(X, y)
    tr = est.nll_trace_[0]
    assert min(tr) < tr[0]
    assert est._raw_nll[0] == pytest.approx(min(tr), rel=1e-6)
    Xt = rng.uniform(-3, 3, size=(200, 2))
    yt = np.sin(Xt[:, 0]) * np.cos(Xt[:, 1])
    assert np.mean((est.predict(Xt) - yt) ** 2) / np.var(yt) < 0.05
    assert est.predict(Xt).shape == (200,)
    assert est.score(Xt, yt) > 0.95


def test_optimize_on_subset_conditions_on_all_rows():
    rng = np.random.default_rng(10)
    X = rng.uniform(-3, 3, size=(200, 1))
    y = np.sin(X[:, 0]) + 0.05 * rng.normal(size=200)
    est = FITCRegressor(n_active=10, n_steps=30, optimize_max_samples=50, random_state=0)
    est.fit(X, y)
    out = est.predictors_[0]
    Xs = (X - est.x_mean_) / est.x_scale_
    st = fitc_fit_state(out.hyperparameters, out.active_inputs, Xs, (y - out.y_mean) / out.y_scale)
    np.testing.assert_allclose(out.alpha, st.alpha, rtol=1e-10)
    assert est.score(X, y) > 0.95
    with pytest.raises(ValueError, match="optimize_max_samples"):
        FITCRegressor(optimize_max_samples=1).fit(X, y)


def test_optimize_max_samples_below_n_active_keeps_n_active_pseudo_inputs():
    """The pseudo-inputs start at random training rows; with fewer optimizer rows than
    n_active they were drawn from those rows alone, so the model silently had
    optimize_max_samples pseudo-inputs (20 for n_active=50), against n_active_'s
    min(n_active, n)."""
    rng = np.random.default_rng(11)
    X = rng.uniform(-3, 3, size=(120, 2))
    y = np.sin(X[:, 0]) + 0.05 * rng.normal(size=120)
    est = FITCRegressor(n_active=50, n_steps=3, optimize_max_samples=20, random_state=0)
    est.fit(X, y)
    assert est.n_active_.tolist() == [50]
    Z = est.predictors_[0].active_inputs
    assert Z.shape == (50, 2)
    assert len(np.unique(Z, axis=0)) == 50
    # n_active above n is still capped at n
    small = FITCRegressor(n_active=500, n_steps=2, optimize_max_samples=20, random_state=0)
    assert small.fit(X, y).n_active_.tolist() == [120]


def test_multi_output_and_reproducible():
    rng = np.random.default_rng(9)
    X = rng.normal(size=(80, 2))
    Y = np.column_stack([X[:, 0], np.sin(X[:, 1]), X[:, 0] * X[:, 1]])
    a = FITCRegressor(n_active=10, n_steps=10, random_state=3).fit(X, Y)
    b = FITCRegressor(n_active=10, n_steps=10, random_state=3).fit(X, Y)
    pa, sa = a.predict(X[:5], return_std=True)
    assert pa.shape == (5, 3) and sa.shape == (5, 3) and np.all(sa > 0)
    np.testing.assert_array_equal(pa, b.predict(X[:5]))
    assert len(a.hyperparameters_) == 3
    assert a.hyperparameters_[0]["lengthscale"].shape == (2,)


def test_bad_input_raises():
    X = np.random.default_rng(0).normal(size=(20, 2))
    y = X[:, 0].copy()
    with pytest.raises(ValueError):
        FITCRegressor(n_steps=1).fit(np.where(X > 1, np.nan, X), y)
    with pytest.raises(ValueError):
        FITCRegressor(n_steps=1).fit(X, y[:10])
    with pytest.raises(ValueError, match="'n_active' parameter of FITCRegressor"):
        FITCRegressor(n_active=0).fit(X, y)
    with pytest.warns(FutureWarning, match="'n_inducing' was renamed to 'n_active'"):
        old = FITCRegressor(n_inducing=5, n_steps=2, random_state=0).fit(X, y)
    new = FITCRegressor(n_active=5, n_steps=2, random_state=0).fit(X, y)
    np.testing.assert_array_equal(old.predict(X), new.predict(X))
    with pytest.raises(ValueError, match="n_steps"):
        FITCRegressor(n_steps=-1).fit(X, y)
    with pytest.raises(ValueError):
        FITCRegressor().fit(np.empty((0, 2)), np.empty(0))
    est = FITCRegressor(n_active=5, n_steps=2).fit(X, y)
    with pytest.raises(ValueError):
        est.predict(np.zeros((3, 3)))
    from sklearn.exceptions import NotFittedError

    with pytest.raises(NotFittedError):
        FITCRegressor().predict(X)


# float32 working precision, other kernels, and the fit's float32 fallback

EPS32 = float(tolerances(np.float32).eps)


@pytest.mark.parametrize("kernel", ["se", "matern52"])
@pytest.mark.parametrize("cache_bytes", [2 << 30, 0])
def test_float32_nll_and_gradient_match_float64_and_dense(kernel, cache_bytes):
    # cache_bytes=0: pass 2 recomputes K_mn and V~ instead of reading them back
    X, y, Z, hyp = _problem(n=150, m=9, d=3, seed=11)
    hyp = Hyperparameters(hyp.log_lengthscale, hyp.log_signal_var, hyp.log_noise_var, kernel)
    nll64, t64, z64 = fitc_nll_and_grad(hyp, Z, X, y, chunk_size=40, cache_bytes=cache_bytes)
    nll32, t32, z32 = fitc_nll_and_grad(
        hyp, Z, X, y, chunk_size=40, cache_bytes=cache_bytes, dtype="float32"
    )
    if kernel == "se":
        dense = fitc_nll_dense(hyp, Z, X, y)
        assert nll64 == pytest.approx(dense, rel=1e-10)
        assert nll32 == pytest.approx(dense, rel=1e3 * EPS32)
    assert nll32 == pytest.approx(nll64, rel=1e3 * EPS32)
    assert fitc_nll(hyp, Z, X, y, dtype="float32") == pytest.approx(nll64, rel=1e3 * EPS32)
    np.testing.assert_allclose(t32, t64, atol=1e4 * EPS32 * np.abs(t64).max())
    np.testing.assert_allclose(z32, z64, atol=1e4 * EPS32 * np.abs(z64).max())
    # and the float64 gradient is exact for every kernel (the cached and recomputed
    # passes give the same numbers)
    _, t_other, z_other = fitc_nll_and_grad(
        hyp, Z, X, y, chunk_size=7, cache_bytes=(2 << 30) - cache_bytes
    )
    np.testing.assert_allclose(t_other, t64, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(z_other, z64, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("kernel", ["matern52", "matern32"])
def test_gradient_of_other_kernels_matches_finite_differences(kernel):
    X, y, Z, hyp = _problem(n=30, m=6, d=2, seed=12)
    hyp = Hyperparameters(hyp.log_lengthscale, hyp.log_signal_var, hyp.log_noise_var, kernel)
    _, g_t, g_Z = fitc_nll_and_grad(hyp, Z, X, y, chunk_size=8)
    theta, h = hyp.to_vector(), 1e-6
    fd_t = np.array(
        [
            (fitc_nll(hyp.with_vector(theta + h * e), Z, X, y)
             - fitc_nll(hyp.with_vector(theta - h * e), Z, X, y)) / (2 * h)
            for e in np.eye(theta.size)
        ]
    )
    np.testing.assert_allclose(g_t, fd_t, rtol=1e-5, atol=1e-7)
    fd_Z = np.array(
        [
            (fitc_nll(hyp, Z + h * E, X, y) - fitc_nll(hyp, Z - h * E, X, y)) / (2 * h)
            for E in np.eye(Z.size).reshape(Z.size, *Z.shape)
        ]
    ).reshape(Z.shape)
    np.testing.assert_allclose(g_Z, fd_Z, rtol=1e-5, atol=1e-7)


def _smooth(n, seed):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-3, 3, size=(n, 2))
    return X, np.sin(X[:, 0]) * np.cos(X[:, 1]) + 0.05 * rng.normal(size=n)


def test_float32_fit_matches_float64_fit():
    X, y = _smooth(300, 13)
    Xt, yt = _smooth(200, 14)
    f64 = FITCRegressor(n_active=10, n_steps=30, random_state=0).fit(X, y)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # every evaluation in float32
        f32 = FITCRegressor(n_active=10, n_steps=30, random_state=0, dtype="float32")
        f32.fit(X, y)
    # the first evaluation (at the common start) agrees to float32 accuracy and is
    # counted once; the final model conditions on all rows in float64
    assert f32.nll_trace_[0][0] == pytest.approx(f64.nll_trace_[0][0], rel=1e3 * EPS32)
    assert 1 <= f32.n_iter_[0] <= 31
    assert f32.predictors_[0].alpha.dtype == np.float64
    err64 = np.mean((f64.predict(Xt) - yt) ** 2)
    err32 = np.mean((f32.predict(Xt) - yt) ** 2)
    assert err32 <= 1.02 * err64 + 1e-4


def test_float32_failure_at_the_start_falls_back_to_float64(monkeypatch):
    import greedygp.fitc as fitc_module

    original = fitc_module._nll_and_grad

    def failing_in_float32(hyp, Z, X, y, chunk_size, work, cache_bytes, thread_plan=None):
        if work == np.float32:
            raise np.linalg.LinAlgError("not positive definite in float32")
        return original(hyp, Z, X, y, chunk_size, work, cache_bytes, thread_plan)

    X, y = _smooth(120, 15)
    f64 = FITCRegressor(n_active=10, n_steps=8, random_state=0).fit(X, y)
    monkeypatch.setattr(fitc_module, "_nll_and_grad", failing_in_float32)
    with pytest.warns(RuntimeWarning, match="optimized in float64"):
        f32 = FITCRegressor(n_active=10, n_steps=8, random_state=0, dtype="float32").fit(X, y)
    np.testing.assert_array_equal(f32.predict(X), f64.predict(X))
    assert f32.nll_trace_ == f64.nll_trace_


def test_n_jobs_gives_the_results_of_one_job():
    rng = np.random.default_rng(16)
    X = rng.normal(size=(120, 2))
    Y = np.column_stack([np.sin(X[:, 0]), np.cos(X[:, 1]), X[:, 0] * X[:, 1]])
    Y = Y + 0.05 * rng.normal(size=Y.shape)
    kwargs = dict(n_active=8, n_steps=12, random_state=4, blas_threads=1)
    one = FITCRegressor(n_jobs=1, **kwargs).fit(X, Y)
    # one BLAS thread per fit everywhere: bitwise equal (test_njobs.py says why not
    # with the default BLAS threads)
    for other in (FITCRegressor(n_jobs=2, **kwargs).fit(X, Y),
                  FITCRegressor(n_jobs=-1, **kwargs).fit(X, Y)):
        assert other.nll_trace_ == one.nll_trace_
        for a, b in zip(other.predictors_, one.predictors_, strict=True):
            np.testing.assert_array_equal(a.active_inputs, b.active_inputs)
            np.testing.assert_array_equal(a.alpha, b.alpha)
        np.testing.assert_array_equal(other.predict(X), one.predict(X))
    # each output draws its pseudo-inputs from its own random stream
    assert not np.array_equal(one.predictors_[0].active_inputs, one.predictors_[1].active_inputs)
    with pytest.raises(ValueError, match="n_jobs"):
        FITCRegressor(n_jobs=0, **kwargs).fit(X, Y)


@pytest.mark.parametrize("kernel, cache_bytes", [("se", 2 << 30), ("se", 0),
                                                  ("matern52", 2 << 30)])
def test_row_shards_regroup_the_sums_only_and_keep_their_bits_on_borrowed_cores(
    kernel, cache_bytes, monkeypatch
):
    """n = 4,600: two row shards in 500-row chunks, against one shard over all rows
    (monkeypatched), and bitwise the same when the shards run on a borrowed core."""
    import greedygp.fitc as fitc_module
    from greedygp._blocks import row_shards
    from greedygp._parallel import CoreBudget, ThreadPlan

    X, y, Z, hyp = _problem(n=4600, m=12, d=3, seed=21)
    hyp = Hyperparameters(hyp.log_lengthscale, hyp.log_signal_var, hyp.log_noise_var, kernel)
    assert len(row_shards(X.shape[0])) == 2
    args = (hyp, Z, X, y, 500, np.dtype(np.float64), cache_bytes)
    nll, g_theta, g_Z, _ = fitc_module._nll_and_grad(*args)
    plan = ThreadPlan(None, None, budget=CoreBudget(1))
    again = fitc_module._nll_and_grad(*args, plan)
    assert again[0] == nll and plan.budget.idle == 1
    np.testing.assert_array_equal(again[1], g_theta)
    np.testing.assert_array_equal(again[2], g_Z)
    monkeypatch.setattr(fitc_module, "row_shards", lambda n: [slice(0, n)])
    whole = fitc_module._nll_and_grad(*args)
    assert whole[0] == pytest.approx(nll, rel=1e-12)
    np.testing.assert_allclose(whole[1], g_theta, rtol=1e-9, atol=1e-9 * np.abs(g_theta).max())
    np.testing.assert_allclose(whole[2], g_Z, rtol=1e-9, atol=1e-9 * np.abs(g_Z).max())


def test_one_output_on_two_jobs_equals_one_job():
    """n_jobs=2 for one output lends the second core to the NLL's row shards."""
    rng = np.random.default_rng(17)
    X = rng.normal(size=(4300, 2))
    y = np.sin(X[:, 0]) * np.cos(X[:, 1]) + 0.05 * rng.normal(size=4300)
    kwargs = dict(n_active=10, n_steps=6, random_state=1, blas_threads=1)
    one = FITCRegressor(n_jobs=1, **kwargs).fit(X, y)
    two = FITCRegressor(n_jobs=2, **kwargs).fit(X, y)
    assert two.nll_trace_ == one.nll_trace_
    np.testing.assert_array_equal(two.predict(X[:50]), one.predict(X[:50]))


def test_float32_runs_in_float64_where_k_mm_is_ill_conditioned():
    # two pseudo-inputs 1e-3 length scales apart: the smallest pivot of K_mm is ~1e-6 sf2,
    # below the float32 rule p_min >= sqrt(eps32) sf2 (_linalg.precision_for_factor)
    X, y, Z, hyp = _problem(n=60, m=6, d=2, seed=17)
    Z[1] = Z[0] + 1e-3 * hyp.lengthscale
    nll64, t64, z64 = fitc_nll_and_grad(hyp, Z, X, y)
    with pytest.warns(RuntimeWarning, match="ran in float64 instead of float32"):
        nll32, t32, z32 = fitc_nll_and_grad(hyp, Z, X, y, dtype="float32")
    assert nll32 == nll64
    np.testing.assert_array_equal(t32, t64)
    np.testing.assert_array_equal(z32, z64)
    with pytest.warns(RuntimeWarning, match="ran in float64"):
        assert fitc_nll(hyp, Z, X, y, dtype="float32") == fitc_nll(hyp, Z, X, y)
    # well separated pseudo-inputs stay in float32 (and differ from float64 in rounding)
    Z[1] = Z[0] + 2.0 * hyp.lengthscale
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        nll32 = fitc_nll(hyp, Z, X, y, dtype="float32")
    assert nll32 != fitc_nll(hyp, Z, X, y)
    assert nll32 == pytest.approx(fitc_nll(hyp, Z, X, y), rel=1e3 * EPS32)


def test_math_modules_free_of_scikit_learn_and_old_estimator_paths_still_work():
    # issue 10: the estimators live in greedygp.estimator; fitc and exact are array code
    import pathlib
    import re

    import greedygp
    import greedygp.fitc
    from greedygp.exact import ExactGPRegressor as OldExact
    from greedygp.fitc import FITCRegressor as OldFITC

    assert OldFITC is greedygp.FITCRegressor is FITCRegressor
    assert OldExact is greedygp.ExactGPRegressor
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        greedygp.fitc.nothing  # noqa: B018
    for module in ("fitc", "exact"):
        src = pathlib.Path(greedygp.__file__).with_name(f"{module}.py").read_text()
        assert not re.search(r"^\s*(from|import) sklearn", src, re.M), module
        assert not re.search(r"^\s*from \.base import", src, re.M), module


def _failing_evaluations(monkeypatch, module, name, fails):
    """Make ``module.name`` raise LinAlgError at the calls ``fails(call)`` says (1-based)."""
    original = getattr(module, name)
    calls = [0]

    def sometimes_failing(*args, **kwargs):
        calls[0] += 1
        if fails(calls[0]):
            raise np.linalg.LinAlgError("degenerate trial point")
        return original(*args, **kwargs)

    monkeypatch.setattr(module, name, sometimes_failing)


def test_one_failed_evaluation_does_not_end_the_fit(monkeypatch):
    """A trial point whose NLL raised LinAlgError (the guard's (inf, 0)) made L-BFGS-B stop
    at once: failing the 3rd of 40 evaluations left the fit at its start (NLL 56.7, against
    -89.7 without the failure; checked on the old _optimize.minimize_lbfgsb)."""
    import greedygp.fitc as fitc_module

    rng = np.random.default_rng(0)
    X = rng.uniform(-3, 3, size=(100, 2))
    y = np.sin(X[:, 0]) + 0.05 * rng.normal(size=100)
    kwargs = dict(n_active=8, n_steps=40, random_state=0)
    clean = FITCRegressor(**kwargs).fit(X, y)
    _failing_evaluations(monkeypatch, fitc_module, "_nll_and_grad", lambda call: call == 3)
    once = FITCRegressor(**kwargs).fit(X, y)
    assert once.n_iter_[0] >= 30
    start = once.nll_trace_[0][0]
    assert once._raw_nll[0] - clean._raw_nll[0] < 0.05 * (start - clean._raw_nll[0])


def test_the_best_point_is_kept_when_the_later_evaluations_fail(monkeypatch):
    """SciPy's result after failed trials holds the last good iterate with fun = inf; the
    acceptance rule read fun and kept the start (final NLL 56.7 with -4.98 in the trace;
    checked on the old code)."""
    import greedygp.fitc as fitc_module

    rng = np.random.default_rng(0)
    X = rng.uniform(-3, 3, size=(100, 2))
    y = np.sin(X[:, 0]) + 0.05 * rng.normal(size=100)
    _failing_evaluations(monkeypatch, fitc_module, "_nll_and_grad", lambda call: call > 5)
    est = FITCRegressor(n_active=8, n_steps=30, random_state=0).fit(X, y)
    trace = est.nll_trace_[0]
    assert len(trace) == 5 and min(trace) < trace[0]
    assert est._raw_nll[0] == pytest.approx(min(trace), rel=1e-9)


def _bad_fitc_arguments():
    X, y, Z, hyp = _problem(n=20, m=4, d=2, seed=30)
    with_nan = X.copy()
    with_nan[3, 1] = np.nan
    y_inf = y.copy()
    y_inf[0] = np.inf
    three = Hyperparameters(np.zeros(3), 0.0, -2.0)
    return [
        # (hyp, Z, X, y, keywords, message); on the old code: LAPACK's stderr line and
        # 'potri failed ... the factor is singular', LinAlgError 'non-finite diagonal', a
        # NaN NLL returned, numpy's broadcasting and range() errors, AttributeError
        ("no pseudo-input", hyp, Z[:0], X, y, {}, "at least one pseudo-input"),
        ("NaN in X", hyp, Z, with_nan, y, {}, "X contains NaN"),
        ("NaN in Z", hyp, np.where(Z > 0, np.nan, Z), X, y, {}, "Z contains NaN"),
        ("inf in y", hyp, Z, X, y_inf, {}, "y contains NaN or infinity"),
        ("d mismatch", three, Z, X, y, {}, "3 length scales for inputs of 2 columns"),
        ("chunk 0", hyp, Z, X, y, {"chunk_size": 0}, "chunk_size must be a positive"),
        ("complex", hyp, Z + 0j, X, y, {}, "Z must hold real numbers"),
    ]


@pytest.mark.parametrize("function", [fitc_nll, fitc_nll_and_grad, fitc_fit_state])
@pytest.mark.parametrize(
    "case", _bad_fitc_arguments(), ids=[c[0] for c in _bad_fitc_arguments()]
)
def test_public_functions_name_bad_arguments(function, case):
    _, hyp, Z, X, y, keywords, message = case
    with pytest.raises(ValueError, match=message):
        function(hyp, Z, X, y, **keywords)


def test_public_functions_take_array_likes():
    X, y, Z, hyp = _problem(n=20, m=4, d=2, seed=31)
    assert fitc_nll(hyp, Z.tolist(), X.tolist(), y.tolist()) == fitc_nll(hyp, Z, X, y)


def test_the_float32_fallback_warning_points_at_the_caller_of_fit():
    # raised in an evaluation that SciPy's L-BFGS-B calls back, with a fixed stacklevel
    # it was attributed to greedygp/fitc.py; on worker threads (n_jobs=2) as well
    rng = np.random.default_rng(0)
    X = rng.uniform(-3, 3, (300, 1))
    y = np.sin(X[:, 0]) + 0.01 * rng.standard_normal(300)
    for n_jobs, Y in ((1, y), (2, np.column_stack([y, y]))):
        model = FITCRegressor(n_active=12, n_steps=8, lengthscale=0.2, dtype="float32",
                              random_state=0, blas_threads=1, n_jobs=n_jobs)
        with pytest.warns(RuntimeWarning, match="ran in float64 instead of float32") as record:
            model.fit(X, Y)
        switched = [w for w in record if "ran in float64" in str(w.message)]
        assert len(switched) == (1 if Y.ndim == 1 else 2)
        assert {w.filename for w in switched} == {__file__}


def test_the_progress_never_passes_its_total(capsys):
    # SciPy checks the evaluation cap between iterations only, so n_steps=3 made four
    # evaluations, reported as evaluation 4 of 3 to the callback and as 4/3 on the bar
    X, y, _, _ = _problem(n=60, m=5, d=2, seed=3)
    events = []
    model = FITCRegressor(n_active=5, n_steps=3, random_state=0, callback=events.append,
                          verbose=True).fit(X, y)
    assert model.n_iter_[0] > 3  # the cap was passed
    assert events and all(e.em_iteration <= e.n_em_iter for e in events)
    done = [e for e in events if e.stage == "done"]
    assert [(e.em_iteration, e.n_em_iter) for e in done] == [(model.n_iter_[0],) * 2]
    counts = re.findall(r"(\d+)/(\d+) \[", capsys.readouterr().err)
    assert counts and all(int(a) <= int(b) for a, b in counts), counts
