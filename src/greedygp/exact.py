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

Model files: :meth:`greedygp.ExactGPRegressor.save` writes the same predictor (n active
inputs; with the factors the file holds two packed n×n triangles,
``include_variance=False`` only ``O(n d)``), which :func:`greedygp.load` and the C
library read like any other.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ._linalg import jittered_cholesky, solve_lower, solve_upper_from_lower
from ._optimize import LOG_2PI
from .fitc import real_array
from .kernels import Hyperparameters

__all__ = ["exact_nll_and_grad"]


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

    Raises
    ------
    ValueError
        ``X`` not 2-D, ``y`` not of shape (s,), length scales for another ``d``, or a
        value that is not finite.
    """
    X, y = real_array("X", X), real_array("y", y)
    if X.ndim != 2:
        raise ValueError(f"X must be 2-D (s, d), got shape {X.shape}")
    if y.shape != (X.shape[0],):
        raise ValueError(f"y must have shape ({X.shape[0]},), got {y.shape}")
    if hyp.n_features != X.shape[1]:
        raise ValueError(
            f"the hyperparameters have {hyp.n_features} length scales for inputs of "
            f"{X.shape[1]} columns"
        )
    for name, A in (("X", X), ("y", y)):
        if not np.all(np.isfinite(A)):
            raise ValueError(f"{name} contains NaN or infinity")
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


def __getattr__(name: str) -> Any:
    """``ExactGPRegressor`` from its old home, imported lazily from :mod:`greedygp.estimator`.

    The scikit-learn estimator lives in the estimator layer (this module stays free
    of scikit-learn); ``from greedygp.exact import ExactGPRegressor`` keeps working.
    """
    if name == "ExactGPRegressor":
        from .estimator import ExactGPRegressor

        return ExactGPRegressor
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
