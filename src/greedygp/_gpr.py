"""scikit-learn ``GaussianProcessRegressor`` conventions shared by the estimators.

The pieces of that API that need more than the predictive mean and variance:

* draws from the joint predictive covariance of a set of test points (``sample_y``;
  the covariance itself is :func:`greedygp.predictor.predictive_covariance`);
* ``log_marginal_likelihood(theta, eval_gradient)`` at hyperparameters other than the
  fitted ones, with the conversion between the caller's units and the standardised
  units the models work in;
* a prior mean function ``prior_mean(X) -> Y`` (semi-parametric models: the GP learns
  the residual of a parametric model, e.g. rigid-body inverse dynamics);
* the tqdm progress bar behind ``verbose=True``.

Units. The estimators standardise inputs and targets, ``z = (x - x_mean) / x_scale``
and ``t = (y - y_mean) / y_scale``. A hyperparameter vector in the caller's units,
``theta = [log ell (d), log sf2, log sn2]`` with ``ell`` in input units and the
variances in squared target units, maps to the standardised one by a shift,
``theta_std = theta - [log x_scale, 2 log y_scale, 2 log y_scale]``, so gradients
with respect to either are the same; the log marginal likelihood of ``y`` is that of
``t`` minus ``n log y_scale`` (the Jacobian of the target standardisation).
"""

from __future__ import annotations

import math
import sys
import threading
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from sklearn.utils import check_random_state

from ._linalg import jittered_cholesky
from .kernels import Hyperparameters

__all__ = [
    "FitProgressBar",
    "StackedPriorMean",
    "check_prior_mean",
    "draw_samples",
    "evaluate_prior_mean",
    "log_marginal_likelihood_at",
    "sample_y",
    "theta_from_standardised",
]

#: the metadata keys of a model file that record a prior mean (docs/model-format.md)
PRIOR_MEAN_REQUIRED_KEY = "prior_mean_required"
PRIOR_MEAN_NAME_KEY = "prior_mean_name"

NegativeLogLikelihood = Callable[[int, Hyperparameters], tuple[float, np.ndarray]]


def random_state_for_draws(
    random_state: Any,
) -> np.random.RandomState | np.random.Generator:
    """The generator ``sample_y`` draws from: a ``numpy.random.Generator`` as it is, else
    scikit-learn's ``check_random_state(random_state)`` (int, RandomState or None), so
    that the draws for those stay scikit-learn's.

    Raises
    ------
    ValueError
        For anything else, naming what is accepted.
    """
    if isinstance(random_state, np.random.Generator):
        return random_state
    try:
        return check_random_state(random_state)
    except ValueError:
        raise ValueError(
            "random_state must be None, an int, a numpy.random.RandomState or a "
            f"numpy.random.Generator, got {random_state!r}"
        ) from None


def draw_samples(
    means: Sequence[np.ndarray],
    covariances: Sequence[np.ndarray],
    n_samples: int,
    random_state: Any,
    y_2d: bool,
) -> np.ndarray:
    """Draws from independent Gaussians ``N(means[j], covariances[j])``, one per output.

    The square root is :func:`greedygp._linalg.jittered_cholesky` of each covariance:
    a posterior covariance at points the data pins down is singular to round-off, and
    the jitter (at most ``1e4 sqrt(eps)`` times its mean diagonal) makes it factorable.

    Parameters
    ----------
    means : sequence of ndarray of shape (n_test,)
    covariances : sequence of ndarray of shape (n_test, n_test)
    n_samples : int
    random_state : int, RandomState instance, Generator or None
        As in scikit-learn (``check_random_state``), or a ``numpy.random.Generator``,
        which draws (and advances) itself.
    y_2d : bool
        The model was fitted on 2-D targets.

    Returns
    -------
    samples : ndarray of shape (n_test, n_samples) or (n_test, k, n_samples)
        scikit-learn's layout.
    """
    if isinstance(n_samples, (bool, np.bool_)) or not isinstance(n_samples, (int, np.integer)):
        raise ValueError(f"n_samples must be a positive integer, got {n_samples!r}")
    if n_samples < 1:
        raise ValueError(f"n_samples must be a positive integer, got {n_samples!r}")
    rng = random_state_for_draws(random_state)
    draws = []
    for mean, cov in zip(means, covariances, strict=True):
        factor, _ = jittered_cholesky(cov)
        draws.append(mean[:, None] + factor @ rng.standard_normal((mean.shape[0], n_samples)))
    return np.stack(draws, axis=1) if y_2d else draws[0]


