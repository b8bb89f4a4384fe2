"""Shared estimator pieces: initial hyperparameters in the caller's units."""

import numpy as np
import pytest
from reference import smooth_problem
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel

from greedygp import ExactGPRegressor, SparseGPRegressor
from greedygp.base import initial_hyperparameters


def test_initial_hyperparameters_convert_units():
    x_scale = np.array([2.0, 4.0])
    hyp = initial_hyperparameters(
        [1.0, 2.0], 9.0, [18.0, 0.5], x_scale, 3.0, output=0, n_outputs=2, default_noise=0.5
    )
    np.testing.assert_allclose(hyp.lengthscale, [0.5, 0.5])
    np.testing.assert_allclose([hyp.signal_var, hyp.noise_var], [1.0, 2.0])
    default = initial_hyperparameters(None, None, None, x_scale, 3.0, default_noise=0.25)
    np.testing.assert_allclose(default.lengthscale, np.sqrt(2))
    np.testing.assert_allclose([default.signal_var, default.noise_var], [1.0, 0.25])
    with pytest.raises(ValueError, match="one entry per output"):
        initial_hyperparameters(None, None, [1, 2, 3], x_scale, 1.0, n_outputs=2, default_noise=0.1)


def test_exact_and_sparse_read_hyperparameters_in_the_same_units():
    X, y = smooth_problem(80)
    X = X * np.array([3.0, 0.5, 2.0])
    y = 4.0 * y + 1.0
    params = dict(lengthscale=np.array([2.0, 0.6, 1.5]), signal_var=20.0, noise_var=0.5)
    exact = ExactGPRegressor(optimizer=None, **params).fit(X, y)
    sparse = SparseGPRegressor(n_active=1000, n_em_iter=0, **params).fit(X, y)
    np.testing.assert_allclose(exact.predict(X[:10]), sparse.predict(X[:10]), rtol=1e-8)
    y_std = y.std()
    peer = GaussianProcessRegressor(
        ConstantKernel(20.0 / y_std**2, "fixed") * RBF(params["lengthscale"], "fixed"),
        alpha=0.5 / y_std**2,
        optimizer=None,
        normalize_y=True,
    ).fit(X, y)
    np.testing.assert_allclose(exact.predict(X[:10]), peer.predict(X[:10]), rtol=1e-8)
