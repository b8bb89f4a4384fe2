"""The scikit-learn GaussianProcessRegressor API on the three estimators.

``predict(return_cov=True)`` against dense covariances built from the models'
definitions, ``sample_y`` moments, ``log_marginal_likelihood(theta,
eval_gradient)`` against dense densities and finite differences, ``n_iter_``,
``n_active_`` and its warning, and ``verbose``.
"""

import warnings

import numpy as np
import pytest
from reference import DenseDTC, gaussian_nll, se_ard, smooth_problem
from reference_fitc import KMM_JITTER
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel
from sklearn.utils.estimator_checks import parametrize_with_checks

import greedygp
from greedygp import ExactGPRegressor, FITCRegressor, SparseGPRegressor


def raw_problem(n=90, seed=0):
    """Unstandardised inputs and targets, so every unit conversion is exercised."""
    X, y = smooth_problem(n, seed=seed)
    X = X * np.array([2.0, 0.5, 3.0]) + np.array([1.0, -2.0, 10.0])
    return X, 5.0 * y + 40.0


def make_test_inputs(seed=1, n=7):
    X, _ = raw_problem(n, seed=seed)
    return X


def dtc_model(X, y, n_active=25, **kwargs):
    params = dict(n_active=n_active, n_em_iter=2, m_step_iter=3, random_state=0)
    params.update(kwargs)
    return SparseGPRegressor(**params).fit(X, y)


def dense_dtc_of(model, X, y, output=0):
    """The dense DTC of a fitted SparseGPRegressor in the caller's units."""
    h = model.hyperparameters_[output]
    y_mean = model.predictors_[output].y_mean
    dense = DenseDTC(
        X, y - y_mean, model.active_set_[output], h["lengthscale"], h["signal_var"],
        h["noise_var"],
    )
    return dense, y_mean


def dense_dtc_covariance(dense, Xs):
    """``K_** - K_*I K_I^-1 K_I* + sn2 K_*I A^-1 K_I*`` (eq. 6 for every pair)."""
    K_ss = se_ard(Xs, Xs, dense.ell, dense.sf2)
    K_Is = se_ard(dense.X[dense.active], Xs, dense.ell, dense.sf2)
    return (
        K_ss
        - K_Is.T @ np.linalg.solve(dense.K_I, K_Is)
        + dense.sn2 * K_Is.T @ np.linalg.solve(dense.A, K_Is)
    )


# ------------------------------------------------------------------ return_cov
def test_dtc_return_cov_equals_dense_covariance():
    X, y = raw_problem()
    Xs = make_test_inputs()
    model = dtc_model(X, y)
    dense, y_mean = dense_dtc_of(model, X, y)
    mean, cov = model.predict(Xs, return_cov=True)
    ref_mean, _ = dense.predict(Xs)
    np.testing.assert_allclose(mean, ref_mean + y_mean, rtol=1e-9)
    np.testing.assert_allclose(cov, dense_dtc_covariance(dense, Xs), rtol=1e-6, atol=1e-8)
    # the diagonal is predict's variance, and include_noise adds sn2 to it only
    _, std = model.predict(Xs, return_std=True)
    np.testing.assert_allclose(np.diag(cov), std**2, rtol=1e-7, atol=1e-14)
    _, noisy = model.predict(Xs, return_cov=True, include_noise=True)
    np.testing.assert_allclose(noisy - cov, dense.sn2 * np.eye(len(Xs)), atol=1e-10)


