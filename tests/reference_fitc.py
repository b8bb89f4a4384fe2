"""Dense O(n^3) references for FITC and the exact GP (small problems only).

Everything here builds full n×n matrices on purpose: it is the slow, obviously
correct version that the streamed implementations are checked against.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import multivariate_normal

from greedygp.fitc import KMM_JITTER
from greedygp.kernels import Hyperparameters


def se_ard(X1: np.ndarray, X2: np.ndarray, ell: np.ndarray, sf2: float) -> np.ndarray:
    """Textbook SE-ARD, one pair at a time (no GEMM tricks)."""
    D = (X1[:, None, :] - X2[None, :, :]) / ell
    return sf2 * np.exp(-0.5 * np.sum(D * D, axis=-1))


def fitc_covariance(hyp: Hyperparameters, Z: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``C = Q + diag(K - Q) + sn2 I`` with ``Q = K_nm (K_mm + j sf2 I)^-1 K_mn``."""
    ell, sf2, sn2 = hyp.lengthscale, hyp.signal_var, hyp.noise_var
    K_mm = se_ard(Z, Z, ell, sf2) + KMM_JITTER * sf2 * np.eye(Z.shape[0])
    K_mn = se_ard(Z, X, ell, sf2)
    Q = K_mn.T @ np.linalg.solve(K_mm, K_mn)
    K_nn = se_ard(X, X, ell, sf2)
    return Q + np.diag(np.diag(K_nn - Q)) + sn2 * np.eye(X.shape[0])


def fitc_nll_dense(hyp: Hyperparameters, Z: np.ndarray, X: np.ndarray, y: np.ndarray) -> float:
    """``-log N(y | 0, C)`` by scipy's dense Gaussian density."""
    C = fitc_covariance(hyp, Z, X)
    return float(-multivariate_normal(mean=np.zeros(len(y)), cov=C).logpdf(y))


def fitc_predict_dense(
    hyp: Hyperparameters, Z: np.ndarray, X: np.ndarray, y: np.ndarray, Xs: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """FITC predictive mean and latent variance, Snelson & Ghahramani eq. (8):
    ``mu = K_*m Σ K_mn Λ^-1 y``, ``var = K_** - Q_** + K_*m Σ K_m*``,
    ``Σ = (K_mm + K_mn Λ^-1 K_nm)^-1``."""
    ell, sf2, sn2 = hyp.lengthscale, hyp.signal_var, hyp.noise_var
    K_mm = se_ard(Z, Z, ell, sf2) + KMM_JITTER * sf2 * np.eye(Z.shape[0])
    K_mn = se_ard(Z, X, ell, sf2)
    K_sm = se_ard(Xs, Z, ell, sf2)
    Q_diag = np.sum(K_mn * np.linalg.solve(K_mm, K_mn), axis=0)
    lam = sf2 - Q_diag + sn2
    Sigma = np.linalg.inv(K_mm + (K_mn / lam) @ K_mn.T)
    mu = K_sm @ Sigma @ (K_mn @ (y / lam))
    var = (
        sf2
        - np.sum(K_sm.T * np.linalg.solve(K_mm, K_sm.T), axis=0)
        + np.sum(K_sm.T * (Sigma @ K_sm.T), axis=0)
    )
    return mu, var


def exact_gp_dense(
    hyp: Hyperparameters, X: np.ndarray, y: np.ndarray, Xs: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """Exact GP mean, latent variance and NLL with dense inverses."""
    ell, sf2, sn2 = hyp.lengthscale, hyp.signal_var, hyp.noise_var
    K = se_ard(X, X, ell, sf2) + sn2 * np.eye(X.shape[0])
    Ks = se_ard(Xs, X, ell, sf2)
    Kinv = np.linalg.inv(K)
    mu = Ks @ Kinv @ y
    var = sf2 - np.sum(Ks * (Ks @ Kinv), axis=1)
    nll = float(-multivariate_normal(mean=np.zeros(len(y)), cov=K).logpdf(y))
    return mu, var, nll
