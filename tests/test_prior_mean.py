"""prior_mean=: the GP of the residual of a parametric model (semi-parametric GP).

A model fitted with ``prior_mean=f`` must equal the same model fitted on ``y - f(X)``
with ``f(X)`` added to its mean; the model file records that ``f`` is required, and a
model loaded without it refuses to predict rather than return the residual.
"""

import json

import numpy as np
import pytest
from reference import smooth_problem

import greedygp
from greedygp import ExactGPRegressor, FITCRegressor, SparseGPRegressor, stack_outputs
from greedygp.model_file import read_model


def linear_trend(X):
    """A parametric model of the targets: a plane in the inputs."""
    return 4.0 * X[:, 0] - 2.0 * X[:, 1] + 10.0


def two_trends(X):
    return np.column_stack([linear_trend(X), np.sin(X[:, 2])])


def problem(n=80, seed=0):
    X, y = smooth_problem(n, seed=seed)
    return X, y + linear_trend(X)


ESTIMATORS = {
    "dtc": lambda **kw: SparseGPRegressor(n_active=20, n_em_iter=2, random_state=0, **kw),
    "fitc": lambda **kw: FITCRegressor(n_active=10, n_steps=10, random_state=0, **kw),
    "exact": lambda **kw: ExactGPRegressor(
        optimize_max_samples=50, max_iter=10, random_state=0, **kw
    ),
}


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_prior_mean_equals_fitting_the_residual(name):
    X, y = problem()
    Xs, _ = problem(9, seed=1)
    make = ESTIMATORS[name]
    with_prior = make(prior_mean=linear_trend).fit(X, y)
    on_residual = make().fit(X, y - linear_trend(X))
    mean, std = with_prior.predict(Xs, return_std=True)
    ref_mean, ref_std = on_residual.predict(Xs, return_std=True)
    np.testing.assert_allclose(mean, ref_mean + linear_trend(Xs), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(std, ref_std)
    _, cov = with_prior.predict(Xs, return_cov=True)
    np.testing.assert_array_equal(cov, on_residual.predict(Xs, return_cov=True)[1])
    np.testing.assert_allclose(
        with_prior.sample_y(Xs, 3), on_residual.sample_y(Xs, 3) + linear_trend(Xs)[:, None],
        rtol=1e-12, atol=1e-12,
    )
    assert with_prior.log_marginal_likelihood_value_ == pytest.approx(
        on_residual.log_marginal_likelihood_value_, rel=1e-12
    )
    theta = with_prior.theta_ + 0.1
    assert with_prior.log_marginal_likelihood(theta) == pytest.approx(
        on_residual.log_marginal_likelihood(theta), rel=1e-12
    )


def test_prior_mean_helps_where_the_data_run_out():
    """Far from the data the GP reverts to its prior: with a prior mean, to the trend."""
    X, y = problem(150)
    far = np.array([[6.0, -6.0, 0.0], [-7.0, 5.0, 1.0]])
    plain = SparseGPRegressor(n_active=30, n_em_iter=3, random_state=0).fit(X, y)
    semi = SparseGPRegressor(n_active=30, n_em_iter=3, random_state=0, prior_mean=linear_trend)
    semi.fit(X, y)
    truth = linear_trend(far)
    assert np.max(np.abs(semi.predict(far) - truth)) < 2.0
    assert np.min(np.abs(plain.predict(far) - truth)) > 20.0


def test_partial_fit_subtracts_the_prior_mean_too():
    X, y = problem(120)
    make = lambda **kw: SparseGPRegressor(n_active=15, n_em_iter=1, random_state=0, **kw)  # noqa: E731
    semi = make(prior_mean=linear_trend).fit(X[:80], y[:80]).partial_fit(X[80:], y[80:])
    residual = y - linear_trend(X)
    ref = make().fit(X[:80], residual[:80]).partial_fit(X[80:], residual[80:])
    Xs, _ = problem(6, seed=2)
    np.testing.assert_allclose(semi.predict(Xs), ref.predict(Xs) + linear_trend(Xs), rtol=1e-12)


def test_several_outputs_with_one_prior_per_column():
    X, y = problem()
    Y = np.column_stack([y, np.sin(X[:, 2]) + 0.1 * np.cos(X[:, 0])])
    model = SparseGPRegressor(n_active=20, n_em_iter=1, random_state=0, prior_mean=two_trends)
    model.fit(X, Y)
    ref = SparseGPRegressor(n_active=20, n_em_iter=1, random_state=0).fit(X, Y - two_trends(X))
    np.testing.assert_allclose(model.predict(X[:5]), ref.predict(X[:5]) + two_trends(X[:5]))


@pytest.mark.parametrize(
    "prior, message",
    [
        (lambda X: np.zeros(3), r"returned shape \(3,\)"),
        (lambda X: np.column_stack([X[:, 0], X[:, 0]]), r"expected \(80,\) or \(80, 1\)"),
        (lambda X: np.full(X.shape[0], np.nan), "NaN or infinity"),
        (lambda X: ["a"] * X.shape[0], "did not return numbers"),
        (3.0, "prior_mean.* must be (None or )?a callable"),
    ],
)
def test_bad_prior_mean_is_a_clear_error(prior, message):
    X, y = problem()
    for make in ESTIMATORS.values():
        with pytest.raises(ValueError, match=message):
            make(prior_mean=prior).fit(X, y)


def test_prior_mean_must_match_the_fit():
    X, y = problem()
    model = SparseGPRegressor(n_active=10, n_em_iter=0, prior_mean=linear_trend).fit(X, y)
    model.set_params(prior_mean=None)
    with pytest.raises(ValueError, match="fitted with a prior mean"):
        model.predict(X[:2])
    plain = SparseGPRegressor(n_active=10, n_em_iter=0).fit(X, y)
    plain.set_params(prior_mean=linear_trend)
    with pytest.raises(ValueError, match="has none"):
        plain.predict(X[:2])
    exact = ExactGPRegressor(optimizer=None, prior_mean=linear_trend).fit(X, y)
    exact.set_params(prior_mean=None)
    with pytest.raises(ValueError, match="fitted with a prior mean"):
        exact.predict(X[:2])


def test_model_file_records_the_prior_mean_and_load_takes_it(tmp_path):
    X, y = problem()
    model = FITCRegressor(n_active=8, n_steps=5, random_state=0, prior_mean=linear_trend)
    model.fit(X, y)
    path = tmp_path / "semi.ggp"
    model.save(path)
    meta = read_model(path).metadata
    assert meta["prior_mean_required"] is True
    assert meta["prior_mean_name"].endswith("linear_trend")
    blind = greedygp.load(path)
    with pytest.raises(ValueError, match="fitted with a prior mean"):
        blind.predict(X[:3])
    loaded = greedygp.load(path, prior_mean=linear_trend)
    np.testing.assert_array_equal(loaded.predict(X[:7]), model.predict(X[:7]))
    # a file without a prior mean refuses one
    plain_path = tmp_path / "plain.ggp"
    FITCRegressor(n_active=8, n_steps=2).fit(X, y).save(plain_path)
    assert read_model(plain_path).metadata["prior_mean_required"] is False
    with pytest.raises(ValueError, match="without a prior mean"):
        greedygp.load(plain_path, prior_mean=linear_trend)
    with pytest.raises(ValueError, match="callable"):
        greedygp.load(path, prior_mean="linear_trend")


def test_cli_info_shows_the_flag(tmp_path, capsys):
    from greedygp.cli import main

    X, y = problem()
    path = tmp_path / "semi.ggp"
    SparseGPRegressor(n_active=10, n_em_iter=0, prior_mean=linear_trend).fit(X, y).save(path)
    assert main(["info", "--json", str(path)]) == 0
    assert json.loads(capsys.readouterr().out)["prior_mean_required"] is True
    assert main(["info", str(path)]) == 0
    text = capsys.readouterr().out
    assert "prior mean required" in text
    # not listed as a parameter that load defaults: load requires it again
    assert "prior_mean (a function; required again: greedygp.load(path, prior_mean=f))" in text


def test_stack_outputs_joins_the_prior_means(tmp_path):
    X, y = problem()
    other = np.sin(X[:, 2]) + 0.1 * np.cos(X[:, 0])
    first = SparseGPRegressor(n_active=15, n_em_iter=1, random_state=0, prior_mean=linear_trend)
    first.fit(X, y)
    second = SparseGPRegressor(n_active=15, n_em_iter=1, random_state=0).fit(X, other)
    stacked = stack_outputs([first, second])
    expected = np.column_stack([first.predict(X[:6]), second.predict(X[:6])])
    np.testing.assert_allclose(stacked.predict(X[:6]), expected, rtol=1e-12)
    stacked.save(tmp_path / "both.ggp")
    assert read_model(tmp_path / "both.ggp").metadata["prior_mean_required"] is True
    loaded = greedygp.load(tmp_path / "both.ggp", prior_mean=lambda A: np.column_stack(
        [linear_trend(A), np.zeros(A.shape[0])]
    ))
    np.testing.assert_allclose(loaded.predict(X[:6]), expected, rtol=1e-12)
