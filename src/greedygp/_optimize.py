"""The one hyperparameter-optimiser path shared by every model.

Every estimator fits its hyperparameters the same way: bounded L-BFGS-B on a
negative log marginal likelihood in log space (the DTC NLL of eq. 13, the FITC
NLL, the exact GP's NLL), on standardised inputs and targets. This module holds
what they share: the constant ``log 2π`` of the Gaussian normaliser, the
log-space bounds, the guard that turns a failed trial point into a value the
line search backs off from, and the single acceptance rule.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from scipy.optimize import OptimizeResult, minimize

__all__ = [
    "LOG_2PI",
    "LOG_LENGTHSCALE_BOUNDS",
    "LOG_NOISE_VAR_BOUNDS",
    "LOG_SIGNAL_VAR_BOUNDS",
    "guarded",
    "hyperparameter_bounds",
    "minimize_lbfgsb",
]

#: ``log(2π)``, the per-row constant of a Gaussian log density
LOG_2PI = math.log(2.0 * math.pi)

#: bounds on ``log ell_j`` for standardised inputs (unit variance per column)
LOG_LENGTHSCALE_BOUNDS = (math.log(1e-3), math.log(1e4))
#: bounds on ``log sf2`` for a standardised target (variance 1)
LOG_SIGNAL_VAR_BOUNDS = (math.log(1e-4), math.log(1e3))
#: Bounds on ``log sn2`` for a standardised target. The target has variance 1, so
#: any ``sn2`` above about 1 already explains every row as noise and the upper
#: bound is only a backstop: 100 is used rather than 10 because the bounds shape
#: L-BFGS-B's projected steps, and with 10 the float32 DTC fit of
#: ``tests/test_dtype.py`` is led to lengthscales at their lower bound.
LOG_NOISE_VAR_BOUNDS = (math.log(1e-7), math.log(1e2))

Objective = Callable[[np.ndarray], tuple[float, np.ndarray]]


def hyperparameter_bounds(n_features: int) -> list[tuple[float, float]]:
    """L-BFGS-B bounds for ``theta = [log ell_1..d, log sf2, log sn2]``.

    Parameters
    ----------
    n_features : int
        Input dimension ``d``.

    Returns
    -------
    list of (float, float), length d + 2
        ``(low, high)`` per entry of ``theta``, in the order of
        :meth:`greedygp.kernels.Hyperparameters.to_vector`.
    """
    if int(n_features) != n_features or n_features < 1:
        raise ValueError(f"n_features must be a positive integer, got {n_features!r}")
    return [LOG_LENGTHSCALE_BOUNDS] * int(n_features) + [
        LOG_SIGNAL_VAR_BOUNDS,
        LOG_NOISE_VAR_BOUNDS,
    ]


def guarded(objective: Objective) -> Objective:
    """Wrap an objective so that a degenerate trial point reads as ``(inf, 0)``.

    A ``LinAlgError`` (a Gram matrix not positive definite at this point) or a
    non-finite value or gradient becomes ``(inf, zeros)``, which makes
    L-BFGS-B's line search back off instead of stopping with an error.

    Parameters
    ----------
    objective : callable
        ``theta`` (ndarray of shape (p,)) -> ``(value, gradient)`` with
        ``gradient`` of shape (p,).

    Returns
    -------
    callable
        The same signature; ``value`` is a float.
    """

    def safe(theta: np.ndarray) -> tuple[float, np.ndarray]:
        try:
            value, grad = objective(theta)
        except np.linalg.LinAlgError:
            return math.inf, np.zeros_like(theta)
        value = float(value)
        if not (math.isfinite(value) and np.all(np.isfinite(grad))):
            return math.inf, np.zeros_like(theta)
        return value, grad

    return safe


def minimize_lbfgsb(
    objective: Objective,
    theta0: np.ndarray,
    *,
    max_iter: int,
    bounds: Sequence[tuple[float | None, float | None]],
    max_fun: int | None = None,
    start_value: float | None = None,
    callback: Callable[[np.ndarray], None] | None = None,
) -> tuple[OptimizeResult, bool]:
    """Bounded L-BFGS-B on the guarded ``objective``, with one acceptance rule.

    The result is accepted only when its value is finite and strictly below the
    value at ``theta0``; callers keep their starting point otherwise.

    Parameters
    ----------
    objective : callable
        ``theta`` (ndarray of shape (p,)) -> ``(value, gradient of shape (p,))``;
        wrapped with :func:`guarded`.
    theta0 : ndarray of shape (p,)
        Starting point.
    max_iter : int
        L-BFGS-B iterations (``maxiter``).
    bounds : sequence of (float or None, float or None), length p
    max_fun : int or None
        Limit on objective evaluations (``maxfun``); ``None`` keeps SciPy's default.
    start_value : float or None
        The guarded objective's value at ``theta0`` when the caller already has
        it; otherwise it is taken from the optimiser's first evaluation at
        ``theta0`` (or evaluated once more if ``theta0`` lies outside ``bounds``).
    callback : callable or None
        Called with the iterate (ndarray of shape (p,)) after each iteration.

    Returns
    -------
    result : scipy.optimize.OptimizeResult
    accepted : bool
        ``result.fun`` is finite and strictly below the value at ``theta0``.
    """
    theta0 = np.asarray(theta0, dtype=np.float64)
    if len(bounds) != theta0.size:
        raise ValueError(f"bounds has {len(bounds)} entries for a theta0 of size {theta0.size}")
    if max_iter < 0:
        raise ValueError(f"max_iter must be non-negative, got {max_iter!r}")
    safe = guarded(objective)
    at_start: list[float] = []

    def recorded(theta: np.ndarray) -> tuple[float, np.ndarray]:
        value, grad = safe(theta)
        if not at_start and np.array_equal(theta, theta0):
            at_start.append(value)
        return value, grad

    options: dict[str, int] = {"maxiter": int(max_iter)}
    if max_fun is not None:
        options["maxfun"] = int(max_fun)
    result = minimize(
        recorded,
        theta0,
        jac=True,
        method="L-BFGS-B",
        bounds=bounds,
        options=options,
        callback=callback,
    )
    if start_value is None:
        start_value = at_start[0] if at_start else safe(theta0)[0]
    accepted = math.isfinite(result.fun) and float(result.fun) < start_value
    return result, accepted