def sample_y(
    predict: Callable[..., Any],
    X: Any,
    n_samples: int,
    random_state: Any,
    include_noise: bool,
) -> np.ndarray:
    """scikit-learn's ``sample_y`` from an estimator's ``predict(X, return_cov=True)``.

    Parameters
    ----------
    predict : callable
        The fitted estimator's ``predict``.
    X : array-like of shape (n_test, d)
    n_samples : int
    random_state : int, RandomState instance, Generator or None
        As in :func:`draw_samples`.
    include_noise : bool
        Draw noisy observations instead of latent function values.

    Returns
    -------
    samples : ndarray of shape (n_test, n_samples) or (n_test, k, n_samples)
    """
    mean, cov = predict(X, return_cov=True, include_noise=include_noise)
    y_2d = mean.ndim == 2
    if y_2d:
        means = [mean[:, k] for k in range(mean.shape[1])]
        covariances = [cov[:, :, k] for k in range(cov.shape[2])]
    else:
        means, covariances = [mean], [cov]
    return draw_samples(means, covariances, n_samples, random_state, y_2d)


# ---------------------------------------------------------- marginal likelihood
def theta_from_standardised(
    hyperparameters: Hyperparameters, x_scale: np.ndarray, y_scale: float
) -> np.ndarray:
    """``theta`` in the caller's units, ``[log ell, log sf2, log sn2]``, shape (d + 2,)."""
    shift = np.concatenate([np.log(x_scale), [2.0 * math.log(y_scale)] * 2])
    return hyperparameters.to_vector() + shift


def log_marginal_likelihood_at(
    theta: Any,
    eval_gradient: bool,
    *,
    x_scale: np.ndarray,
    y_scales: Sequence[float],
    n_samples: int,
    y_2d: bool,
    negative_log_likelihood: NegativeLogLikelihood,
) -> float | np.ndarray | tuple[float | np.ndarray, np.ndarray]:
    """scikit-learn's ``log_marginal_likelihood(theta, eval_gradient)`` for k outputs.

    Parameters
    ----------
    theta : array-like of shape (d + 2,) or (k, d + 2)
        ``[log ell (input units), log sf2, log sn2 (squared target units)]``; one row
        per output, or one row used for every output.
    eval_gradient : bool
        Also return the gradient with respect to ``theta``.
    x_scale : ndarray of shape (d,)
    y_scales : sequence of float, length k
    n_samples : int
        Training rows ``n``.
    y_2d : bool
        The model was fitted on 2-D targets (results then carry an output axis).
    negative_log_likelihood : callable
        ``(output, hyperparameters_std) -> (nll_std, grad_std)``, the model's NLL of
        the standardised targets and its gradient, shape (d + 2,).

    Returns
    -------
    lml : float or ndarray of shape (k,)
        ``log p(y | theta)`` in the caller's units: ``-nll_std - n log y_scale``.
    grad : ndarray of shape (d + 2,) or (k, d + 2), if ``eval_gradient``
    """
    d, k = x_scale.shape[0], len(y_scales)
    try:
        values = np.asarray(theta, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"theta must be an array of {d + 2} numbers, got {theta!r}") from None
    if values.ndim == 1 and values.shape[0] == d + 2:
        values = np.broadcast_to(values, (k, d + 2))
    if values.shape != (k, d + 2):
        expected = f"({d + 2},)" + (f" or ({k}, {d + 2})" if k > 1 else "")
        raise ValueError(
            f"theta must have shape {expected} ([log lengthscale x {d}, log signal_var, "
            f"log noise_var]), got {values.shape}"
        )
    if not np.all(np.isfinite(values)):
        raise ValueError("theta must be finite")
    lml = np.empty(k)
    grad = np.empty((k, d + 2))
    for j, y_scale in enumerate(y_scales):
        shift = np.concatenate([np.log(x_scale), [2.0 * math.log(y_scale)] * 2])
        nll, g = negative_log_likelihood(j, Hyperparameters.from_vector(values[j] - shift))
        lml[j] = -nll - n_samples * math.log(y_scale)
        grad[j] = -np.asarray(g)
    value: float | np.ndarray = lml if y_2d else float(lml[0])
    if eval_gradient:
        return value, (grad if y_2d else grad[0])
    return value


# ------------------------------------------------------------------ prior mean
def check_prior_mean(prior_mean: Any) -> None:
    """Raise ``ValueError`` unless ``prior_mean`` is ``None`` or callable."""
    if prior_mean is not None and not callable(prior_mean):
        raise ValueError(
            f"prior_mean must be None or a callable X -> y, got {type(prior_mean).__name__}"
        )


