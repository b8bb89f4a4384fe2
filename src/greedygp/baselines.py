"""The comparison methods of the paper's Fig. 3 that are not GP approximations of the DTC family.

The paper takes these numbers from Nguyen-Tuong et al. [5] and Gijsberts & Metta [12];
here they are computed, on the same data and with one parameter rule for every data set:

* :class:`NuSVRRegressor` — nu-SVR with an RBF kernel (scikit-learn's ``NuSVR``);
  ``C``, ``nu`` and ``gamma`` chosen by K-fold cross-validation on a random subset.
* :class:`RandomFourierRLS` — RFRLS (Gijsberts & Metta 2011): random Fourier features
  ``z(x) = sqrt(sf2 / (D/2)) [cos(W x), sin(W x)]`` of the SE-ARD kernel (eq. 14;
  Rahimi & Recht 2008) with regularised least squares ``w = (Z^T Z + sn2 I)^-1 Z^T y``
  (solved in the dual form when ``D > n``),
  which is the GP posterior mean under the kernel ``z(x)^T z(x')``.
* :class:`LocalGPRegressor` — local GP regression (LGP; Nguyen-Tuong, Seeger & Peters
  2009): the rows, in the order given, are partitioned by their kernel similarity to
  the centres of local models; a row starts a new local model when its similarity to
  every model with room is below ``generation_threshold``, and each model holds at most
  ``max_local_size`` rows. A prediction is the similarity-weighted average of the
  ``n_predict_models`` nearest local GPs.

RFRLS and LGP share the SE-ARD hyperparameters of the full GPR: given in the caller's
units, or learned by maximum marginal likelihood (:class:`~greedygp.ExactGPRegressor`)
on a random subset of ``n_subset`` rows; :func:`subset_hyperparameters` does the latter
for a subset the caller chooses (the Barrett data ship one, ``X_hyper``).

They live in the package, not only in the benchmarks, because they are the regressors a
user of robot inverse-dynamics data compares greedygp against; each is a scikit-learn
estimator for one output column (``y`` of shape (n,); a column vector (n, 1) is
accepted with scikit-learn's ``DataConversionWarning``).
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable, Iterator
from numbers import Integral, Real
from typing import Any

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.exceptions import DataConversionWarning
from sklearn.utils._param_validation import Interval, validate_parameter_constraints
from sklearn.utils.validation import check_is_fitted, validate_data

from greedygp._linalg import jittered_cholesky, solve_lower, solve_upper_from_lower
from greedygp.base import real_targets, standardize_columns
from greedygp.kernels import Hyperparameters

__all__ = [
    "LocalGPRegressor",
    "NuSVRRegressor",
    "RandomFourierRLS",
    "subset_hyperparameters",
]


def subset_hyperparameters(
    X: Any, y: Any, *, max_iter: int = 200, random_state: Any = None
) -> dict[str, Any]:
    """SE-ARD hyperparameters by maximum marginal likelihood on all rows of ``X``, ``y``.

    The rows are the subset (the caller chooses it: ``X_hyper`` of the Barrett data, or
    a random subset); L-BFGS-B as in :class:`~greedygp.ExactGPRegressor`.

    Parameters
    ----------
    X : array-like of shape (s, d)
    y : array-like of shape (s,)
    max_iter : int
    random_state : int, Generator or None

    Returns
    -------
    dict
        ``lengthscale`` ndarray of shape (d,), ``signal_var`` and ``noise_var`` floats,
        in the units of ``X`` and ``y``.
    """
    from greedygp.estimator import ExactGPRegressor

    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if y.ndim != 1:
        raise ValueError(f"y must be one output column of shape (s,), got shape {y.shape}")
    gp = ExactGPRegressor(
        optimize_max_samples=X.shape[0], max_iter=max_iter, keep_factor=False,
        random_state=random_state,
    ).fit(X, y)
    hyp = gp.hyperparameters_[0]  # already in the units of X and y
    return {
        "lengthscale": hyp["lengthscale"],
        "signal_var": float(hyp["signal_var"]),
        "noise_var": float(hyp["noise_var"]),
    }


def _natural_hyperparameters(est: Any, X: np.ndarray, y: np.ndarray) -> dict[str, Any]:
    """The estimator's hyperparameters in data units: given, or from a random subset."""
    given = (est.lengthscale, est.signal_var, est.noise_var)
    if all(v is not None for v in given):
        ell = np.asarray(est.lengthscale, dtype=np.float64)
        if ell.size not in (1, X.shape[1]) or ell.ndim > 1:
            raise ValueError(
                f"lengthscale must be a scalar or have {X.shape[1]} entries (one per input "
                f"column), got shape {ell.shape}"
            )
        ell = np.broadcast_to(ell.reshape(-1), (X.shape[1],))
        hyp = {"lengthscale": ell.copy(), "signal_var": float(est.signal_var),
               "noise_var": float(est.noise_var)}
    elif any(v is not None for v in given):
        raise ValueError(
            "give all of lengthscale, signal_var and noise_var, or none of them (then they "
            "are learned on a random subset of n_subset rows)"
        )
    else:
        rng = np.random.default_rng(est.random_state)
        rows = np.sort(rng.choice(X.shape[0], size=min(int(est.n_subset), X.shape[0]),
                                  replace=False))
        hyp = subset_hyperparameters(X[rows], y[rows], random_state=est.random_state)
    Hyperparameters.from_values(hyp["lengthscale"], hyp["signal_var"], hyp["noise_var"],
                                X.shape[1])  # validates positivity
    return hyp


