"""Incremental sparse-spectrum GP regression (I-SSGPR), the online peer of partial_fit.

Gijsberts and Metta, "Real-time model learning using Incremental Sparse Spectrum
Gaussian Process Regression", Neural Networks 41 (2013): random Fourier features of
the SE-ARD kernel and Bayesian linear regression on them, updated row by row.

``phi(x) = sqrt(sf2 / D) [cos(Omega^T x), sin(Omega^T x)]`` [2D] with the
frequencies ``Omega`` [d, D] drawn from ``N(0, diag(ell^-2))``, so
``phi(x)^T phi(x') -> k(x, x')`` as ``D`` grows. The posterior mean weights are
``w = A^-1 Phi^T y`` with ``A = sn2 I + Phi^T Phi`` [2D, 2D]. Each new row is a
recursive-least-squares step on ``P = A^-1`` (Sherman–Morrison:
``P <- P - (P phi)(P phi)^T / (1 + phi^T P phi)``, ``w <- w + P phi (y - phi^T w)``
with the new ``P``), ``O(D^2)`` per row and independent of the rows seen; ``P`` is
re-symmetrised every step. The paper keeps ``A`` as a Cholesky factor with
rank-one updates instead (more robust in single precision); in float64 with
``A >= sn2 I`` both give the batch solution, which the benchmark checks by
refitting I-SSGPR in one batch on the same rows. Each output has its own feature
map, from greedygp's learned hyperparameters for that output.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import cho_factor, cho_solve

__all__ = ["IncrementalSSGPR"]


class IncrementalSSGPR:
    """I-SSGPR for one output (standardised inputs and target).

    Parameters
    ----------
    lengthscale : ndarray of shape (d,)
    signal_var, noise_var : float
    n_frequencies : int
        ``D``; the model has ``2 D`` features.
    seed : int
    """

    def __init__(
        self,
        lengthscale: np.ndarray,
        signal_var: float,
        noise_var: float,
        n_frequencies: int,
        seed: int = 0,
    ):
        rng = np.random.default_rng(seed)
        d = lengthscale.shape[0]
        self.omega = rng.normal(size=(d, n_frequencies)) / lengthscale[:, None]
        self.feature_scale = math.sqrt(signal_var / n_frequencies)
        n_features = 2 * n_frequencies
        self.noise_var = float(noise_var)
        self.P = np.eye(n_features) / noise_var  # A^-1
        self.w = np.zeros(n_features)
        self.A = noise_var * np.eye(n_features)  # kept by fit_batch only
        self.phi_y = np.zeros(n_features)

    def features(self, X: np.ndarray) -> np.ndarray:
        """``phi(X)`` [n, 2D] for X [n, d]."""
        projection = X @ self.omega
        return self.feature_scale * np.hstack([np.cos(projection), np.sin(projection)])

    def fit_batch(self, X: np.ndarray, y: np.ndarray) -> None:
        """Add many rows at once (``A += Phi^T Phi``, solved), for the initial data."""
        Phi = self.features(X)
        self.A += Phi.T @ Phi
        self.phi_y += Phi.T @ y
        self.w = self.batch_weights()
        self.P = cho_solve(cho_factor(self.A, lower=True), np.eye(self.A.shape[0]))

    def update(self, x: np.ndarray, y: float) -> None:
        """One row: Sherman–Morrison step on ``P`` and ``w``, ``O(D^2)``."""
        phi = self.features(x[None, :])[0]
        P_phi = self.P @ phi
        gain = P_phi / (1.0 + phi @ P_phi)
        self.w += gain * (y - phi @ self.w)
        self.P -= np.outer(gain, P_phi)
        self.P = 0.5 * (self.P + self.P.T)

    def batch_weights(self) -> np.ndarray:
        """``A^-1 Phi^T y`` for the rows given to :meth:`fit_batch` (Cholesky solve)."""
        return cho_solve(cho_factor(self.A, lower=True), self.phi_y)

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Posterior mean [n] at X [n, d]."""
        return self.features(X) @ self.w