def test_fitc_return_cov_equals_dense_covariance():
    X, y = raw_problem()
    Xs = make_test_inputs()
    model = FITCRegressor(n_active=12, n_steps=15, random_state=0).fit(X, y)
    out = model.predictors_[0]
    hyp = out.hyperparameters
    Zt = (X - model.x_mean_) / model.x_scale_
    Zs = (Xs - model.x_mean_) / model.x_scale_
    Z = out.active_inputs
    # Snelson & Ghahramani: K_** - Q_** + K_*Z Sigma K_Z*, Sigma = (K_ZZ + K_Zn Lam^-1 K_nZ)^-1
    ell, sf2, sn2 = hyp.lengthscale, hyp.signal_var, hyp.noise_var
    K_ZZ = se_ard(Z, Z, ell, sf2) + KMM_JITTER * sf2 * np.eye(Z.shape[0])
    K_Zn = se_ard(Z, Zt, ell, sf2)
    K_Zs = se_ard(Z, Zs, ell, sf2)
    lam = sf2 - np.sum(K_Zn * np.linalg.solve(K_ZZ, K_Zn), axis=0) + sn2  # diag(K - Q) + sn2
    Sigma = np.linalg.inv(K_ZZ + (K_Zn / lam) @ K_Zn.T)
    ref = (
        se_ard(Zs, Zs, ell, sf2)
        - K_Zs.T @ np.linalg.solve(K_ZZ, K_Zs)
        + K_Zs.T @ Sigma @ K_Zs
    )
    _, cov = model.predict(Xs, return_cov=True)
    np.testing.assert_allclose(cov, out.y_scale**2 * ref, rtol=1e-6, atol=1e-8)


def test_exact_return_cov_and_sample_y_equal_sklearn():
    X, y = raw_problem(60)
    Xs = make_test_inputs()
    ell, sf2, sn2 = np.array([1.5, 0.7, 4.0]), 30.0, 0.5
    model = ExactGPRegressor(
        optimizer=None, standardize=False, lengthscale=ell, signal_var=sf2, noise_var=sn2
    ).fit(X, y)
    peer = GaussianProcessRegressor(
        ConstantKernel(sf2, "fixed") * RBF(ell, "fixed"), alpha=sn2, optimizer=None
    ).fit(X, y)
    mean, cov = model.predict(Xs, return_cov=True)
    peer_mean, peer_cov = peer.predict(Xs, return_cov=True)
    np.testing.assert_allclose(mean, peer_mean, rtol=1e-9)
    np.testing.assert_allclose(cov, peer_cov, rtol=1e-6, atol=1e-9)
    assert model.sample_y(Xs, 3).shape == (len(Xs), 3)


def test_return_cov_layout_for_several_outputs():
    X, y = raw_problem()
    Y = np.column_stack([y, np.cos(X[:, 0])])
    Xs = make_test_inputs()
    for model in (dtc_model(X, Y), FITCRegressor(n_active=10, n_steps=5).fit(X, Y)):
        mean, cov = model.predict(Xs, return_cov=True)
        assert mean.shape == (len(Xs), 2) and cov.shape == (len(Xs), len(Xs), 2)
        _, std = model.predict(Xs, return_std=True)
        for j in range(2):
            np.testing.assert_allclose(np.diag(cov[:, :, j]), std[:, j] ** 2, rtol=1e-7, atol=1e-14)


def test_return_std_and_return_cov_together_is_an_error():
    X, y = raw_problem(40)
    for model in (dtc_model(X, y, 10), ExactGPRegressor(optimizer=None).fit(X, y)):
        with pytest.raises(ValueError, match="at most one"):
            model.predict(X[:3], return_std=True, return_cov=True)


def test_mean_only_file_refuses_the_covariance(tmp_path):
    X, y = raw_problem(40)
    dtc_model(X, y, 10).save(tmp_path / "m.ggp", include_variance=False)
    loaded = greedygp.load(tmp_path / "m.ggp")
    with pytest.raises(ValueError, match="without the factors"):
        loaded.predict(X[:3], return_cov=True)
    with pytest.raises(ValueError, match="without the factors"):
        loaded.sample_y(X[:3])


# ------------------------------------------------------------------- sample_y
def test_sample_y_moments_match_the_predictive_distribution():
    X, y = raw_problem()
    Xs = make_test_inputs(n=5)
    model = dtc_model(X, y)
    mean, cov = model.predict(Xs, return_cov=True)
    n_draws = 20_000
    samples = model.sample_y(Xs, n_draws, random_state=3)
    assert samples.shape == (len(Xs), n_draws)
    std = np.sqrt(np.diag(cov))
    # the sample mean is within 5 standard errors; the covariance within a few percent
    assert np.all(np.abs(samples.mean(axis=1) - mean) < 5 * std / np.sqrt(n_draws))
    np.testing.assert_allclose(np.cov(samples), cov, atol=0.05 * std.max() ** 2)
    # scikit-learn's default random_state=0: repeated calls give the same draws
    np.testing.assert_array_equal(model.sample_y(Xs, 4), model.sample_y(Xs, 4))
    assert not np.array_equal(model.sample_y(Xs, 4, random_state=1), model.sample_y(Xs, 4))