def _fit_data(
    est: Any,
    X: Any,
    y: Any,
    minimum: dict[str, int],
    optional: tuple[str, ...] = (),
    check: Callable[[], None] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """A baseline's ``fit`` preamble: its parameters checked, then ``X``, ``y`` validated.

    Parameters
    ----------
    est : estimator
    X : array-like of shape (n, d)
    y : array-like of shape (n,)
    minimum, optional
        Integer parameters and their smallest values (``optional``: may be ``None``),
        checked by scikit-learn's parameter validation, as the GP estimators' are.
    check : callable, optional
        The estimator's own parameter checks, run after the integer ones.

    Returns
    -------
    X : ndarray of shape (n, d), float64
    y : ndarray of shape (n,), float64
        One output column: ``(n, 1)`` is raveled with a ``DataConversionWarning``, as
        scikit-learn's single-output regressors do; more columns are a ``ValueError``
        (fit one model per column).
    """
    constraints = {
        name: [Interval(Integral, low, None, closed="left")] + ([None] if name in optional else [])
        for name, low in minimum.items()
    }
    validate_parameter_constraints(
        constraints, {name: getattr(est, name) for name in minimum}, type(est).__name__
    )
    if check is not None:
        check()
    X, y = validate_data(est, X, y, y_numeric=True, multi_output=True, dtype=np.float64)
    y = real_targets(y)
    if y.ndim == 2 and y.shape[1] == 1:
        warnings.warn(
            "A column-vector y was passed when a 1d array was expected. Please change the "
            "shape of y to (n_samples,), for example using ravel().",
            DataConversionWarning,
            stacklevel=3,
        )
        y = y[:, 0]
    if y.ndim != 1:
        raise ValueError(
            f"y must be one output column of shape (n,), got shape {y.shape}; fit one "
            "model per column"
        )
    return X, y


@contextlib.contextmanager
def _unfitted_on_error(est: Any) -> Iterator[None]:
    """Around a baseline's ``fit``: if it raises (an interrupt included), the estimator
    is left unfitted (its fitted attributes, the names ending in ``_``, removed) before
    the exception goes on.

    ``fit`` replaces the fitted attributes one after another: a refit that failed
    half-way left the old model with new hyperparameters, a new kernel or a new
    ``n_features_in_``, which predicted wrong numbers or failed with a numpy error.
    (A context manager, not a wrapper call, so warnings still point at the caller.)
    """
    try:
        yield
    except BaseException:
        for name in [n for n in vars(est) if n.endswith("_") and not n.startswith("__")]:
            delattr(est, name)
        raise


def _predict_data(est: Any, X: Any, fitted_attribute: str) -> np.ndarray:
    """A baseline's ``predict`` preamble: fitted, and ``X`` (n*, d) validated as float64."""
    check_is_fitted(est, fitted_attribute)
    return validate_data(est, X, reset=False, dtype=np.float64)


class NuSVRRegressor(RegressorMixin, BaseEstimator):
    """nu-SVR with an RBF kernel, parameters by cross-validation on a subset.

    Inputs are standardised (zero mean, unit variance per column) and the target is
    standardised, so one grid fits every data set: ``gamma = gamma_factor / d`` (the
    factor 1 is scikit-learn's ``gamma="scale"`` for unit-variance inputs), ``C`` in
    units of the target's standard deviation. The final model is a
    ``sklearn.svm.NuSVR`` on all rows (or ``max_train_samples`` random rows).

    Parameters
    ----------
    C, nu, gamma : float or None
        Fixed values (``gamma`` for the standardised inputs); ``None``: chosen by
        cross-validation from ``C_grid``, ``nu_grid`` and ``gamma_factor_grid / d``.
    C_grid : sequence of float
    nu_grid : sequence of float
    gamma_factor_grid : sequence of float
    n_cv_samples : int
        Random rows the grid search runs on.
    cv : int
        Folds.
    max_train_samples : int or None
        Cap on the rows of the final fit (``None``: all).
    cache_size : float
        libsvm kernel cache in MB.
    random_state : int, Generator or None

    Attributes
    ----------
    params_ : dict
        The ``C``, ``nu``, ``gamma`` used by the final model.
    cv_results_ : dict or None
        ``GridSearchCV.cv_results_`` when a search ran.
    svr_ : sklearn.svm.NuSVR
    """

    def __init__(
        self,
        C: float | None = None,
        nu: float | None = None,
        gamma: float | None = None,
        C_grid: tuple[float, ...] = (1.0, 10.0, 100.0),
        nu_grid: tuple[float, ...] = (0.25, 0.5),
        gamma_factor_grid: tuple[float, ...] = (0.3, 1.0, 3.0),
        n_cv_samples: int = 2000,
        cv: int = 3,
        max_train_samples: int | None = None,
        cache_size: float = 500.0,
        random_state: Any = None,
    ):
        self.C = C
        self.nu = nu
        self.gamma = gamma
        self.C_grid = C_grid
        self.nu_grid = nu_grid
        self.gamma_factor_grid = gamma_factor_grid
        self.n_cv_samples = n_cv_samples
        self.cv = cv
        self.max_train_samples = max_train_samples
        self.cache_size = cache_size
        self.random_state = random_state

    def _check_svr_parameters(self) -> None:
        """``C > 0``, ``nu`` in (0, 1], ``gamma > 0`` (given or in the grids), before any fit.

        A bad value would otherwise fail inside every cross-validation fit, and the
        grid search report only that all of them failed.
        """
        rules = {
            "C": (lambda v: v > 0, "> 0"),
            "nu": (lambda v: 0 < v <= 1, "in (0, 1]"),
            "gamma": (lambda v: v > 0, "> 0"),
        }
        grids = {"C": "C_grid", "nu": "nu_grid", "gamma": "gamma_factor_grid"}
        for name, (valid, rule) in rules.items():
            value = getattr(self, name)
            label = name if value is not None else grids[name]
            grid = getattr(self, grids[name])
            if value is None and not np.iterable(grid):
                raise ValueError(f"{label} must be a sequence of numbers, got {grid!r}")
            values = [value] if value is not None else list(grid)
            for v in values:
                if isinstance(v, bool) or not isinstance(v, Real) or not valid(float(v)):
                    raise ValueError(f"{label} must hold numbers {rule}, got {v!r}")

    def fit(self, X: Any, y: Any) -> NuSVRRegressor:
        """Choose the parameters left ``None`` by CV on a subset, then fit on all rows.

        Parameters
        ----------
        X : array-like of shape (n, d)
        y : array-like of shape (n,)

        Returns
        -------
        self
        """
        with _unfitted_on_error(self):
            from sklearn.model_selection import GridSearchCV, KFold
            from sklearn.svm import NuSVR

            X, y = _fit_data(self, X, y, {"n_cv_samples": 2, "cv": 2, "max_train_samples": 1},
                             optional=("max_train_samples",), check=self._check_svr_parameters)
            n, d = X.shape
            self.x_mean_, self.x_scale_ = standardize_columns(X)
            y_mean, y_scale = standardize_columns(y[:, None])
            self.y_mean_, self.y_scale_ = float(y_mean[0]), float(y_scale[0])
            Xs = (X - self.x_mean_) / self.x_scale_
            ys = (y - self.y_mean_) / self.y_scale_
            rng = np.random.default_rng(self.random_state)
            grid = {
                "C": [self.C] if self.C is not None else list(self.C_grid),
                "nu": [self.nu] if self.nu is not None else list(self.nu_grid),
                "gamma": [self.gamma] if self.gamma is not None
                else [g / d for g in self.gamma_factor_grid],
            }
            if any(len(v) == 0 for v in grid.values()):
                raise ValueError(f"empty parameter grid: {grid}")
            self.cv_results_ = None
            if max(len(v) for v in grid.values()) > 1:
                if min(int(self.n_cv_samples), n) < int(self.cv):
                    # scikit-learn: "Cannot have number of splits n_splits=3 greater than
                    # the number of samples: n_samples=2", with no word of the way out
                    raise ValueError(
                        f"cross-validation in {self.cv} folds needs at least {self.cv} rows, "
                        f"got {min(int(self.n_cv_samples), n)} (min(n_cv_samples, n)); give C, "
                        "nu and gamma (or one-value grids) to fit without it"
                    )
                rows = rng.choice(n, size=min(int(self.n_cv_samples), n), replace=False)
                search = GridSearchCV(
                    NuSVR(kernel="rbf", cache_size=self.cache_size), grid,
                    scoring="neg_mean_squared_error",
                    cv=KFold(int(self.cv), shuffle=True, random_state=int(rng.integers(2**31))),
                ).fit(Xs[rows], ys[rows])
                self.params_ = dict(search.best_params_)
                self.cv_results_ = search.cv_results_
            else:
                self.params_ = {k: v[0] for k, v in grid.items()}
            rows = np.arange(n)
            if self.max_train_samples is not None and self.max_train_samples < n:
                rows = np.sort(rng.choice(n, size=int(self.max_train_samples), replace=False))
            self.svr_ = NuSVR(kernel="rbf", cache_size=self.cache_size, **self.params_)
            self.svr_.fit(Xs[rows], ys[rows])
            return self

    def predict(self, X: Any) -> np.ndarray:
        """Predictions in target units, shape (n*,), for ``X`` of shape (n*, d)."""
        X = _predict_data(self, X, "svr_")
        return self.y_mean_ + self.y_scale_ * self.svr_.predict((X - self.x_mean_) / self.x_scale_)


class RandomFourierRLS(RegressorMixin, BaseEstimator):
    """Random Fourier features of the SE-ARD kernel with regularised least squares (RFRLS).

    ``W`` [D/2, d] has rows ``omega ~ N(0, diag(ell)^-2)``; the features
    ``z(x) = sqrt(2 sf2 / D) [cos(W x), sin(W x)]`` [D] satisfy
    ``E[z(x)^T z(x')] = k(x, x')`` (eq. 14). The weights solve
    ``(Z^T Z + sn2 I) w = Z^T (y - mean(y))`` by a Cholesky factor; the prediction
    ``mean(y) + z(x*)^T w`` is the GP posterior mean under the kernel ``z^T z`` and
    tends to the exact GP's as ``D`` grows.

    Parameters
    ----------
    n_features : int, default=2000
        ``D``, even (``D/2`` frequencies, each giving a cosine and a sine).
    lengthscale : float or array-like of shape (d,) or None
    signal_var, noise_var : float or None
        SE-ARD hyperparameters in data units; all ``None``: learned on ``n_subset``
        random rows by :func:`subset_hyperparameters`.
    n_subset : int, default=1000
    block_size : int, default=4096
        Rows per block when forming ``Z^T Z``.
    random_state : int, Generator or None
        Seeds the subset and the frequencies.

    Attributes
    ----------
    hyperparameters_ : dict
    frequencies_ : ndarray of shape (D/2, d)
        ``W``, applied to the raw inputs.
    coef_ : ndarray of shape (D,)
    """

    def __init__(
        self,
        n_features: int = 2000,
        lengthscale: Any = None,
        signal_var: float | None = None,
        noise_var: float | None = None,
        n_subset: int = 1000,
        block_size: int = 4096,
        random_state: Any = None,
    ):
        self.n_features = n_features
        self.lengthscale = lengthscale
        self.signal_var = signal_var
        self.noise_var = noise_var
        self.n_subset = n_subset
        self.block_size = block_size
        self.random_state = random_state

    def _features(self, X: np.ndarray) -> np.ndarray:
        """``z(X)`` [n, D]."""
        proj = X @ self.frequencies_.T
        scale = np.sqrt(self.hyperparameters_["signal_var"] / self.frequencies_.shape[0])
        return scale * np.hstack([np.cos(proj), np.sin(proj)])

    def _check_even_features(self) -> None:
        if self.n_features % 2:
            raise ValueError(f"n_features must be even (cos and sin pairs), got "
                             f"{self.n_features}")

    def fit(self, X: Any, y: Any) -> RandomFourierRLS:
        """Draw the features and solve the regularised least squares.

        Parameters
        ----------
        X : array-like of shape (n, d)
        y : array-like of shape (n,)

        Returns
        -------
        self
        """
        with _unfitted_on_error(self):
            X, y = _fit_data(self, X, y, {"n_features": 2, "n_subset": 1, "block_size": 1},
                             check=self._check_even_features)
            self.hyperparameters_ = _natural_hyperparameters(self, X, y)
            rng = np.random.default_rng(self.random_state)
            if isinstance(self.random_state, (int, np.integer)):
                rng = np.random.default_rng([int(self.random_state), 1])  # apart from the subset
            ell = self.hyperparameters_["lengthscale"]
            self.frequencies_ = rng.standard_normal((self.n_features // 2, X.shape[1])) / ell
            self.y_mean_ = float(y.mean())
            D, n = self.n_features, X.shape[0]
            sn2 = self.hyperparameters_["noise_var"]
            if D > n:
                # fewer rows than features: the same w by the dual (n x n) system,
                # w = Z^T (Z Z^T + sn2 I)^-1 (y - mean)
                Z = self._features(X)
                gram = Z @ Z.T
                gram[np.diag_indices(n)] += sn2
                L, _ = jittered_cholesky(gram)
                self.coef_ = Z.T @ solve_upper_from_lower(L, solve_lower(L, y - self.y_mean_))
                return self
            gram = np.zeros((D, D))
            rhs = np.zeros(D)
            for start in range(0, n, self.block_size):
                rows = slice(start, start + self.block_size)
                Z = self._features(X[rows])
                gram += Z.T @ Z
                rhs += Z.T @ (y[rows] - self.y_mean_)
            gram[np.diag_indices(D)] += sn2
            L, _ = jittered_cholesky(gram)
            self.coef_ = solve_upper_from_lower(L, solve_lower(L, rhs))
            return self

    def predict(self, X: Any) -> np.ndarray:
        """``mean(y) + z(X) w``, shape (n*,), for ``X`` of shape (n*, d)."""
        X = _predict_data(self, X, "coef_")
        out = np.empty(X.shape[0])
        for start in range(0, X.shape[0], self.block_size):
            rows = slice(start, start + self.block_size)
            out[rows] = self.y_mean_ + self._features(X[rows]) @ self.coef_
        return out


#: |z|^2 + |c|^2 above which the expansion of ||z - c||^2 can be off by 1e-8 or more
_FAR_SQUARED_NORM = 1e-8 / (4.0 * float(np.finfo(np.float64).eps))
#: entries of the (rows, K, d) differences formed at a time for such rows
_DIFFERENCE_BLOCK_ENTRIES = 1 << 18


class LocalGPRegressor(RegressorMixin, BaseEstimator):
    """Local GP regression (LGP) after Nguyen-Tuong, Seeger & Peters (2009).

    All local models share one set of SE-ARD hyperparameters. The similarity of a row
    ``x`` to local model ``k`` is ``w_k(x) = exp(-0.5 ||(x - c_k) / ell||^2)`` (the
    normalised kernel, eq. 14), with ``c_k`` the mean of the model's rows. Rows are
    inserted in the order given (the order of the robot's trajectory): a row joins the
    most similar model that holds fewer than ``max_local_size`` rows if that similarity
    is at least ``generation_threshold``, otherwise it becomes the first row of a new
    model (so no row is discarded and no model exceeds the size limit). Each local model
    is then an exact GP on its rows (``y`` centred by the global mean). A prediction is
    ``sum_k w_k(x) mu_k(x) / sum_k w_k(x)`` over the ``n_predict_models`` models with
    the largest ``w_k(x)``.

    Parameters
    ----------
    generation_threshold : float, default=0.5
        ``w_gen`` in (0, 1]; 0 never creates a second model unless the first is full.
    max_local_size : int, default=1000
    n_predict_models : int, default=4
    lengthscale, signal_var, noise_var : as for :class:`RandomFourierRLS`
    n_subset : int, default=1000
    random_state : int, Generator or None

    Attributes
    ----------
    hyperparameters_ : dict
    centers_ : ndarray of shape (K, d)
    local_sizes_ : ndarray of int, shape (K,)
    """

    def __init__(
        self,
        generation_threshold: float = 0.5,
        max_local_size: int = 1000,
        n_predict_models: int = 4,
        lengthscale: Any = None,
        signal_var: float | None = None,
        noise_var: float | None = None,
        n_subset: int = 1000,
        random_state: Any = None,
    ):
        self.generation_threshold = generation_threshold
        self.max_local_size = max_local_size
        self.n_predict_models = n_predict_models
        self.lengthscale = lengthscale
        self.signal_var = signal_var
        self.noise_var = noise_var
        self.n_subset = n_subset
        self.random_state = random_state

    def _partition(self, Z: np.ndarray) -> list[np.ndarray]:
        """Row indices of each local model, for inputs ``Z`` [n, d] scaled by ``ell``."""
        log_w_gen = np.log(self.generation_threshold) if self.generation_threshold > 0 else -np.inf
        cap = int(self.max_local_size)
        n, d = Z.shape
        sums = np.empty((0, d))
        centers = np.empty((0, d))
        counts = np.empty(0, dtype=np.int64)
        members: list[list[int]] = []
        for i in range(n):
            z = Z[i]
            best = -1
            if counts.size:
                log_w = -0.5 * np.einsum("kj,kj->k", centers - z, centers - z)
                log_w[counts >= cap] = -np.inf
                k = int(np.argmax(log_w))
                if np.isfinite(log_w[k]) and log_w[k] >= log_w_gen:
                    best = k
            if best < 0:
                sums = np.vstack([sums, z])
                centers = np.vstack([centers, z])
                counts = np.append(counts, 1)
                members.append([i])
            else:
                sums[best] += z
                counts[best] += 1
                centers[best] = sums[best] / counts[best]
                members[best].append(i)
        self.centers_scaled_ = centers
        return [np.asarray(m) for m in members]

    def _check_threshold(self) -> None:
        w = self.generation_threshold
        if isinstance(w, bool) or not isinstance(w, Real) or not 0.0 <= float(w) <= 1.0:
            raise ValueError(f"generation_threshold must lie in [0, 1], got "
                             f"{self.generation_threshold!r}")

    def fit(self, X: Any, y: Any) -> LocalGPRegressor:
        """Partition the rows into local models and factorise each local GP.

        Parameters
        ----------
        X : array-like of shape (n, d)
        y : array-like of shape (n,)

        Returns
        -------
        self
        """
        with _unfitted_on_error(self):
            X, y = _fit_data(self, X, y, {"max_local_size": 1, "n_predict_models": 1,
                                          "n_subset": 1}, check=self._check_threshold)
            self.hyperparameters_ = _natural_hyperparameters(self, X, y)
            hyp = Hyperparameters.from_values(
                self.hyperparameters_["lengthscale"], self.hyperparameters_["signal_var"],
                self.hyperparameters_["noise_var"], X.shape[1],
            )
            self._kernel = hyp.kernel()
            Z = self._kernel.scale(X)
            self.y_mean_ = float(y.mean())
            groups = self._partition(Z)
            self._local_inputs: list[np.ndarray] = []
            self._local_alpha: list[np.ndarray] = []
            for rows in groups:
                Zk = Z[rows]
                K = self._kernel.evaluate_scaled(Zk, Zk)
                K[np.diag_indices(len(rows))] += hyp.noise_var
                L, _ = jittered_cholesky(K)
                self._local_inputs.append(Zk)
                self._local_alpha.append(
                    solve_upper_from_lower(L, solve_lower(L, y[rows] - self.y_mean_))
                )
            self.local_sizes_ = np.array([len(g) for g in groups])
            self.centers_ = self.centers_scaled_ * self._kernel.lengthscale
            return self

    def predict(self, X: Any) -> np.ndarray:
        """Weighted average of the nearest local GPs' means, shape (n*,).

        Parameters
        ----------
        X : array-like of shape (n*, d)
        """
        X = _predict_data(self, X, "centers_")
        Zs = self._kernel.scale(X)
        C = self.centers_scaled_
        zz, cc = np.einsum("ij,ij->i", Zs, Zs), np.einsum("kj,kj->k", C, C)
        sq = zz[:, None] + cc[None, :] - 2.0 * Zs @ C.T
        # the expansion rounds to ~4 eps (|z|^2 + |c|^2): rows where that could move a
        # log-weight by more than 1e-8 (inputs thousands of length scales from the
        # origin, e.g. a large offset) take exact differences instead
        far = np.flatnonzero(zz + cc.max() > _FAR_SQUARED_NORM)
        block = max(1, _DIFFERENCE_BLOCK_ENTRIES // (C.shape[0] * C.shape[1]))
        for start in range(0, far.size, block):
            rows = far[start : start + block]
            diff = Zs[rows, None, :] - C[None, :, :]
            sq[rows] = np.einsum("ikj,ikj->ik", diff, diff)
        log_w = -0.5 * np.maximum(sq, 0.0)  # [n*, K]
        M = min(int(self.n_predict_models), C.shape[0])
        nearest = np.argpartition(-log_w, M - 1, axis=1)[:, :M]  # [n*, M]
        log_w_near = np.take_along_axis(log_w, nearest, axis=1)
        # weights relative to the largest one per row, so they never underflow together
        weights = np.exp(log_w_near - log_w_near.max(axis=1, keepdims=True))
        weights /= weights.sum(axis=1, keepdims=True)
        out = np.zeros(X.shape[0])
        for k in np.unique(nearest):
            rows, slot = np.nonzero(nearest == k)
            mu = self._kernel.evaluate_scaled(Zs[rows], self._local_inputs[k]) @ (
                self._local_alpha[k])
            out[rows] += weights[rows, slot] * mu
        return self.y_mean_ + out
