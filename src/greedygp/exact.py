"""Full GP regression baseline (DESIGN §5): hyperparameters from a subset, exact prediction.

As in the paper's comparison (Sec. IV-A, after Nguyen-Tuong et al.), the SE-ARD
hyperparameters are fitted on the exact marginal likelihood of a random subset of
``n_subset`` training rows, and prediction then conditions on *all* n rows:

    K = K(X, X) + sn2 I = L L^T,     a = K^-1 y = L^-T L^-1 y,
    mean(x*) = k(x*, X) a,           latent var(x*) = sf2 - ||L^-1 k(X, x*)||^2.

Memory: ``K`` is built in row blocks straight into one n×n array and factorised
(n = 15k: 1.8 GB for ``K`` plus the factor); test points are processed in blocks
of ``block_size`` rows, so nothing larger than n×n and n×block is ever held. The
factor is kept only with ``keep_factor=True`` (needed for ``return_std``).

Subset likelihood and gradient (dense, ``s = n_subset``):

    NLL = ½ y^T a + Σ log L_ii + s/2 log 2π,
    dNLL/dθ = ½ tr((K^-1 - a a^T) dK/dθ),

contracted with :meth:`SquaredExponentialARD.contract_hyper_gradient`; the noise
term is ``½ sn2 tr(K^-1 - a a^T)``. ``K^-1`` is a weight matrix of the gradient, so it
is formed by two triangular solves against the identity.

Model files: an exact GP is not written to the sparse model-file format (its
"active set" would be all n training rows and its factors n×n); :meth:`save` raises
``NotImplementedError`` saying so.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.utils.validation import check_is_fitted, validate_data

from . import _gpr
from ._linalg import jittered_cholesky, solve_lower, solve_upper_from_lower
from ._optimize import LOG_2PI, hyperparameter_bounds, minimize_lbfgsb
from .base import (
    TARGET_SCALE_RANGE,
    check_integer_params,
    initial_hyperparameters,
    standardize_columns,
)
from .kernels import Hyperparameters

__all__ = ["ExactGPRegressor", "exact_nll_and_grad"]


def exact_nll_and_grad(
    hyp: Hyperparameters, X: np.ndarray, y: np.ndarray
) -> tuple[float, np.ndarray]:
    """Exact GP NLL ``-log N(y | 0, K + sn2 I)`` and its gradient in ``theta``.

    Parameters
    ----------
    hyp : Hyperparameters
    X : ndarray of shape (s, d)
    y : ndarray of shape (s,)

    Returns
    -------
    nll : float
    grad : ndarray of shape (d + 2,)
        ``dNLL / d[log ell, log sf2, log sn2]``.
    """
    kern = hyp.kernel()
    s = X.shape[0]
    K_f = kern.evaluate(X, X)
    # L = chol(K_f + sn2 I);  a = L^-T L^-1 y
    L, _ = jittered_cholesky(K_f + hyp.noise_var * np.eye(s))
    a = solve_upper_from_lower(L, solve_lower(L, y))
    nll = 0.5 * float(y @ a) + float(np.sum(np.log(np.diag(L)))) + 0.5 * s * LOG_2PI
    # W = K^-1 - a a^T, with K^-1 from solves against I
    K_inv = solve_upper_from_lower(L, solve_lower(L, np.eye(s)))
    W = K_inv - np.outer(a, a)
    g_kern = 0.5 * kern.contract_hyper_gradient(W * K_f, X, X)
    g_noise = 0.5 * hyp.noise_var * float(np.trace(W))
    return nll, np.concatenate([g_kern, [g_noise]])


class ExactGPRegressor(RegressorMixin, BaseEstimator):
    """Exact GP regression on all n points, hyperparameters from a random subset.

    Parameters
    ----------
    n_subset : int, default=2000
        Rows used for the hyperparameter fit (capped at n).
    optimizer : {"lbfgs", None}, default="lbfgs"
        ``None`` keeps the initial hyperparameters (as scikit-learn's ``optimizer=None``).
    max_iter : int, default=200
        L-BFGS-B iterations on the subset likelihood.
    lengthscale : float or array-like of shape (d,) or None
        Initial length scales in input units (default ``sqrt(d)`` input standard
        deviations), as for ``SparseGPRegressor``.
    signal_var, noise_var : float, array-like of shape (k,) or None
        Initial ``sf2``, ``sn2`` in squared target units, one for all outputs or one
        per output (defaults: the target variance and 1% of it).
        The noise default is lower than :class:`SparseGPRegressor`'s half of the
        variance on purpose: that guards the DTC's first M-step, taken with a tenth
        of the active set; here the likelihood sees the whole model from the start.
    standardize : bool, default=True
        Standardize inputs and targets internally (False: hyperparameters are in the
        caller's units, which is how it is compared with scikit-learn).
    keep_factor : bool, default=True
        Keep the n×n Cholesky factor per output, needed by ``return_std``; False
        halves memory when only the mean is wanted.
    block_size : int, default=2048
        Rows per block when building ``K`` and when predicting.
    random_state : int, Generator or None
        Seeds the subset.
    prior_mean : callable or None, default=None
        A function ``X (n, d) -> y (n,) or (n, k)`` in the caller's units; the GP
        models the residual ``y - prior_mean(X)`` and prediction adds it back (as
        for :class:`SparseGPRegressor`).
    verbose : bool, default=False
        Show a tqdm progress bar per output (L-BFGS-B iterations on the subset)
        during ``fit``.

    Attributes
    ----------
    hyperparameters_ : list of Hyperparameters
        Per output, in the (possibly standardized) units the model works in.
    alpha_ : list of ndarray of shape (n,)
        ``K^-1 y`` per output.
    subset_ : ndarray of int
        Rows of the hyperparameter subset.
    fit_time_ : list of float
        Seconds per output (subset optimization plus the exact factorisation).
    n_iter_ : ndarray of int, shape (k,)
        L-BFGS-B iterations per output (0 with ``optimizer=None``).
    log_marginal_likelihood_value_ : float or ndarray of shape (k,)
        Log marginal likelihood of all n training targets at the fitted
        hyperparameters, in the caller's target units (see
        :meth:`log_marginal_likelihood`).

    Examples
    --------
    >>> import numpy as np
    >>> from greedygp import ExactGPRegressor
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-3, 3, size=(300, 2))
    >>> y = np.sin(X[:, 0]) * np.cos(X[:, 1]) + 0.05 * rng.standard_normal(300)
    >>> model = ExactGPRegressor(n_subset=100, max_iter=50, random_state=0).fit(X, y)
    >>> bool(model.score(X, y) > 0.95)
    True
    >>> mean, std = model.predict(X[:3], return_std=True, include_noise=True)
    >>> std.shape
    (3,)
    """

    def __init__(
        self,
        n_subset: int = 2000,
        optimizer: str | None = "lbfgs",
        max_iter: int = 200,
        lengthscale: float | np.ndarray | None = None,
        signal_var: float | None = None,
        noise_var: float | None = None,
        standardize: bool = True,
        keep_factor: bool = True,
        block_size: int = 2048,
        random_state: Any = None,
        prior_mean: Callable[[np.ndarray], Any] | None = None,
        verbose: bool = False,
    ):
        self.n_subset = n_subset
        self.optimizer = optimizer
        self.max_iter = max_iter
        self.lengthscale = lengthscale
        self.signal_var = signal_var
        self.noise_var = noise_var
        self.standardize = standardize
        self.keep_factor = keep_factor
        self.block_size = block_size
        self.random_state = random_state
        self.prior_mean = prior_mean
        self.verbose = verbose

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.multi_output = True
        tags.target_tags.single_output = True
        return tags

    def _check_params(self) -> None:
        if self.optimizer not in ("lbfgs", None):
            raise ValueError(f"optimizer must be 'lbfgs' or None, got {self.optimizer!r}")
        check_integer_params(self, {"n_subset": 1, "block_size": 1, "max_iter": 0})

    def _factorise(self, hyp: Hyperparameters, X: np.ndarray) -> np.ndarray:
        """``L = chol(K(X, X) + sn2 I)``, ``K`` built block by block in one n×n array."""
        kern = hyp.kernel()
        n = X.shape[0]
        K = np.empty((n, n))
        Zs = kern.scale(X)
        for start in range(0, n, self.block_size):
            rows = slice(start, min(start + self.block_size, n))
            K[rows] = kern.evaluate_scaled(Zs[rows], Zs)
        K[np.diag_indices(n)] += hyp.noise_var
        L, _ = jittered_cholesky(K)
        return L

    def fit(self, X: Any, y: Any) -> ExactGPRegressor:
        """Fit hyperparameters on a subset, then factorise the full kernel matrix.

        Parameters
        ----------
        X : array-like of shape (n, d)
        y : array-like of shape (n,) or (n, k)

        Returns
        -------
        self
        """
        self._check_params()
        X, y = validate_data(self, X, y, multi_output=True, y_numeric=True, dtype=np.float64)
        self._y_2d = y.ndim == 2
        Y = y.reshape(y.shape[0], -1)
        n, d = X.shape
        _gpr.check_prior_mean(self.prior_mean)
        self._prior_mean_required = self.prior_mean is not None
        if self.prior_mean is not None:
            Y = Y - _gpr.evaluate_prior_mean(self.prior_mean, X, Y.shape[1])
        if self.standardize:
            self.x_mean_, self.x_scale_ = standardize_columns(X, what="X")
            self.y_mean_, self.y_scale_ = standardize_columns(
                Y, what="y", scale_range=TARGET_SCALE_RANGE
            )
        else:
            self.x_mean_, self.x_scale_ = np.zeros(d), np.ones(d)
            self.y_mean_, self.y_scale_ = np.zeros(Y.shape[1]), np.ones(Y.shape[1])
        Xs = (X - self.x_mean_) / self.x_scale_
        Ys = (Y - self.y_mean_) / self.y_scale_
        rng = np.random.default_rng(self.random_state)
        s = min(int(self.n_subset), n)
        self.subset_ = np.sort(rng.choice(n, size=s, replace=False))
        bounds = hyperparameter_bounds(d)
        self.hyperparameters_: list[Hyperparameters] = []
        self.alpha_: list[np.ndarray] = []
        self._factors: list[np.ndarray | None] = []
        self.fit_time_: list[float] = []
        self.n_iter_ = np.zeros(Ys.shape[1], dtype=int)
        self._nll: list[float] = []
        bar = _gpr.FitProgressBar("eval") if self.verbose else None
        try:
            self._fit_outputs(Xs, Ys, bounds, bar)
        finally:
            if bar is not None:
                bar.close()
        self._X_train = Xs
        self._Y_train = Ys
        return self

    def _fit_outputs(
        self,
        Xs: np.ndarray,
        Ys: np.ndarray,
        bounds: list[tuple[float, float]],
        bar: _gpr.FitProgressBar | None,
    ) -> None:
        n_outputs = Ys.shape[1]
        for k in range(n_outputs):
            t0 = time.perf_counter()
            hyp0 = initial_hyperparameters(
                self.lengthscale,
                self.signal_var,
                self.noise_var,
                self.x_scale_,
                float(self.y_scale_[k]),
                output=k,
                n_outputs=Ys.shape[1],
                default_noise=0.01,
            )
            hyp = hyp0
            if self.optimizer == "lbfgs" and self.max_iter > 0:
                Xsub, ysub = Xs[self.subset_], Ys[self.subset_, k]

                def fun(theta, Xsub=Xsub, ysub=ysub):
                    return exact_nll_and_grad(Hyperparameters.from_vector(theta), Xsub, ysub)

                iterations = [0]

                def show(_, k=k, iterations=iterations):
                    iterations[0] += 1
                    if bar is not None:
                        bar.update(k, n_outputs, iterations[0], int(self.max_iter))

                res, accepted = minimize_lbfgsb(
                    fun,
                    hyp0.to_vector(),
                    max_iter=int(self.max_iter),
                    bounds=bounds,
                    callback=show,
                )
                if accepted:
                    hyp = Hyperparameters.from_vector(res.x)
                self.n_iter_[k] = int(res.nit)
            # exact conditioning on all n rows: a = L^-T L^-1 y
            L = self._factorise(hyp, Xs)
            a = solve_upper_from_lower(L, solve_lower(L, Ys[:, k]))
            # NLL of all n rows: ½ y^T a + Σ log L_ii + n/2 log 2π
            n = Xs.shape[0]
            self._nll.append(
                0.5 * float(Ys[:, k] @ a) + float(np.sum(np.log(np.diag(L)))) + 0.5 * n * LOG_2PI
            )
            self.hyperparameters_.append(hyp)
            self.alpha_.append(a)
            self._factors.append(L if self.keep_factor else None)
            del L
            self.fit_time_.append(time.perf_counter() - t0)

    def predict(
        self,
        X: Any,
        return_std: bool = False,
        return_cov: bool = False,
        include_noise: bool = False,
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Exact predictive mean (and standard deviation or covariance), in blocks of test rows.

        Conventions as :meth:`greedygp.SparseGPRegressor.predict`: latent standard
        deviation and covariance unless ``include_noise``.

        Parameters
        ----------
        X : array-like of shape (n*, d)
        return_std : bool
        return_cov : bool
            Also return the joint covariance of the test points, shape (n*, n*)
            per output; at most one of ``return_std`` and ``return_cov``.
        include_noise : bool
            With ``return_std``: ``sqrt(latent + sn2)`` instead of the latent std;
            with ``return_cov``: ``sn2`` added to the diagonal.

        Returns
        -------
        mean : ndarray of shape (n*,) or (n*, k)
            With ``prior_mean(X)`` added.
        std : ndarray of the same shape, if ``return_std``
        cov : ndarray of shape (n*, n*) or (n*, n*, k), if ``return_cov``
        """
        if return_std and return_cov:
            raise ValueError("at most one of return_std and return_cov can be requested")
        check_is_fitted(self, "alpha_")
        X = validate_data(self, X, reset=False, dtype=np.float64)
        if (return_std or return_cov) and any(f is None for f in self._factors):
            raise ValueError(
                "return_std and return_cov need the Cholesky factor: fit with keep_factor=True"
            )
        prior = self._prior_mean_at_prediction(X)
        Xs = (X - self.x_mean_) / self.x_scale_
        means, spreads = [], []
        for k, (hyp, a, L) in enumerate(
            zip(self.hyperparameters_, self.alpha_, self._factors, strict=True)
        ):
            kern = hyp.kernel()
            Ztr = kern.scale(self._X_train)
            mu = np.empty(Xs.shape[0])
            var = np.empty(Xs.shape[0]) if return_std else None
            # the factor exists whenever a spread is asked for (checked above)
            assert L is not None or not (return_std or return_cov)
            for start in range(0, Xs.shape[0], self.block_size):
                rows = slice(start, start + self.block_size)
                Ks = kern.evaluate_scaled(Ztr, kern.scale(Xs[rows]))  # [n, b]
                mu[rows] = Ks.T @ a
                if var is not None and L is not None:
                    V = solve_lower(L, Ks)
                    var[rows] = np.maximum(kern.signal_var - np.einsum("ij,ij->j", V, V), 0.0)
            shift = 0.0 if prior is None else prior[:, k]
            means.append(self.y_mean_[k] + self.y_scale_[k] * mu + shift)
            if var is not None:
                v = var + hyp.noise_var if include_noise else var
                spreads.append(self.y_scale_[k] * np.sqrt(v))
            elif return_cov and L is not None:
                cov = _gpr.exact_covariance(hyp, L, self._X_train, Xs, include_noise=include_noise)
                spreads.append(self.y_scale_[k] ** 2 * cov)
        if not self._y_2d:
            return (means[0], spreads[0]) if spreads else means[0]
        if return_std:
            return np.column_stack(means), np.column_stack(spreads)
        if return_cov:
            return np.column_stack(means), np.stack(spreads, axis=-1)
        return np.column_stack(means)

    def sample_y(
        self, X: Any, n_samples: int = 1, random_state: Any = 0, *, include_noise: bool = False
    ) -> np.ndarray:
        """Joint draws from the predictive distribution at ``X`` (scikit-learn's ``sample_y``).

        Parameters
        ----------
        X : array-like of shape (n*, d)
        n_samples : int
        random_state : int, RandomState instance or None, default=0
        include_noise : bool
            Draw noisy observations instead of latent function values.

        Returns
        -------
        samples : ndarray of shape (n*, n_samples) or (n*, k, n_samples)
        """
        return _gpr.sample_y(self.predict, X, n_samples, random_state, include_noise)

    def _prior_mean_at_prediction(self, X: np.ndarray) -> np.ndarray | None:
        _gpr.check_prior_mean(self.prior_mean)
        required = bool(getattr(self, "_prior_mean_required", False))
        if required != (self.prior_mean is not None):
            raise ValueError(
                "prior_mean must be the function the model was fitted with"
                + (" (it has none)" if not required else "; it is missing")
            )
        if self.prior_mean is None:
            return None
        return _gpr.evaluate_prior_mean(self.prior_mean, X, len(self.alpha_))

    def log_marginal_likelihood(
        self, theta: Any = None, eval_gradient: bool = False
    ) -> float | np.ndarray | tuple[float | np.ndarray, np.ndarray]:
        """Log marginal likelihood of all n training targets (scikit-learn's meaning).

        Conventions as :meth:`greedygp.SparseGPRegressor.log_marginal_likelihood`:
        ``theta = [log lengthscale, log signal_var, log noise_var]`` in the caller's
        units (:attr:`theta_`), the value includes ``-n log y_scale``, one value per
        output. A ``theta`` costs ``O(n^3)`` time and ``O(n^2)`` memory.

        Parameters
        ----------
        theta : array-like of shape (d + 2,) or (k, d + 2), default=None
            ``None``: :attr:`log_marginal_likelihood_value_`.
        eval_gradient : bool
            Also return the gradient with respect to ``theta``.

        Returns
        -------
        log_likelihood : float or ndarray of shape (k,)
        log_likelihood_gradient : ndarray of shape (d + 2,) or (k, d + 2)
            Only if ``eval_gradient``.
        """
        check_is_fitted(self, "alpha_")
        if theta is None:
            if eval_gradient:
                raise ValueError("the gradient can only be evaluated for a given theta")
            return self.log_marginal_likelihood_value_

        def nll(output: int, hyperparameters: Hyperparameters) -> tuple[float, np.ndarray]:
            y = np.ascontiguousarray(self._Y_train[:, output])
            return exact_nll_and_grad(hyperparameters, self._X_train, y)

        return _gpr.log_marginal_likelihood_at(
            theta,
            eval_gradient,
            x_scale=self.x_scale_,
            y_scales=[float(v) for v in self.y_scale_],
            n_samples=self._X_train.shape[0],
            y_2d=self._y_2d,
            negative_log_likelihood=nll,
        )

    @property
    def log_marginal_likelihood_value_(self) -> float | np.ndarray:
        """Log marginal likelihood at the fitted hyperparameters, caller's units."""
        check_is_fitted(self, "alpha_")
        n = self._X_train.shape[0]
        values = np.array(
            [-nll - n * np.log(s) for nll, s in zip(self._nll, self.y_scale_, strict=True)]
        )
        return values if self._y_2d else float(values[0])

    @property
    def theta_(self) -> np.ndarray:
        """Fitted ``[log lengthscale, log signal_var, log noise_var]``, caller's units.

        Shape (d + 2,), or (k, d + 2) for 2-D targets.
        """
        check_is_fitted(self, "alpha_")
        rows = np.array(
            [
                _gpr.theta_from_standardised(hyp, self.x_scale_, float(s))
                for hyp, s in zip(self.hyperparameters_, self.y_scale_, strict=True)
            ]
        )
        return rows if self._y_2d else rows[0]

    def save(self, path: Any) -> None:
        """Not supported: see the module docstring."""
        raise NotImplementedError(
            "ExactGPRegressor is not written to the sparse model-file format (its factors "
            "are n×n over all training rows); save a SparseGPRegressor or FITCRegressor, "
            "or pickle/joblib this estimator"
        )
