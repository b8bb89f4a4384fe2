"""Full GP regression baseline (DESIGN §5): hyperparameters from a subset, exact prediction.

As in the paper's comparison (Sec. IV-A, after Nguyen-Tuong et al.), the SE-ARD
hyperparameters are fitted on the exact marginal likelihood of a random subset of
``optimize_max_samples`` training rows, and prediction then conditions on *all* n rows:

    K = K(X, X) + sn2 I = L L^T,     a = K^-1 y = L^-T L^-1 y,
    mean(x*) = k(x*, X) a,           latent var(x*) = sf2 - ||L^-1 k(X, x*)||^2.

Memory: ``K`` is built in row blocks straight into one n×n array and factorised
(n = 15k: 1.8 GB for ``K`` plus the factor); test points are processed in blocks
of ``chunk_size`` rows, so nothing larger than n×n and n×chunk is ever held. The
factors are kept only with ``keep_factor=True`` (needed for ``return_std``).

Prediction is the one path of every greedygp model (:mod:`greedygp.predictor`):
the exact GP is held as an :class:`~greedygp.predictor.OutputPredictor` whose
active inputs are all n training rows, with ``a`` above, ``L = L_0 / sqrt(2)`` for
``L_0 = chol(K + sn2 I)`` and ``L_M = sqrt(2 sn2) I``, for which the shared
formula's latent variance is exactly ``sf2 - ||L_0^-1 k_*||^2``. The second n×n
factor doubles the memory of ``keep_factor=True`` and the cost of ``return_std``.

Subset likelihood and gradient (dense, ``s = n_subset``):

    NLL = ½ y^T a + Σ log L_ii + s/2 log 2π,
    dNLL/dθ = ½ tr((K^-1 - a a^T) dK/dθ),

contracted with :meth:`SquaredExponentialARD.contract_hyper_gradient`; the noise
term is ``½ sn2 tr(K^-1 - a a^T)``. ``K^-1`` is a weight matrix of the gradient, so it
is formed by two triangular solves against the identity.

Model files: :meth:`save` writes the same predictor (n active inputs; with the
factors the file holds two packed n×n triangles, ``include_variance=False`` only
``O(n d)``), which :func:`greedygp.load` and the C library read like any other.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from numbers import Integral
from typing import Any

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin, _fit_context
from sklearn.utils._param_validation import Interval, StrOptions

from . import _gpr
from ._linalg import jittered_cholesky, solve_lower, solve_upper_from_lower
from ._optimize import LOG_2PI, hyperparameter_bounds, minimize_lbfgsb
from .base import (
    COMMON_PARAMETER_CONSTRAINTS,
    DEPRECATED,
    DEPRECATED_CONSTRAINT,
    GPPredictorMixin,
    random_generator,
    register,
)
from .em import Progress
from .kernels import Hyperparameters
from .predictor import OutputPredictor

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
    K_f, K_prime = kern.evaluate_with_derivative(X, X)  # K' is K_f itself for SE
    # L = chol(K_f + sn2 I);  a = L^-T L^-1 y
    L, _ = jittered_cholesky(K_f + hyp.noise_var * np.eye(s))
    a = solve_upper_from_lower(L, solve_lower(L, y))
    nll = 0.5 * float(y @ a) + float(np.sum(np.log(np.diag(L)))) + 0.5 * s * LOG_2PI
    # W = K^-1 - a a^T, with K^-1 from solves against I
    K_inv = solve_upper_from_lower(L, solve_lower(L, np.eye(s)))
    W = K_inv - np.outer(a, a)
    E, E_prime = kern.weighted(W, K_f, K_prime)
    g_kern = 0.5 * kern.contract_hyper_gradient(E, X, X, E_prime)
    g_noise = 0.5 * hyp.noise_var * float(np.trace(W))
    return nll, np.concatenate([g_kern, [g_noise]])


@register
class ExactGPRegressor(GPPredictorMixin, RegressorMixin, BaseEstimator):
    """Exact GP regression on all n points, hyperparameters from a random subset.

    Parameters
    ----------
    optimize_max_samples : int or None, default=2000
        Rows of the random subset whose exact marginal likelihood the
        hyperparameters are fitted on (capped at n; ``None``: all rows, ``O(n^3)``
        per evaluation).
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
    kernel : {"se", "matern52", "matern32"}, default="se"
        The stationary ARD covariance function (:mod:`greedygp.kernels`), as for
        ``SparseGPRegressor``.
    standardize : bool, default=True
        Standardize inputs and targets internally (False: the model works in the
        caller's units, which is how it is compared with scikit-learn).
    keep_factor : bool, default=True
        Keep the factors per output (two n×n arrays, module docstring), needed by
        ``return_std`` and ``return_cov``; False keeps O(n d) per output when only
        the mean is wanted.
    chunk_size : int, default=2048
        Rows per block when building ``K`` and test rows per block when predicting.
    random_state : int, RandomState instance, Generator or None, default=None
        Seeds the subset.
    callback : callable or None, default=None
        Called with a :class:`greedygp.em.Progress` (``stage="optimize"``) after
        every L-BFGS-B iteration and once per output when it is done.
    prior_mean : callable or None, default=None
        A function ``X (n, d) -> y (n,) or (n, k)`` in the caller's units; the GP
        models the residual ``y - prior_mean(X)`` and prediction adds it back (as
        for :class:`SparseGPRegressor`).
    verbose : bool, default=False
        Show a tqdm progress bar per output (L-BFGS-B iterations on the subset)
        during ``fit``.
    n_subset : int, default="deprecated"
        Old name of ``optimize_max_samples``; setting it warns (``FutureWarning``).
    block_size : int, default="deprecated"
        Old name of ``chunk_size``; setting it warns (``FutureWarning``).

    Attributes
    ----------
    predictors_ : list of OutputPredictor
        What prediction uses (standardized units): every training row as an
        active input, ``alpha = K^-1 y`` and the factors of the module docstring.
    hyperparameters_ : list of dict
        Per output: ``lengthscale`` (input units), ``signal_var``, ``noise_var``
        (squared target units).
    alpha_ : list of ndarray of shape (n,)
        ``K^-1 y`` per output (standardized units).
    subset_ : ndarray of int
        Rows of the hyperparameter subset.
    fit_time_ : list of float
        Seconds per output (subset optimization plus the exact factorisation).
    n_active_ : ndarray of int, shape (k,)
        Per output, the rows the model conditions on (``n``).
    n_iter_ : ndarray of int, shape (k,)
        L-BFGS-B iterations per output (0 with ``optimizer=None``).
    log_marginal_likelihood_value_ : float or ndarray of shape (k,)
        Log marginal likelihood of all n training targets at the fitted
        hyperparameters, in the caller's target units (see
        :meth:`log_marginal_likelihood`).
    n_features_in_ : int

    Notes
    -----
    The three estimators share one vocabulary. ``optimize_max_samples`` is, in
    each, the number of rows the hyperparameter optimiser sees (DTC: each
    M-step; FITC: the pseudo-input and hyperparameter optimisation; here: the
    subset likelihood); ``chunk_size`` is rows per block of a computation whose
    result does not depend on it (memory only); ``n_active`` is the number of
    inputs a sparse model is built on (active points or pseudo-inputs), and the
    fitted ``n_active_`` of every model, here ``n``.

    Examples
    --------
    >>> import numpy as np
    >>> from greedygp import ExactGPRegressor
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-3, 3, size=(300, 2))
    >>> y = np.sin(X[:, 0]) * np.cos(X[:, 1]) + 0.05 * rng.standard_normal(300)
    >>> model = ExactGPRegressor(optimize_max_samples=100, max_iter=50, random_state=0)
    >>> bool(model.fit(X, y).score(X, y) > 0.95)
    True
    >>> mean, std = model.predict(X[:3], return_std=True, include_noise=True)
    >>> std.shape
    (3,)
    """

    _parameter_constraints: dict = {
        **COMMON_PARAMETER_CONSTRAINTS,
        "optimize_max_samples": [Interval(Integral, 1, None, closed="left"), None],
        "optimizer": [StrOptions({"lbfgs"}), None],
        "max_iter": [Interval(Integral, 0, None, closed="left")],
        "standardize": ["boolean"],
        "keep_factor": ["boolean"],
        "chunk_size": [Interval(Integral, 1, None, closed="left")],
        "n_subset": [Interval(Integral, 1, None, closed="left"), DEPRECATED_CONSTRAINT],
        "block_size": [Interval(Integral, 1, None, closed="left"), DEPRECATED_CONSTRAINT],
    }
    _renamed_params = {"n_subset": "optimize_max_samples", "block_size": "chunk_size"}

    def __init__(
        self,
        optimize_max_samples: int | None = 2000,
        optimizer: str | None = "lbfgs",
        max_iter: int = 200,
        lengthscale: float | np.ndarray | None = None,
        signal_var: float | None = None,
        noise_var: float | None = None,
        kernel: str = "se",
        standardize: bool = True,
        keep_factor: bool = True,
        chunk_size: int = 2048,
        random_state: Any = None,
        callback: Callable[[Progress], None] | None = None,
        prior_mean: Callable[[np.ndarray], Any] | None = None,
        verbose: bool = False,
        n_subset: Any = DEPRECATED,
        block_size: Any = DEPRECATED,
    ):
        self.optimize_max_samples = optimize_max_samples
        self.optimizer = optimizer
        self.max_iter = max_iter
        self.lengthscale = lengthscale
        self.signal_var = signal_var
        self.noise_var = noise_var
        self.kernel = kernel
        self.standardize = standardize
        self.keep_factor = keep_factor
        self.chunk_size = chunk_size
        self.random_state = random_state
        self.callback = callback
        self.prior_mean = prior_mean
        self.verbose = verbose
        self.n_subset = n_subset
        self.block_size = block_size

    def _predict_chunk_size_in_use(self) -> int:
        return int(self._param("chunk_size"))

    def _factorise(self, hyp: Hyperparameters, X: np.ndarray) -> np.ndarray:
        """``L = chol(K(X, X) + sn2 I)``, ``K`` built block by block in one n×n array."""
        kern = hyp.kernel()
        n = X.shape[0]
        block = int(self._param("chunk_size"))
        K = np.empty((n, n))
        Zs = kern.scale(X)
        for start in range(0, n, block):
            rows = slice(start, min(start + block, n))
            K[rows] = kern.evaluate_scaled(Zs[rows], Zs)
        K[np.diag_indices(n)] += hyp.noise_var
        L, _ = jittered_cholesky(K)
        return L

    @_fit_context(prefer_skip_nested_validation=True)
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
        self._resolve_renamed_params()
        Xs, Ys = self._validate_fit_data(X, y, standardize=bool(self.standardize))
        n = Xs.shape[0]
        self.n_samples_ = n
        rng = random_generator(self.random_state)
        cap = self._param("optimize_max_samples")
        s = n if cap is None else min(int(cap), n)
        self.subset_ = np.sort(rng.choice(n, size=s, replace=False))
        self.predictors_: list[OutputPredictor] = []
        self.fit_time_: list[float] = []
        self.n_iter_ = np.zeros(Ys.shape[1], dtype=int)
        self._raw_nll: list[float] = []
        self._train_data = (Xs, Ys)  # for log_marginal_likelihood(theta)
        bar = _gpr.FitProgressBar("it") if self.verbose else None
        try:
            self._fit_outputs(Xs, Ys, bar)
        finally:
            if bar is not None:
                bar.close()
        self.n_active_ = np.full(Ys.shape[1], n, dtype=int)
        return self

    def _report(self, progress: Progress, bar: _gpr.FitProgressBar | None) -> None:
        if bar is not None:
            bar.show_progress(progress)
        if self.callback is not None:
            self.callback(progress)

    def _fit_outputs(
        self, Xs: np.ndarray, Ys: np.ndarray, bar: _gpr.FitProgressBar | None
    ) -> None:
        n, d = Xs.shape
        n_outputs = Ys.shape[1]
        bounds = hyperparameter_bounds(d)
        max_iter = int(self.max_iter)
        for k in range(n_outputs):
            t0 = time.perf_counter()
            hyp = self._initial_hyperparameters(k, n_outputs, default_noise=0.01)
            if self.optimizer == "lbfgs" and max_iter > 0:
                hyp = self._optimise(hyp, Xs[self.subset_], Ys[self.subset_, k], k, bar, bounds)
            # exact conditioning on all n rows: a = L^-T L^-1 y
            L = self._factorise(hyp, Xs)
            a = solve_upper_from_lower(L, solve_lower(L, Ys[:, k]))
            # NLL of all n rows: ½ y^T a + Σ log L_ii + n/2 log 2π
            self._raw_nll.append(
                0.5 * float(Ys[:, k] @ a) + float(np.sum(np.log(np.diag(L)))) + 0.5 * n * LOG_2PI
            )
            chol_active = chol_m = None
            if self.keep_factor:
                # L = L_0 / sqrt(2), L_M = sqrt(2 sn2) I: the shared formula's
                # 2q - q is the exact latent variance's q (greedygp.predictor)
                L *= math.sqrt(0.5)
                chol_active = L
                chol_m = np.eye(n) * math.sqrt(2.0 * hyp.noise_var)
            del L
            self.predictors_.append(
                OutputPredictor(
                    hyp, Xs, a, chol_active, chol_m, float(self._y_mean[k]),
                    float(self._y_scale[k]),
                )
            )
            self.fit_time_.append(time.perf_counter() - t0)
            self._report(
                Progress("done", n, n, int(self.n_iter_[k]), max_iter, self._raw_nll[-1], k,
                         n_outputs),
                bar,
            )

    def _optimise(
        self,
        hyp0: Hyperparameters,
        X_subset: np.ndarray,
        y_subset: np.ndarray,
        output: int,
        bar: _gpr.FitProgressBar | None,
        bounds: list[tuple[float, float]],
    ) -> Hyperparameters:
        """L-BFGS-B on the subset's exact NLL; the start is kept unless it improves."""
        n_outputs = len(self._y_scale)
        max_iter = int(self.max_iter)
        last = [math.nan]
        iterations = [0]

        def fun(theta: np.ndarray) -> tuple[float, np.ndarray]:
            nll, grad = exact_nll_and_grad(hyp0.with_vector(theta), X_subset, y_subset)
            last[0] = nll
            return nll, grad

        def show(_: np.ndarray) -> None:
            iterations[0] += 1
            m = X_subset.shape[0]
            self._report(
                Progress("optimize", m, m, iterations[0], max_iter, last[0], output, n_outputs),
                bar,
            )

        res, accepted = minimize_lbfgsb(
            fun, hyp0.to_vector(), max_iter=max_iter, bounds=bounds, callback=show
        )
        self.n_iter_[output] = int(res.nit)
        return hyp0.with_vector(res.x) if accepted else hyp0

    def predict(
        self,
        X: Any,
        return_std: bool = False,
        return_cov: bool = False,
        include_noise: bool = False,
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Exact predictive mean (and standard deviation or covariance).

        :meth:`greedygp.SparseGPRegressor.predict` on this model's predictors;
        the spreads need ``keep_factor=True``.

        Parameters
        ----------
        X : array-like of shape (n_test, d)
        return_std : bool
        return_cov : bool
            At most one of ``return_std`` and ``return_cov``.
        include_noise : bool
            With ``return_std``: ``sqrt(latent + sn2)`` instead of the latent std;
            with ``return_cov``: ``sn2`` added to the diagonal.

        Returns
        -------
        mean : ndarray of shape (n_test,) or (n_test, k)
            With ``prior_mean(X)`` added.
        std : ndarray of the same shape, if ``return_std``
        cov : ndarray of shape (n_test, n_test) or (n_test, n_test, k), if ``return_cov``
        """
        if (return_std or return_cov) and not all(
            out.has_variance for out in getattr(self, "predictors_", [])
        ):
            raise ValueError(
                "return_std and return_cov need the Cholesky factors: fit with "
                "keep_factor=True (and save with include_variance=True)"
            )
        return super().predict(
            X, return_std=return_std, return_cov=return_cov, include_noise=include_noise
        )

    @property
    def alpha_(self) -> list[np.ndarray]:
        """``K^-1 y`` per output, shape (n,) each (standardized units)."""
        return [out.alpha for out in self.predictors_]

    def _negative_log_likelihood(
        self, output: int, hyperparameters: Hyperparameters, X: np.ndarray, y: np.ndarray
    ) -> tuple[float, np.ndarray]:
        # the exact NLL of all n training rows, O(n^3)
        return exact_nll_and_grad(hyperparameters, X, y)
