"""SparseGPRegressor: limits, peers, estimator conventions and bad input."""

import numpy as np
import pytest
from reference import smooth_problem
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel
from sklearn.utils.estimator_checks import parametrize_with_checks

import greedygp
from greedygp import SparseGPRegressor


def raw_problem(n=150, seed=0):
    X, y = smooth_problem(n, seed=seed)
    rng = np.random.default_rng(seed)
    X = X * np.array([2.0, 0.5, 3.0]) + np.array([1.0, -2.0, 10.0])  # unstandardised
    return X, 5.0 * y + 40.0, rng


@pytest.mark.parametrize("batch_size", [1, 16])
def test_all_points_fixed_hyperparameters_equal_sklearn(batch_size):
    X, y, rng = raw_problem()
    Xs = X[:40] + rng.normal(0, 0.3, (40, 3))
    ell = np.array([1.5, 0.7, 4.0])
    y_std = y.std()
    sf2_std, sn2_std = 1.2, 0.02
    model = SparseGPRegressor(
        n_active=10_000,
        n_em_iter=0,
        batch_size=batch_size,
        lengthscale=ell,
        signal_var=sf2_std * y_std**2,
        noise_var=sn2_std * y_std**2,
    ).fit(X, y)
    assert model.active_set_[0].size == X.shape[0]
    peer = GaussianProcessRegressor(
        ConstantKernel(sf2_std, "fixed") * RBF(ell, "fixed"),
        alpha=sn2_std,
        optimizer=None,
        normalize_y=True,
    ).fit(X, y)
    mean, std = model.predict(Xs, return_std=True)
    peer_mean, peer_std = peer.predict(Xs, return_std=True)
    np.testing.assert_allclose(mean, peer_mean, rtol=1e-8)
    np.testing.assert_allclose(std, peer_std, rtol=1e-6)
    lml = model.log_marginal_likelihood() + X.shape[0] * np.log(y_std)
    np.testing.assert_allclose(lml, peer.log_marginal_likelihood_value_, rtol=1e-9)


def test_sparse_model_learns_and_me_beats_random():
    rng = np.random.default_rng(1)
    X = rng.uniform(-3, 3, (2000, 2))
    f = lambda A: np.sin(3 * A[:, 0]) * np.exp(-(A[:, 1] ** 2)) + 0.1 * A[:, 1]  # noqa: E731
    y = f(X) + 0.05 * rng.standard_normal(2000)
    Xt = rng.uniform(-3, 3, (500, 2))
    nmse = {}
    for criterion in ("me", "random"):
        model = SparseGPRegressor(n_active=60, criterion=criterion, n_em_iter=4, random_state=0)
        model.fit(X, y)
        nmse[criterion] = np.mean((model.predict(Xt) - f(Xt)) ** 2) / np.var(f(Xt))
        assert model.nll_trace_[0][-1] < model.nll_trace_[0][0]
    assert nmse["me"] < 0.05
    assert nmse["me"] < nmse["random"]


def test_outputs_are_independent_models():
    X, y, _ = raw_problem(120)
    Y = np.column_stack([y, np.cos(X[:, 0]) * 3.0])
    multi = SparseGPRegressor(n_active=25, n_em_iter=2, random_state=0).fit(X, Y)
    assert multi.predict(X[:5]).shape == (5, 2)
    assert len(multi.active_set_) == 2 and len(multi.hyperparameters_) == 2
    single = SparseGPRegressor(n_active=25, n_em_iter=2, random_state=0).fit(X, Y[:, 1])
    np.testing.assert_allclose(multi.predict(X[:20])[:, 1], single.predict(X[:20]), rtol=1e-10)
    np.testing.assert_array_equal(multi.active_set_[1], single.active_set_[0])
    assert not np.array_equal(multi.active_set_[0], multi.active_set_[1])


def test_duplicated_inputs_and_m_close_to_n():
    X, y, _ = raw_problem(60)
    X = np.vstack([X, X, X[:10]])
    y = np.concatenate([y, y, y[:10]])
    model = SparseGPRegressor(n_active=125, n_em_iter=2, batch_size=8).fit(X, y)
    active = model.active_set_[0]
    assert np.unique(X[active], axis=0).shape[0] == active.size <= 60
    assert np.all(np.isfinite(model.predict(X)))