def test_sample_y_noisy_draws_and_several_outputs():
    X, y = raw_problem()
    Y = np.column_stack([y, 3.0 * np.cos(X[:, 0])])
    Xs = make_test_inputs(n=4)
    model = dtc_model(X, Y)
    samples = model.sample_y(Xs, 6000, random_state=0, include_noise=True)
    assert samples.shape == (len(Xs), 2, 6000)
    _, std = model.predict(Xs, return_std=True, include_noise=True)
    np.testing.assert_allclose(samples.std(axis=2), std, rtol=0.06)
    with pytest.raises(ValueError, match="n_samples"):
        model.sample_y(Xs, 0)


# ------------------------------------------------------ log marginal likelihood
def finite_difference_gradient(f, theta, h=1e-5):
    grad = np.zeros_like(theta)
    for i in range(theta.size):
        e = np.zeros_like(theta)
        e[i] = h
        grad[i] = (f(theta + e) - f(theta - e)) / (2 * h)
    return grad


def fitted_models(X, y):
    return [
        dtc_model(X, y),
        FITCRegressor(n_active=10, n_steps=10, random_state=0).fit(X, y),
        ExactGPRegressor(optimize_max_samples=40, max_iter=10, random_state=0).fit(X, y),
    ]


def test_lml_at_the_fitted_theta_is_the_fitted_value():
    X, y = raw_problem(70)
    for model in fitted_models(X, y):
        value = model.log_marginal_likelihood(model.theta_)
        assert value == pytest.approx(model.log_marginal_likelihood_value_, rel=1e-9)
        assert model.log_marginal_likelihood() == model.log_marginal_likelihood_value_


@pytest.mark.parametrize("which", [0, 1, 2])
def test_lml_gradient_matches_finite_differences(which):
    X, y = raw_problem(70)
    model = fitted_models(X, y)[which]
    theta = model.theta_ + np.linspace(-0.3, 0.2, model.theta_.size)
    value, grad = model.log_marginal_likelihood(theta, eval_gradient=True)
    assert value == pytest.approx(model.log_marginal_likelihood(theta), rel=1e-12)
    fd = finite_difference_gradient(model.log_marginal_likelihood, theta)
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-5 * np.abs(fd).max())


def test_dtc_lml_at_another_theta_equals_the_dense_density():
    X, y = raw_problem(70)
    model = dtc_model(X, y)
    theta = model.theta_ + np.array([0.2, -0.1, 0.3, 0.5, -0.4])
    ell, sf2, sn2 = np.exp(theta[:3]), np.exp(theta[3]), np.exp(theta[4])
    y_mean = model.predictors_[0].y_mean
    dense = DenseDTC(X, y - y_mean, model.active_set_[0], ell, sf2, sn2)
    # log N(y | y_mean, sn2 I + Q) in the caller's units, Jacobian included
    assert model.log_marginal_likelihood(theta) == pytest.approx(-dense.nll(), rel=1e-9)


def test_exact_lml_at_another_theta_equals_the_dense_density():
    X, y = raw_problem(50)
    model = ExactGPRegressor(optimizer=None).fit(X, y)
    theta = model.theta_ + 0.25
    ell, sf2, sn2 = np.exp(theta[:3]), np.exp(theta[3]), np.exp(theta[4])
    K = se_ard(X, X, ell, sf2) + sn2 * np.eye(len(y))
    expected = -gaussian_nll(y - model.predictors_[0].y_mean, K)
    assert model.log_marginal_likelihood(theta) == pytest.approx(expected, rel=1e-9)


