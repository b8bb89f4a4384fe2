"""ExactGPRegressor against scikit-learn, dense references and finite differences."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from reference_fitc import exact_gp_dense
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, WhiteKernel
from sklearn.gaussian_process.kernels import ConstantKernel as C

from greedygp._optimize import minimize_lbfgsb
from greedygp.estimator import ExactGPRegressor
from greedygp.exact import exact_nll_and_grad
from greedygp.kernels import Hyperparameters


def _data(n=120, d=3, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d)) * np.array([1.0, 2.0, 0.5])[:d]
    y = np.sin(X[:, 0]) + 0.3 * X[:, 1] + 0.1 * rng.normal(size=n)
    return X, y, rng.normal(size=(40, d))


@pytest.mark.parametrize("block", [7, 2048])
def test_equals_sklearn_with_optimizer_none(block):
    X, y, Xt = _data()
    ell, sf2, sn2 = np.array([1.1, 2.3, 0.7]), 1.7, 0.02
    ours = ExactGPRegressor(
        optimizer=None, lengthscale=ell, signal_var=sf2, noise_var=sn2,
        standardize=False, chunk_size=block,
    ).fit(X, y)
    ref = GaussianProcessRegressor(
        C(sf2, "fixed") * RBF(ell, "fixed") + WhiteKernel(sn2, "fixed"),
        alpha=0.0, optimizer=None,
    ).fit(X, y)
    mu_r, std_r = ref.predict(Xt, return_std=True)  # WhiteKernel: noisy std
    mu, std = ours.predict(Xt, return_std=True, include_noise=True)
    np.testing.assert_allclose(mu, mu_r, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(std, std_r, rtol=1e-8)
    nll, _ = exact_nll_and_grad(ours.predictors_[0].hyperparameters, X, y)
    assert -nll == pytest.approx(ref.log_marginal_likelihood_value_, rel=1e-10)


def test_unstandardized_optimisation_warns_off_unit_scale():
    """standardize=False optimises with the standardized bounds and defaults in the
    caller's units: targets of variance 1e6 fitted sf2 = 1e3 (its bound), every
    length scale 1e-3 and test NMSE 1.0, silently."""
    X, y, _ = _data()
    with pytest.warns(UserWarning, match="y column 0 has standard deviation"):
        ExactGPRegressor(standardize=False, max_iter=3).fit(X, 1e3 * y)
    with pytest.warns(UserWarning, match="X column 1 has standard deviation"):
        ExactGPRegressor(standardize=False, max_iter=3).fit(X * [1.0, 1e4, 1.0], y)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # max_iter=3 stops at its cap, which warns as scikit-learn does (ConvergenceWarning,
        # tests/test_optimizer_outcome.py); here only the unit-scale UserWarning is at issue
        warnings.simplefilter("ignore", ConvergenceWarning)
        ExactGPRegressor(standardize=False, max_iter=3).fit(X, y)  # about unit scale
        ExactGPRegressor(standardize=False, optimizer=None).fit(X, 1e3 * y)  # fixed
        ExactGPRegressor(max_iter=3).fit(X, 1e3 * y)  # standardized


def test_standardized_fit_matches_dense_and_multi_output():
    X, y, Xt = _data(seed=1)
    Y = np.column_stack([y, 2 * y + X[:, 2]])
    est = ExactGPRegressor(optimize_max_samples=60, max_iter=30, random_state=0).fit(X, Y)
    mu, std = est.predict(Xt, return_std=True)
    assert mu.shape == (40, 2) and std.shape == (40, 2)
    for k in range(2):
        out = est.predictors_[k]
        h = out.hyperparameters
        Xs = (X - est.x_mean_) / est.x_scale_
        ys = (Y[:, k] - out.y_mean) / out.y_scale
        m_d, v_d, _ = exact_gp_dense(h, Xs, ys, (Xt - est.x_mean_) / est.x_scale_)
        np.testing.assert_allclose(mu[:, k], out.y_mean + out.y_scale * m_d, rtol=1e-7)
        np.testing.assert_allclose(std[:, k], out.y_scale * np.sqrt(v_d), rtol=1e-5)
    assert len(est.subset_) == 60
    assert est.score(X, Y) > 0.9


def test_subset_likelihood_gradient_matches_finite_differences():
    X, y, _ = _data(n=40, seed=2)
    hyp = Hyperparameters(np.log([0.9, 1.5, 0.8]), 0.2, float(np.log(0.05)))
    nll, g = exact_nll_and_grad(hyp, X, y)
    _, _, nll_d = exact_gp_dense(hyp, X, y, X[:1])
    assert nll == pytest.approx(nll_d, rel=1e-10)
    th, h = hyp.to_vector(), 1e-6
    fd = [
        (exact_nll_and_grad(Hyperparameters.from_vector(th + h * e), X, y)[0]
         - exact_nll_and_grad(Hyperparameters.from_vector(th - h * e), X, y)[0]) / (2 * h)
        for e in np.eye(th.size)
    ]
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-7)


def test_optimizer_lowers_subset_nll():
    X, y, _ = _data(n=150, seed=3)
    est0 = ExactGPRegressor(optimizer=None, optimize_max_samples=80, random_state=0).fit(X, y)
    est = ExactGPRegressor(optimize_max_samples=80, max_iter=50, random_state=0).fit(X, y)
    Xs = (X - est.x_mean_) / est.x_scale_
    out = est.predictors_[0]
    ys = (y - out.y_mean) / out.y_scale
    sub = est.subset_
    assert (exact_nll_and_grad(out.hyperparameters, Xs[sub], ys[sub])[0]
            < exact_nll_and_grad(est0.predictors_[0].hyperparameters, Xs[sub], ys[sub])[0])


def test_errors():
    X, y, _ = _data(n=20)
    with pytest.raises(ValueError):
        ExactGPRegressor().fit(np.where(X > 1, np.inf, X), y)
    with pytest.raises(ValueError, match="'optimizer' parameter of ExactGPRegressor"):
        ExactGPRegressor(optimizer="adam").fit(X, y)
    with pytest.raises(ValueError, match="'optimize_max_samples' parameter of ExactGPRegressor"):
        ExactGPRegressor(optimize_max_samples=0).fit(X, y)
    est = ExactGPRegressor(keep_factor=False, max_iter=2).fit(X, y)
    assert est.predict(X).shape == (20,)
    with pytest.raises(ValueError, match="keep_factor"):
        est.predict(X, return_std=True)


def test_hyperparameters_are_dicts_in_the_callers_units():
    X, y, _ = _data()
    ell, sf2, sn2 = np.array([1.1, 2.3, 0.7]), 1.7, 0.02
    est = ExactGPRegressor(optimizer=None, lengthscale=ell, signal_var=sf2, noise_var=sn2)
    h = est.fit(X, 10.0 * y).hyperparameters_[0]
    np.testing.assert_allclose(h["lengthscale"], ell, rtol=1e-12)
    np.testing.assert_allclose([h["signal_var"], h["noise_var"]], [sf2, sn2], rtol=1e-12)


def test_the_shared_predictor_holds_the_exact_gp_and_its_file_round_trips(tmp_path):
    import greedygp

    X, y, Xt = _data(n=60)
    est = ExactGPRegressor(optimize_max_samples=40, max_iter=10, random_state=0).fit(X, y)
    out = est.predictors_[0]
    assert out.n_active == 60 and est.n_active_.tolist() == [60]
    Xs = (X - est.x_mean_) / est.x_scale_
    m_d, v_d, nll_d = exact_gp_dense(out.hyperparameters, Xs, (y - out.y_mean) / out.y_scale,
                                     (Xt - est.x_mean_) / est.x_scale_)
    mean, std = est.predict(Xt, return_std=True)
    np.testing.assert_allclose(std, out.y_scale * np.sqrt(v_d), rtol=1e-7)
    est.save(tmp_path / "exact.ggp")
    back = greedygp.load(tmp_path / "exact.ggp")
    assert type(back) is ExactGPRegressor
    mean_b, std_b = back.predict(Xt, return_std=True)
    np.testing.assert_array_equal(mean_b, mean)
    np.testing.assert_array_equal(std_b, std)
    assert back.log_marginal_likelihood() == pytest.approx(est.log_marginal_likelihood(), rel=1e-15)
    lml = est.log_marginal_likelihood()
    assert -nll_d - 60 * np.log(out.y_scale) == pytest.approx(lml, rel=1e-9)


def test_old_parameter_names_warn_and_still_work():
    X, y, Xt = _data(n=50)
    new = ExactGPRegressor(optimize_max_samples=30, chunk_size=7, max_iter=5, random_state=0)
    old = ExactGPRegressor(n_subset=30, block_size=7, max_iter=5, random_state=0)
    with pytest.warns(FutureWarning) as record:
        old.fit(X, y)
    messages = sorted(str(w.message) for w in record)
    assert "'block_size' was renamed to 'chunk_size'" in messages[0]
    assert "'n_subset' was renamed to 'optimize_max_samples'" in messages[1]
    assert all(w.filename == __file__ for w in record)  # points at the caller
    np.testing.assert_array_equal(old.subset_, new.fit(X, y).subset_)
    np.testing.assert_array_equal(old.predict(Xt), new.predict(Xt))
    with pytest.raises(ValueError, match="'n_subset' parameter of ExactGPRegressor"):
        ExactGPRegressor(n_subset=0).fit(X, y)


def test_callback_gets_progress_events():
    from greedygp.em import Progress

    X, y, _ = _data(n=40)
    events = []
    ExactGPRegressor(optimize_max_samples=30, max_iter=4, callback=events.append).fit(X, y)
    assert all(isinstance(e, Progress) for e in events)
    assert [e.stage for e in events][-1] == "done"
    steps = [e.em_iteration for e in events if e.stage == "optimize"]
    # iterations are counted across the n_starts = 2 runs of at most 4 each
    assert steps == list(range(1, len(steps) + 1)) and 1 <= len(steps) <= 8
    # the total is that of both runs (the "done" event said max_iter = 4 alone)
    assert all(e.em_iteration <= e.n_em_iter == 8 for e in events)


def test_n_starts_keeps_the_best_of_the_runs():
    # start i of n_starts multiplies the initial noise by 10**i: the two-start fit
    # must return the lower-NLL end of the two single-start fits it combines
    X, y, _ = _data(n=60)
    y_var = float(np.var(y))
    kw = dict(optimize_max_samples=60, max_iter=30, random_state=0)
    one = [
        ExactGPRegressor(n_starts=1, noise_var=f * y_var, **kw).fit(X, y) for f in (0.01, 0.1)
    ]
    both = ExactGPRegressor(n_starts=2, noise_var=0.01 * y_var, **kw).fit(X, y)
    nll = [-m.log_marginal_likelihood_value_ for m in one]
    winner = one[int(np.argmin(nll))]
    for key in ("lengthscale", "signal_var", "noise_var"):
        np.testing.assert_allclose(
            both.hyperparameters_[0][key], winner.hyperparameters_[0][key], rtol=1e-8
        )
    assert both.n_iter_[0] == one[0].n_iter_[0] + one[1].n_iter_[0]
    with pytest.raises(ValueError, match="n_starts"):
        ExactGPRegressor(n_starts=0).fit(X, y)


def test_every_start_is_distinct_and_within_the_noise_bounds(monkeypatch):
    # start i multiplied the 1 % noise by 10**i: from the 6th start (sn2 = 1e3) on, every
    # start lay past the upper bound 1e2, L-BFGS-B clipped it there and reran start 5
    import greedygp.estimator as estimator_module
    from greedygp._optimize import LOG_NOISE_VAR_BOUNDS

    starts = []

    def recording(objective, theta0, **kwargs):
        starts.append(np.array(theta0, copy=True))
        return minimize_lbfgsb(objective, theta0, **kwargs)

    monkeypatch.setattr(estimator_module, "minimize_lbfgsb", recording)
    X, y, _ = _data(n=40)
    ExactGPRegressor(n_starts=7, max_iter=2, random_state=0).fit(X, y)
    noise = np.array([theta[-1] for theta in starts])
    low, high = LOG_NOISE_VAR_BOUNDS
    assert noise.size == 7 and np.unique(noise).size == 7
    assert np.all((noise >= low - 1e-9) & (noise <= high + 1e-9))
    # the in-bound starts are those of before, bit for bit: 1 % times 10**i, i <= 4
    first = starts[0][-1]
    assert [float(v) for v in noise[:5]] == [first + i * np.log(10.0) for i in range(5)]
    # past the upper bound they go down: 1e-3, 1e-4 of the target variance
    np.testing.assert_allclose(noise[5:], [first - np.log(10.0), first - 2 * np.log(10.0)])
    for theta in starts[1:]:
        np.testing.assert_array_equal(theta[:-1], starts[0][:-1])
    # 1e-7 .. 1e2 holds 10 starts for the default 1 %; one more is refused by name
    with pytest.raises(ValueError, match=r"n_starts=11 asks for more starts.*n_starts <= 10"):
        ExactGPRegressor(n_starts=11, max_iter=2).fit(X, y)
    # a start past the bound runs from the bound: the next start is 10 times below it
    starts.clear()
    ExactGPRegressor(n_starts=2, noise_var=1e3 * np.var(y), max_iter=2).fit(X, y)
    assert starts[0][-1] == pytest.approx(np.log(1e3))
    assert starts[1][-1] == pytest.approx(np.log(1e1))
    ExactGPRegressor(n_starts=11, optimizer=None).fit(X, y)  # no starts: nothing to refuse


@pytest.mark.slow
@pytest.mark.data
def test_two_starts_avoid_the_white_noise_fit_on_barrett_dof6():
    # regression: on the real WAM's X_hyper rows, DoF 6, the single 1 % noise start
    # stopped after 7 iterations at length scales of 0.2 input standard deviations
    # (a white-noise model: subset log marginal likelihood 323, test NMSE 0.99)
    from greedygp.datasets import DatasetNotFoundError, load_barrett

    try:
        ds = load_barrett("real")
    except DatasetNotFoundError as err:
        pytest.skip(f"IAS Barrett data not found: {err}")
    X, y = ds.X_hyper, ds.Y_hyper[:, 5]
    model = ExactGPRegressor(optimize_max_samples=None, random_state=0).fit(X, y)
    pred = model.predict(ds.X_test)
    nmse = np.mean((pred - ds.Y_test[:, 5]) ** 2) / np.var(ds.Y_test[:, 5])
    assert model.log_marginal_likelihood() > 1000.0
    assert nmse < 0.5


def test_one_failed_evaluation_does_not_end_the_optimisation(monkeypatch):
    """A subset NLL that raised LinAlgError once (the guard's (inf, 0)) made L-BFGS-B stop
    there: failing the 3rd evaluation ended the fit after 1 iteration (log marginal
    likelihood 77.5 against 124.4 without the failure; checked on the old
    _optimize.minimize_lbfgsb)."""
    import greedygp.estimator as estimator_module

    rng = np.random.default_rng(0)
    X = rng.uniform(-3, 3, size=(100, 2))
    y = np.sin(X[:, 0]) + 0.05 * rng.normal(size=100)
    kwargs = dict(max_iter=40, n_starts=1, random_state=0)
    clean = ExactGPRegressor(**kwargs).fit(X, y)
    original = estimator_module.exact_nll_and_grad
    calls = [0]

    def failing_once(*args):
        calls[0] += 1
        if calls[0] == 3:
            raise np.linalg.LinAlgError("degenerate trial point")
        return original(*args)

    monkeypatch.setattr(estimator_module, "exact_nll_and_grad", failing_once)
    once = ExactGPRegressor(**kwargs).fit(X, y)
    assert once.n_iter_[0] >= 10
    assert once.log_marginal_likelihood_value_ == pytest.approx(
        clean.log_marginal_likelihood_value_, abs=1e-3
    )


@pytest.mark.parametrize(
    "change, message",
    [
        # on the old code: a NaN or inf NLL returned, LinAlgError 'non-finite diagonal',
        # numpy's 'trsv: a has shape (20, 20), expected (5, 5)' and broadcasting errors
        (lambda X, y, h: (X, np.where(y > 0, np.nan, y), h), "y contains NaN"),
        (lambda X, y, h: (np.where(X > 1, np.inf, X), y, h), "X contains NaN or infinity"),
        (lambda X, y, h: (X, y[:5], h), r"y must have shape \(20,\), got \(5,\)"),
        (lambda X, y, h: (X[:, 0], y, h), "X must be 2-D"),
        (lambda X, y, h: (X, y, Hyperparameters(np.zeros(2), 0.0, -2.0)),
         "2 length scales for inputs of 3 columns"),
        (lambda X, y, h: (X, y + 1j, h), "y must hold real numbers"),
    ],
)
def test_exact_nll_names_bad_arguments(change, message):
    X, y, _ = _data(n=20)
    hyp = Hyperparameters(np.zeros(3), 0.0, -2.0)
    X, y, hyp = change(X, y, hyp)
    with pytest.raises(ValueError, match=message):
        exact_nll_and_grad(hyp, X, y)
