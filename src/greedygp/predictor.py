"""One prediction path for every greedygp model: :class:`OutputPredictor` and :func:`predict`.

Every fitted model of one output, DTC (paper eq. 6), FITC and the exact GP, is
held as the same few arrays in standardised units, and predicted by the same
formula, the one the C library (``greedygp_rt``) evaluates from a model file::

    k_*  = k(X_I, x_*)                          [m]
    mean = k_*^T a
    var  = k(x_*, x_*) - ||L^-1 k_*||^2 + sn2 ||L_M^-1 L^-1 k_*||^2   (latent)

How each model fills the factors (``L`` and ``L_M`` lower triangular, [m, m]):

* DTC: ``L = chol(K_I)``, ``L_M = chol(sn2 I + V V^T)``, ``a = L^-T L_M^-T b``.
* FITC: ``L = chol(K_mm + j sf2 I)`` and ``L_M = sqrt(sn2) L_A`` with
  ``L_A = chol(I + V Lambda^-1 V^T)``, so that the last term is FITC's
  ``||L_A^-1 L^-1 k_*||^2``.
* Exact GP on all ``n`` rows (``X_I`` = the training inputs): with
  ``L_0 = chol(K + sn2 I)``, ``L = L_0 / sqrt(2)`` and ``L_M = sqrt(2 sn2) I``;
  then ``||L^-1 k_*||^2 = 2 q`` and ``sn2 ||L_M^-1 L^-1 k_*||^2 = q`` with
  ``q = ||L_0^-1 k_*||^2``, so ``var = k_** - q``, the exact latent variance.

The module depends on the kernels and the triangular solves only: no scikit-learn
and no file format (:mod:`greedygp.model_file` stores these arrays).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._linalg import solve_lower
from .kernels import Hyperparameters

__all__ = ["OutputPredictor", "predict", "predictive_covariance"]

MISSING_FACTORS_MESSAGE = "this model was saved without the factors needed for the variance"


@dataclass
class OutputPredictor:
    """What one output needs for prediction (standardised units).

    Attributes
    ----------
    hyperparameters : Hyperparameters
    active_inputs : ndarray of shape (m, d)
        ``X_I``, standardised (FITC: the pseudo-inputs; exact GP: every training row).
    alpha : ndarray of shape (m,)
        The prediction vector ``a``: the mean is ``k_*^T a``.
    chol_active : ndarray of shape (m, m) or None
        ``L``, lower triangular (module docstring: what it is for each model).
    chol_m : ndarray of shape (m, m) or None
        ``L_M``, lower triangular; both factors are ``None`` in a mean-only model.
    y_mean, y_scale : float
        Target standardisation.
    """

    hyperparameters: Hyperparameters
    active_inputs: np.ndarray
    alpha: np.ndarray
    chol_active: np.ndarray | None
    chol_m: np.ndarray | None
    y_mean: float = 0.0
    y_scale: float = 1.0

    @property
    def n_active(self) -> int:
        """``m``, the number of active (or inducing, or training) inputs."""
        return int(self.alpha.shape[0])

    @property
    def has_variance(self) -> bool:
        """Whether both factors needed by the variance are held."""
        return self.chol_active is not None and self.chol_m is not None

    def mean_only(self) -> OutputPredictor:
        """The same predictor without the variance factors (``O(m d)`` memory)."""
        return OutputPredictor(
            self.hyperparameters, self.active_inputs, self.alpha, None, None,
            self.y_mean, self.y_scale,
        )


def predict(
    predictor: OutputPredictor,
    Z: np.ndarray,
    *,
    return_var: bool = False,
    chunk_size: int = 4096,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Predictive mean and latent variance (eq. 6) in standardised units.

    ``mean = k_*^T a``;  ``var = k_** - ||L^-1 k_*||^2 + sn2 ||L_M^-1 L^-1 k_*||^2``,
    clipped at 0.

    Parameters
    ----------
    predictor : OutputPredictor
    Z : ndarray of shape (n_test, d)
        Standardised test inputs.
    return_var : bool
        Also return the latent variance (needs the Cholesky factors).
    chunk_size : int
        Test rows per block, so memory stays ``O(chunk_size * m)``.

    Returns
    -------
    mean : ndarray of shape (n_test,)
    var : ndarray of shape (n_test,) or None
        ``None`` unless ``return_var``.

    Raises
    ------
    ValueError
        ``return_var`` for a predictor without its factors.
    """
    if return_var and not predictor.has_variance:
        raise ValueError(MISSING_FACTORS_MESSAGE)
    hyp = predictor.hyperparameters
    kernel = hyp.kernel()
    Z_active = kernel.scale(predictor.active_inputs)
    mean = np.empty(Z.shape[0])
    var = np.empty(Z.shape[0]) if return_var else None
    for start in range(0, Z.shape[0], chunk_size):
        rows = slice(start, start + chunk_size)
        K_star = kernel.evaluate_scaled(Z_active, kernel.scale(Z[rows]))  # [m, chunk]
        mean[rows] = predictor.alpha @ K_star
        if var is not None:
            assert predictor.chol_active is not None and predictor.chol_m is not None
            W = solve_lower(predictor.chol_active, K_star)
            U = solve_lower(predictor.chol_m, W)
            v = kernel.signal_var - np.einsum("ij,ij->j", W, W)
            v += hyp.noise_var * np.einsum("ij,ij->j", U, U)
            var[rows] = np.maximum(v, 0.0)
    return mean, var


def predictive_covariance(
    predictor: OutputPredictor, Z: np.ndarray, *, include_noise: bool = False
) -> np.ndarray:
    """Joint predictive covariance of one output at standardised test inputs.

    ``cov = K_** - W^T W + sn2 U^T U`` with ``W = L^-1 K_{I,*}`` and ``U = L_M^-1 W``:
    :func:`predict`'s formula for every pair of test points (its diagonal is
    :func:`predict`'s latent variance), so it holds for DTC, FITC and the exact GP
    alike (module docstring).

    Parameters
    ----------
    predictor : OutputPredictor
        With its Cholesky factors (a mean-only model file has none).
    Z : ndarray of shape (n_test, d)
        Standardised test inputs.
    include_noise : bool
        Add ``sn2`` to the diagonal (the covariance of noisy observations).

    Returns
    -------
    cov : ndarray of shape (n_test, n_test)
        Symmetric, in standardised target units; the diagonal is clipped at 0 as the
        variance of :func:`predict` is.

    Raises
    ------
    ValueError
        A predictor without its factors.
    """
    if not predictor.has_variance:
        raise ValueError(MISSING_FACTORS_MESSAGE)
    assert predictor.chol_active is not None and predictor.chol_m is not None
    hyp = predictor.hyperparameters
    kernel = hyp.kernel()
    scaled = kernel.scale(Z)
    K_test = kernel.evaluate_scaled(scaled, scaled)
    K_cross = kernel.evaluate_scaled(kernel.scale(predictor.active_inputs), scaled)
    W = solve_lower(predictor.chol_active, K_cross)
    U = solve_lower(predictor.chol_m, W)
    cov = K_test - W.T @ W + hyp.noise_var * (U.T @ U)
    cov = 0.5 * (cov + cov.T)
    diagonal = np.einsum("ii->i", cov)
    np.maximum(diagonal, 0.0, out=diagonal)
    if include_noise:
        diagonal += hyp.noise_var
    return cov