def test_lml_target_scaling_term():
    """Targets in other units: the density changes by exactly -n log c."""
    X, y = raw_problem(60)
    c = 1000.0
    a = ExactGPRegressor(optimizer=None).fit(X, y)
    b = ExactGPRegressor(optimizer=None).fit(X, c * y)
    expected = a.log_marginal_likelihood_value_ - len(y) * np.log(c)
    assert b.log_marginal_likelihood_value_ == pytest.approx(expected, rel=1e-10)


def test_lml_several_outputs_and_bad_theta():
    X, y = raw_problem(60)
    Y = np.column_stack([y, 2.0 * np.cos(X[:, 0])])
    model = dtc_model(X, Y)
    assert model.theta_.shape == (2, 5)
    values, grads = model.log_marginal_likelihood(model.theta_, eval_gradient=True)
    assert values.shape == (2,) and grads.shape == (2, 5)
    np.testing.assert_allclose(values, model.log_marginal_likelihood_value_, rtol=1e-9)
    single = dtc_model(X, Y[:, 1])
    assert values[1] == pytest.approx(single.log_marginal_likelihood(model.theta_[1]), rel=1e-9)
    # one row is used for every output
    assert model.log_marginal_likelihood(model.theta_[0]).shape == (2,)
    with pytest.raises(ValueError, match="shape"):
        model.log_marginal_likelihood(np.zeros(4))
    with pytest.raises(ValueError, match="finite"):
        model.log_marginal_likelihood(np.full(5, np.nan))
    with pytest.raises(ValueError, match="given theta"):
        model.log_marginal_likelihood(eval_gradient=True)


def test_loaded_model_has_the_value_but_not_other_thetas(tmp_path):
    X, y = raw_problem(50)
    model = dtc_model(X, y, 10)
    model.save(tmp_path / "m.ggp")
    loaded = greedygp.load(tmp_path / "m.ggp")
    assert loaded.log_marginal_likelihood() == pytest.approx(model.log_marginal_likelihood())
    np.testing.assert_allclose(loaded.theta_, model.theta_)
    np.testing.assert_array_equal(loaded.n_active_, model.n_active_)
    with pytest.raises(ValueError, match="training data"):
        loaded.log_marginal_likelihood(loaded.theta_)


# ------------------------------------------------------- n_iter_, n_active_, verbose
def test_n_iter_counts_the_optimiser_steps():
    X, y = raw_problem(60)
    dtc = dtc_model(X, np.column_stack([y, y[::-1]]), n_em_iter=3)
    np.testing.assert_array_equal(dtc.n_iter_, [3, 3])
    fitc = FITCRegressor(n_active=8, n_steps=7, random_state=0).fit(X, y)
    assert fitc.n_iter_.tolist() == [len(fitc.nll_trace_[0])] and 0 < fitc.n_iter_[0] <= 8
    exact = ExactGPRegressor(optimize_max_samples=30, max_iter=4, random_state=0).fit(X, y)
    assert 0 < exact.n_iter_[0] <= 4 * exact.n_starts  # summed over the starts
    one = ExactGPRegressor(optimize_max_samples=30, max_iter=4, n_starts=1, random_state=0)
    assert 0 < one.fit(X, y).n_iter_[0] <= 4
    assert ExactGPRegressor(optimizer=None).fit(X, y).n_iter_.tolist() == [0]


def test_fewer_usable_points_warn_and_set_n_active():
    X, y = raw_problem(12)
    X, y = np.vstack([X] * 5), np.tile(y, 5)  # 12 distinct rows, each five times
    with pytest.warns(UserWarning, match="only 12 of the 40 active points"):
        model = SparseGPRegressor(n_active=40, n_em_iter=0, lengthscale=0.5).fit(X, y)
    np.testing.assert_array_equal(model.n_active_, [12])


def test_no_warning_when_every_point_asked_for_is_used():
    X, y = raw_problem(30)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = SparseGPRegressor(n_active=100, n_em_iter=0, lengthscale=0.5).fit(X, y)
    np.testing.assert_array_equal(model.n_active_, [30])  # n_active > n: the exact GP
    fitc = FITCRegressor(n_active=50, n_steps=2).fit(X, y)
    np.testing.assert_array_equal(fitc.n_active_, [30])