def test_blas_threads_limit_gives_the_same_model():
    from threadpoolctl import threadpool_info

    X, y, _ = raw_problem(80)
    seen = []

    def spy(progress):
        seen.extend(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")

    limited = SparseGPRegressor(n_active=15, n_em_iter=1, blas_threads=1, callback=spy).fit(X, y)
    assert seen and set(seen) == {1}
    plain = SparseGPRegressor(n_active=15, n_em_iter=1).fit(X, y)
    np.testing.assert_allclose(limited.predict(X), plain.predict(X), rtol=1e-6)


def test_callback_reports_progress():
    X, y, _ = raw_problem(100)
    events = []
    SparseGPRegressor(n_active=20, n_em_iter=2, batch_size=5, callback=events.append).fit(X, y)
    stages = [e.stage for e in events]
    assert stages.count("m_step") == 2 and stages[-1] == "done"
    assert max(e.n_active for e in events) == 20


def test_save_load_reproduces_predictions_exactly(tmp_path):
    X, y, rng = raw_problem(100)
    Y = np.column_stack([y, -y + X[:, 0]])
    model = SparseGPRegressor(n_active=30, n_em_iter=2, random_state=0).fit(X, Y)
    path = tmp_path / "m.ggp"
    model.save(path)
    loaded = greedygp.load(path)
    Xs = rng.normal(size=(50, 3))
    mean, std = model.predict(Xs, return_std=True)
    mean2, std2 = loaded.predict(Xs, return_std=True)
    np.testing.assert_array_equal(mean, mean2)
    np.testing.assert_array_equal(std, std2)
    for a, b in zip(model.active_set_, loaded.active_set_, strict=True):
        np.testing.assert_array_equal(a, b)
    assert loaded.nll_trace_ == model.nll_trace_
    np.testing.assert_allclose(loaded.log_marginal_likelihood(), model.log_marginal_likelihood())
    # a mean-only file predicts the same mean and refuses the std
    model.save(tmp_path / "mean.ggp", include_variance=False)
    mean_only = greedygp.load(tmp_path / "mean.ggp")
    np.testing.assert_array_equal(mean_only.predict(Xs), mean)
    with pytest.raises(ValueError, match="without the factors"):
        mean_only.predict(Xs, return_std=True)


def test_noisy_std_adds_noise_variance():
    X, y, _ = raw_problem(80)
    model = SparseGPRegressor(n_active=20, n_em_iter=1).fit(X, y)
    _, latent = model.predict(X[:5], return_std=True)
    _, noisy = model.predict(X[:5], return_std=True, include_noise=True)
    np.testing.assert_allclose(noisy**2 - latent**2, model.hyperparameters_[0]["noise_var"])


@pytest.mark.parametrize(
    "X, y, message",
    [
        (np.array([[1.0, np.nan], [2.0, 3.0]]), np.array([1.0, 2.0]), "NaN"),
        (np.array([[1.0, np.inf], [2.0, 3.0]]), np.array([1.0, 2.0]), "infinity"),
        (np.ones((3, 2)), np.array([1.0, np.nan, 2.0]), "NaN"),
        (np.ones((3, 2)), np.ones(4), "inconsistent numbers of samples"),
        (np.ones((0, 2)), np.ones(0), "0 sample"),
        (np.array([["a", "b"], ["c", "d"]]), np.ones(2), "could not convert"),
    ],
)
def test_bad_input_names_the_problem(X, y, message):
    with pytest.raises(ValueError, match=message):
        SparseGPRegressor(n_active=5).fit(X, y)


@pytest.mark.parametrize(
    "params, message",
    [
        ({"criterion": "maxerr"}, "'criterion' parameter of SparseGPRegressor must be a str"),
        ({"n_active": 0}, r"'n_active' parameter of SparseGPRegressor must be an int in the"),
        ({"batch_size": 0}, "batch_size"),
        ({"n_em_iter": -1}, "n_em_iter"),
        ({"em_schedule": "online"}, "em_schedule"),
        ({"noise_var": -1.0}, "noise_var must be finite and positive"),
        ({"lengthscale": [1.0, 2.0]}, "lengthscale must be a scalar or have 3"),
        ({"blas_threads": 0}, r"'blas_threads' parameter .* must be an int in the range \[1"),
        ({"optimize_max_samples": -5}, "'optimize_max_samples' parameter .* must be an int"),
        ({"m_step_max_samples": -5}, "'m_step_max_samples' parameter .* must be an int"),
        ({"random_state": "seed"}, "'random_state' parameter"),
    ],
)
def test_bad_parameters_are_rejected(params, message):
    X, y, _ = raw_problem(20)
    with pytest.raises(ValueError, match=message):
        SparseGPRegressor(**params).fit(X, y)


def test_predict_checks_width():
    X, y, _ = raw_problem(30)
    model = SparseGPRegressor(n_active=5, n_em_iter=0).fit(X, y)
    with pytest.raises(ValueError, match="3 features"):
        model.predict(np.ones((2, 4)))


@parametrize_with_checks([SparseGPRegressor(n_active=15, n_em_iter=2, random_state=0)])
def test_sklearn_estimator_checks(estimator, check):
    check(estimator)


def test_variances_per_output():
    X, y, _ = raw_problem(60)
    Y = np.column_stack([y, 0.01 * y])
    kwargs = dict(n_active=10, n_em_iter=0, lengthscale=2.0)
    both = SparseGPRegressor(signal_var=[30.0, 0.003], noise_var=[2.0, 2e-4], **kwargs).fit(X, Y)
    hyp = both.hyperparameters_
    np.testing.assert_allclose([hyp[0]["noise_var"], hyp[1]["noise_var"]], [2.0, 2e-4])
    np.testing.assert_allclose([hyp[0]["signal_var"], hyp[1]["signal_var"]], [30.0, 0.003])
    with pytest.raises(ValueError, match="one entry per output"):
        SparseGPRegressor(noise_var=[1.0, 2.0, 3.0], **kwargs).fit(X, Y)


@pytest.mark.parametrize(
    "make",
    [
        lambda cb: SparseGPRegressor(n_active=8, n_em_iter=1, m_step_iter=2, callback=cb),
        lambda cb: greedygp.FITCRegressor(n_active=6, n_steps=3, callback=cb),
        lambda cb: greedygp.ExactGPRegressor(max_iter=3, n_starts=1, callback=cb),
    ],
)
def test_a_failed_fit_leaves_the_model_unfitted(make):
    # a fit that raised (an interrupt, a callback, a bad y) left predictors_ in place: the
    # exact GP predicted the outputs that had finished, the others said "need at least
    # one array to concatenate", and a refit that failed in validation predicted the old
    # outputs with the new input standardisation
    from sklearn.exceptions import NotFittedError
    from sklearn.utils.validation import check_is_fitted

    X, y, _ = raw_problem(40)
    Y = np.column_stack([y, 2.0 * y])

    def stop(progress):
        if progress.output == 1:
            raise KeyboardInterrupt

    model = make(stop)
    with pytest.raises(KeyboardInterrupt):
        model.fit(X, Y)
    with pytest.raises(NotFittedError):
        model.predict(X[:2])
    with pytest.raises(NotFittedError):  # scikit-learn's own check (Pipeline, clone users)
        check_is_fitted(model)
    model.set_params(callback=None).fit(X, Y)
    assert model.predict(X[:2]).shape == (2, 2)
    check_is_fitted(model)
    with pytest.raises(ValueError, match="standard deviation"):
        model.fit(10.0 * X + 5.0, 1e200 * Y)
    with pytest.raises(NotFittedError):
        model.predict(X[:2])
    with pytest.raises(NotFittedError):
        check_is_fitted(model)
    # and none of the first fit's attributes (n_active_, hyperparameters_...) lingers
    assert [k for k in vars(model) if k.endswith("_") and not k.startswith("_")] == []
    if isinstance(model, SparseGPRegressor):  # partial_fit on it is fit, as unfitted
        model.partial_fit(X, Y)
        assert model.n_samples_seen_ == 40


@pytest.mark.parametrize(
    "make",
    [
        lambda: SparseGPRegressor(n_active=12, n_em_iter=2, m_step_iter=3, batch_size=4,
                                  random_state=0),
        lambda: greedygp.FITCRegressor(n_active=6, n_steps=4, random_state=0),
        lambda: greedygp.ExactGPRegressor(max_iter=4, n_starts=1, random_state=0),
    ],
)
def test_the_memory_layout_of_x_does_not_change_the_model(make):
    # a column-major X (a DataFrame, a MATLAB file) rounded the products differently:
    # predictions 6e-10 apart from the same numbers in row-major order
    X, y, _ = raw_problem(60)
    Y = np.column_stack([y, np.cos(y)])
    Xf, Xt = np.asfortranarray(X), X[:7]
    rowmajor, colmajor = make().fit(X, Y), make().fit(Xf, Y)
    mean, std = rowmajor.predict(Xt, return_std=True)
    mean_f, std_f = colmajor.predict(np.asfortranarray(Xt), return_std=True)
    np.testing.assert_array_equal(mean_f, mean)
    np.testing.assert_array_equal(std_f, std)
    np.testing.assert_array_equal(colmajor.predict(Xt), mean)


def test_masked_arrays_are_refused_not_unmasked():
    # np.asarray (scikit-learn's validation) drops the mask: the values under it were
    # fitted and predicted from as they are
    X, y, _ = raw_problem(40)
    Xm = np.ma.masked_array(X, mask=np.zeros_like(X, dtype=bool))
    Xm[3, 1] = np.ma.masked
    model = SparseGPRegressor(n_active=8, n_em_iter=0)
    with pytest.raises(TypeError, match=r"X is a masked array.*X.filled"):
        model.fit(Xm, y)
    with pytest.raises(TypeError, match="y is a masked array"):
        model.fit(X, np.ma.masked_less(y, 0.0))
    model.fit(X, y)
    with pytest.raises(TypeError, match="X is a masked array"):
        model.predict(Xm)
    with pytest.raises(TypeError, match="X is a masked array"):
        model.partial_fit(Xm, y)
    with pytest.raises(TypeError, match="X is a masked array"):
        greedygp.FITCRegressor(n_active=5, n_steps=2).fit(Xm, y)