def evaluate_prior_mean(prior_mean: Callable[[np.ndarray], Any], X: np.ndarray, k: int):
    """``prior_mean(X)`` as an array of shape (n, k), checked.

    Parameters
    ----------
    prior_mean : callable
        Called with the validated inputs, ndarray of shape (n, d), in the caller's
        units; returns shape (n,) (one output) or (n, k).
    X : ndarray of shape (n, d)
    k : int
        Number of outputs.

    Returns
    -------
    ndarray of shape (n, k)

    Raises
    ------
    ValueError
        The result has another shape, is not numeric, or is not finite.
    """
    n = X.shape[0]
    name = getattr(prior_mean, "__name__", type(prior_mean).__name__)
    result = prior_mean(X)  # the caller's own errors propagate as they are
    try:
        values = np.asarray(result, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"prior_mean {name!r} did not return numbers: {exc}") from None
    if values.shape == (n,) and k == 1:
        values = values[:, None]
    if values.shape != (n, k):
        expected = f"({n},) or ({n}, 1)" if k == 1 else f"({n}, {k})"
        raise ValueError(
            f"prior_mean {name!r} returned shape {values.shape}; expected {expected} for "
            f"{n} rows and {k} output(s)"
        )
    if not np.all(np.isfinite(values)):
        raise ValueError(f"prior_mean {name!r} returned NaN or infinity")
    return values


def prior_mean_name(prior_mean: Any) -> str:
    """A readable name of the callable for the model file (information only)."""
    module = getattr(prior_mean, "__module__", None) or ""
    name = getattr(prior_mean, "__qualname__", None) or type(prior_mean).__qualname__
    return f"{module}.{name}" if module else name


class StackedPriorMean:
    """The prior mean of models joined by :func:`greedygp.stack_outputs`.

    Parameters
    ----------
    parts : list of (callable or None, int)
        Each model's prior mean (``None``: zero) and its number of outputs.
    """

    def __init__(self, parts: list[tuple[Callable[[np.ndarray], Any] | None, int]]):
        self.parts = parts

    def __call__(self, X: np.ndarray) -> np.ndarray:
        columns = [
            np.zeros((X.shape[0], k)) if f is None else evaluate_prior_mean(f, X, k)
            for f, k in self.parts
        ]
        return np.hstack(columns)


# -------------------------------------------------------------------- progress
class FitProgressBar:
    """One tqdm bar per output on standard error, for ``verbose=True`` fits.

    Outputs that fit at the same time (``n_jobs``) keep a bar each; an output's bar
    is closed once that output is done (``stage="done"``) and another output's bar
    opens, so outputs fitted one after another show one bar at a time.

    Parameters
    ----------
    unit : str
        What the bar counts ("pt": active points; "eval": likelihood evaluations).
    """

    def __init__(self, unit: str):
        self.unit = unit
        self.bars: dict[int, Any] = {}  # output -> its open tqdm bar
        self.finished: set[int] = set()  # outputs whose "done" event has come
        self._lock = threading.Lock()  # the outputs' fits report from their threads

    def update(self, output: int, n_outputs: int, done: int, total: int, **postfix: Any) -> None:
        """Move output ``output``'s bar to ``done`` of ``total``; ``postfix`` is shown beside it."""
        from tqdm import tqdm

        with self._lock:
            bar = self.bars.get(output)
            if bar is None:
                for finished in sorted(self.finished & self.bars.keys()):
                    self.bars.pop(finished).close()
                bar = self.bars[output] = tqdm(
                    total=total,
                    unit=self.unit,
                    file=sys.stderr,
                    dynamic_ncols=True,
                    desc=f"output {output + 1}/{n_outputs}",
                )
            if total > bar.total:  # a cap passed by a few (FITC): the total follows
                bar.total = total
            bar.update(done - bar.n)
            if postfix:
                bar.set_postfix(**postfix)

    def show_progress(self, progress: Any) -> None:
        """Draw a :class:`greedygp.em.Progress` event.

        Selection and M-steps: active points, with the EM step and NLL beside them;
        ``stage="optimize"`` (FITC, the exact GP): optimiser steps and the NLL.
        """
        if progress.stage == "optimize":
            self.update(
                progress.output, progress.n_outputs, progress.em_iteration, progress.n_em_iter,
                nll=f"{progress.nll:.4g}",
            )
            return
        if progress.stage == "done" and self.unit != "pt":
            self._finish(progress.output)
            return
        postfix = {}
        if progress.nll is not None:
            postfix = {"em": f"{progress.em_iteration}/{progress.n_em_iter}",
                       "nll": f"{progress.nll:.4g}"}
        self.update(
            progress.output, progress.n_outputs, progress.n_active, progress.n_active_target,
            **postfix,
        )
        if progress.stage == "done":
            self._finish(progress.output)

    def _finish(self, output: int) -> None:
        """Mark ``output`` done: its bar closes when another output's bar opens."""
        with self._lock:
            self.finished.add(output)

    def close(self) -> None:
        """Close every open bar."""
        with self._lock:
            for bar in self.bars.values():
                bar.close()
            self.bars.clear()
            self.finished.clear()