def test_verbose_draws_a_progress_bar_on_stderr(capsys):
    X, y = raw_problem(40)
    SparseGPRegressor(n_active=10, n_em_iter=1, verbose=True).fit(X, y)
    assert "output 1/1" in capsys.readouterr().err
    FITCRegressor(n_active=5, n_steps=3, verbose=True).fit(X, np.column_stack([y, y]))
    assert "output 2/2" in capsys.readouterr().err
    ExactGPRegressor(optimize_max_samples=20, max_iter=2, verbose=True).fit(X, y)
    assert "output 1/1" in capsys.readouterr().err
    SparseGPRegressor(n_active=10, n_em_iter=1).fit(X, y)
    assert capsys.readouterr().err == ""


def test_progress_bar_keeps_one_bar_per_output_when_outputs_interleave(monkeypatch):
    # n_jobs fits outputs at the same time: their events interleave, and the bar was
    # closed and a new one opened at every switch (80 bars for 3 outputs, m = 60)
    import tqdm

    from greedygp._gpr import FitProgressBar
    from greedygp.em import Progress

    opened = []

    class Counted(tqdm.tqdm):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            opened.append(self)

    monkeypatch.setattr(tqdm, "tqdm", Counted)
    bar = FitProgressBar("pt")
    for m in range(1, 6):
        for output in (0, 1):
            bar.show_progress(Progress("select", m, 5, 0, 1, None, output, 3))
    assert len(opened) == 2 and [b.n for b in opened] == [5, 5]
    for output in (0, 1):
        bar.show_progress(Progress("done", 5, 5, 1, 1, -1.0, output, 3))
    bar.show_progress(Progress("select", 1, 5, 0, 1, None, 2, 3))
    # outputs one after another: a done output's bar closes when the next one opens
    assert len(opened) == 3 and list(bar.bars) == [2]
    bar.close()
    assert not bar.bars


# ----------------------------------------------------------- estimator checks
@parametrize_with_checks(
    [
        FITCRegressor(n_active=10, n_steps=5, random_state=0),
        ExactGPRegressor(optimize_max_samples=50, max_iter=5, random_state=0),
    ]
)
def test_fitc_and_exact_pass_the_sklearn_estimator_checks(estimator, check):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        check(estimator)


def test_sample_y_takes_a_numpy_generator_and_keeps_scikit_learns_draws():
    # check_random_state refused np.random.default_rng() with a ValueError; int,
    # RandomState and None must keep drawing as scikit-learn's sample_y does
    from greedygp._linalg import jittered_cholesky

    X, y = raw_problem()
    Xs = make_test_inputs(n=5)
    model = dtc_model(X, y)
    mean, cov = model.predict(Xs, return_cov=True)
    factor, _ = jittered_cholesky(cov)

    def expected(normal):
        return mean[:, None] + factor @ normal((len(Xs), 4))

    np.testing.assert_array_equal(
        model.sample_y(Xs, 4, random_state=np.random.default_rng(3)),
        expected(np.random.default_rng(3).standard_normal))
    for state in (0, 7, np.random.RandomState(7)):
        seed = state if isinstance(state, int) else 7
        np.testing.assert_array_equal(model.sample_y(Xs, 4, random_state=state),
                                      expected(np.random.RandomState(seed).standard_normal))
    rng = np.random.default_rng(5)  # a Generator is advanced, as a RandomState is
    first, second = model.sample_y(Xs, 4, random_state=rng), model.sample_y(Xs, 4, random_state=rng)
    assert not np.array_equal(first, second)
    assert model.sample_y(Xs, 2, random_state=None).shape == (len(Xs), 2)
    Y = np.column_stack([y, 2.0 * y])
    assert dtc_model(X, Y).sample_y(Xs, 3, random_state=np.random.default_rng(0)).shape == (
        len(Xs), 2, 3)
    with pytest.raises(ValueError, match="numpy.random.Generator, got 'seed'"):
        model.sample_y(Xs, 2, random_state="seed")
