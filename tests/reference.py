"""Dense, obviously-correct references for small problems (n <= 300).

Everything here builds full n x n matrices and uses ``numpy.linalg.solve``: slow,
simple, and independent of the library's incremental algebra.
"""

from __future__ import annotations

import numpy as np


def se_ard(X1, X2, lengthscale, signal_var):
    """``sf2 exp(-0.5 ||(x - x') / ell||^2)`` by explicit differences, (n1, n2)."""
    diff = (X1[:, None, :] - X2[None, :, :]) / lengthscale
    return signal_var * np.exp(-0.5 * np.sum(diff**2, axis=-1))


def gaussian_nll(y, cov):
    """``-log N(y | 0, cov)`` via slogdet and solve."""
    sign, logdet = np.linalg.slogdet(cov)
    assert sign > 0
    return 0.5 * (logdet + y @ np.linalg.solve(cov, y) + y.size * np.log(2 * np.pi))


def exact_gp(X, y, Xs, lengthscale, signal_var, noise_var):
    """Exact GP regression: mean and latent variance at Xs, and the NLL."""
    K = se_ard(X, X, lengthscale, signal_var) + noise_var * np.eye(X.shape[0])
    Ks = se_ard(X, Xs, lengthscale, signal_var)
    mean = Ks.T @ np.linalg.solve(K, y)
    var = signal_var - np.einsum("ij,ij->j", Ks, np.linalg.solve(K, Ks))
    return mean, var, gaussian_nll(y, K)


class DenseDTC:
    """The DTC model for a given active set, from its definition (paper eqs. 2–6)."""

    def __init__(self, X, y, active, lengthscale, signal_var, noise_var):
        self.X, self.y = X, y
        self.active = np.asarray(active)
        self.ell, self.sf2, self.sn2 = lengthscale, signal_var, noise_var
        X_I = X[self.active]
        self.K_I = se_ard(X_I, X_I, lengthscale, signal_var)
        self.K_In = se_ard(X_I, X, lengthscale, signal_var)
        # A = sn2 K_I + K_In K_nI,  a = A^-1 K_In y
        self.A = noise_var * self.K_I + self.K_In @ self.K_In.T
        self.a = np.linalg.solve(self.A, self.K_In @ y)
        Q = self.K_In.T @ np.linalg.solve(self.K_I, self.K_In)
        self.Q = Q

    @property
    def c(self):
        """Posterior mean at the training points ``K_nI a`` (eq. 5)."""
        return self.K_In.T @ self.a

    @property
    def p(self):
        """``diag(K - Q)``."""
        return self.sf2 - np.diag(self.Q)

    @property
    def s(self):
        """Latent posterior variance at the training points (eq. 5)."""
        return self.p + self.sn2 * np.einsum(
            "ij,ij->j", self.K_In, np.linalg.solve(self.A, self.K_In)
        )

    def nll(self):
        """``-log N(y | 0, sn2 I + Q)`` (eq. 4)."""
        return gaussian_nll(self.y, self.sn2 * np.eye(self.y.size) + self.Q)

    def predict(self, Xs):
        """Mean and latent variance (eq. 6)."""
        Ks = se_ard(self.X[self.active], Xs, self.ell, self.sf2)
        mean = Ks.T @ self.a
        var = (
            self.sf2
            - np.einsum("ij,ij->j", Ks, np.linalg.solve(self.K_I, Ks))
            + self.sn2 * np.einsum("ij,ij->j", Ks, np.linalg.solve(self.A, Ks))
        )
        return mean, var

    def b_norm_sq(self):
        """``b^T b = y^T V^T M^-1 V y = y^T K_nI A^-1 K_In y``."""
        return float(self.y @ self.c)


def smooth_problem(n=120, d=3, seed=0, noise=0.1):
    """A small smooth regression problem with standardised inputs."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, d))
    f = np.sin(X @ rng.standard_normal(d)) + 0.5 * np.cos(2 * X[:, 0])
    y = f + noise * rng.standard_normal(n)
    return X, y
