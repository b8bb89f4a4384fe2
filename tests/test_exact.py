"""ExactGPRegressor against scikit-learn, dense references and finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from reference_fitc import exact_gp_dense
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, WhiteKernel
from sklearn.gaussian_process.kernels import ConstantKernel as C

from greedygp.exact import ExactGPRegressor, exact_nll_and_grad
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
        standardize=False, block_size=block,
    ).fit(X, y)
    ref = GaussianProcessRegressor(
        C(sf2, "fixed") * RBF(ell, "fixed") + WhiteKernel(sn2, "fixed"),
        alpha=0.0, optimizer=None,
    ).fit(X, y)
    mu_r, std_r = ref.predict(Xt, return_std=True)  # WhiteKernel: noisy std
    mu, std = ours.predict(Xt, return_std=True, include_noise=True)
    np.testing.assert_allclose(mu, mu_r, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(std, std_r, rtol=1e-8)
    nll, _ = exact_nll_and_grad(ours.hyperparameters_[0], X, y)
    assert -nll == pytest.approx(ref.log_marginal_likelihood_value_, rel=1e-10)


def test_standardized_fit_matches_dense_and_multi_output():
    X, y, Xt = _data(seed=1)
    Y = np.column_stack([y, 2 * y + X[:, 2]])
    est = ExactGPRegressor(n_subset=60, max_iter=30, random_state=0).fit(X, Y)
    mu, std = est.predict(Xt, return_std=True)
    assert mu.shape == (40, 2) and std.shape == (40, 2)
    for k in range(2):
        h = est.hyperparameters_[k]
        Xs = (X - est.x_mean_) / est.x_scale_
        ys = (Y[:, k] - est.y_mean_[k]) / est.y_scale_[k]
        m_d, v_d, _ = exact_gp_dense(h, Xs, ys, (Xt - est.x_mean_) / est.x_scale_)
        np.testing.assert_allclose(mu[:, k], est.y_mean_[k] + est.y_scale_[k] * m_d, rtol=1e-7)
        np.testing.assert_allclose(std[:, k], est.y_scale_[k] * np.sqrt(v_d), rtol=1e-5)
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
    est0 = ExactGPRegressor(optimizer=None, n_subset=80, random_state=0).fit(X, y)
    est = ExactGPRegressor(n_subset=80, max_iter=50, random_state=0).fit(X, y)
    Xs = (X - est.x_mean_) / est.x_scale_
    ys = (y - est.y_mean_[0]) / est.y_scale_[0]
    sub = est.subset_
    assert (exact_nll_and_grad(est.hyperparameters_[0], Xs[sub], ys[sub])[0]
            < exact_nll_and_grad(est0.hyperparameters_[0], Xs[sub], ys[sub])[0])


def test_errors():
    X, y, _ = _data(n=20)
    with pytest.raises(ValueError):
        ExactGPRegressor().fit(np.where(X > 1, np.inf, X), y)
    with pytest.raises(ValueError, match="optimizer"):
        ExactGPRegressor(optimizer="adam").fit(X, y)
    with pytest.raises(ValueError, match="n_subset"):
        ExactGPRegressor(n_subset=0).fit(X, y)
    est = ExactGPRegressor(keep_factor=False, max_iter=2).fit(X, y)
    assert est.predict(X).shape == (20,)
    with pytest.raises(ValueError, match="keep_factor"):
        est.predict(X, return_std=True)
    with pytest.raises(NotImplementedError):
        est.save("x.ggp")
