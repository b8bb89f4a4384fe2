"""The squared-exponential ARD covariance function (paper eq. 14).

``k(x, x') = sf2 * exp(-0.5 * sum_k ((x_k - x'_k) / ell_k)^2)``

Hyperparameters live in log space: ``log_lengthscale`` [d] and ``log_signal_var``.
The likelihood's ``log_noise_var`` is kept beside them in :class:`Hyperparameters`
because every model optimises the three together.

Besides :meth:`SquaredExponentialARD.evaluate`, the kernel offers *contracted*
derivatives: for a weight matrix ``W`` of the same shape as ``K = k(X1, X2)``,
``sum_ij W_ij dK_ij/dtheta`` for every hyperparameter, and the gradient of that sum
with respect to ``X1``. Each reduces to GEMMs with the inputs, so the models never
build a derivative matrix per hyperparameter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Hyperparameters", "SquaredExponentialARD", "squared_distances"]


@dataclass(frozen=True)
class Hyperparameters:
    """SE-ARD kernel and Gaussian-noise hyperparameters, in log space.

    Attributes
    ----------
    log_lengthscale : ndarray of shape (d,)
        ``log ell_k``.
    log_signal_var : float
        ``log sf2``.
    log_noise_var : float
        ``log sn2``.
    """

    log_lengthscale: np.ndarray
    log_signal_var: float
    log_noise_var: float

    @property
    def lengthscale(self) -> np.ndarray:
        """``ell`` [d]."""
        return np.exp(self.log_lengthscale)

    @property
    def signal_var(self) -> float:
        """``sf2``."""
        return float(np.exp(self.log_signal_var))

    @property
    def noise_var(self) -> float:
        """``sn2``."""
        return float(np.exp(self.log_noise_var))

    @property
    def n_features(self) -> int:
        return int(self.log_lengthscale.shape[0])

    def to_vector(self) -> np.ndarray:
        """``theta = [log ell (d), log sf2, log sn2]``, shape (d + 2,)."""
        return np.concatenate(
            [self.log_lengthscale, [self.log_signal_var, self.log_noise_var]]
        ).astype(np.float64)

    @classmethod
    def from_vector(cls, theta: np.ndarray) -> Hyperparameters:
        """Inverse of :meth:`to_vector`; ``theta`` has shape (d + 2,)."""
        theta = np.asarray(theta, dtype=np.float64)
        return cls(theta[:-2].copy(), float(theta[-2]), float(theta[-1]))

    @classmethod
    def from_values(
        cls, lengthscale: np.ndarray | float, signal_var: float, noise_var: float, n_features: int
    ) -> Hyperparameters:
        """Build from natural-scale values; a scalar length scale is broadcast to ``d``.

        Raises ``ValueError`` unless every value is finite and positive.
        """
        ell = np.broadcast_to(np.asarray(lengthscale, dtype=np.float64), (n_features,)).copy()
        values = np.concatenate([ell, [signal_var, noise_var]]).astype(np.float64)
        if not np.all(np.isfinite(values) & (values > 0)):
            raise ValueError(
                "length scales, signal variance and noise variance must all be finite and "
                "positive, got "
                f"lengthscale={lengthscale!r}, signal_var={signal_var!r}, noise_var={noise_var!r}"
            )
        return cls(np.log(ell), float(np.log(signal_var)), float(np.log(noise_var)))

    def kernel(self) -> SquaredExponentialARD:
        return SquaredExponentialARD(self.log_lengthscale, self.log_signal_var)


# Squared distances beyond which exp(-d2 / 2) < 1e-20: a kernel value that small
# cannot matter beside sf2, so its exact distance is not needed.
_NEGLIGIBLE_SQUARED_DISTANCE = 2.0 * 20.0 * math.log(10.0)
# Relative kernel accuracy the repair aims at, in units of the dtype's eps
# (450 eps = 1e-13 in float64, a tenth of the C library's 1e-12 agreement).
_KERNEL_RTOL_EPS = 450.0
# Entries per row block (2 MiB of float64) when close pairs are repaired.
_REPAIR_BLOCK_ENTRIES = 1 << 18


def squared_distances(Z1: np.ndarray, Z2: np.ndarray) -> np.ndarray:
    """``D[i, j] = ||Z1[i] - Z2[j]||^2`` for Z1 (n1, d), Z2 (n2, d) -> (n1, n2).

    One GEMM for the bulk; then, for the pairs where the GEMM formula can be
    inaccurate where it matters, exact differences. The GEMM result's error is
    bounded by ``c eps (||z1||^2 + ||z2||^2)`` (``c = d + 4`` for the worst
    case, ``c = 2 + sqrt(d)`` for the typical, random-walk rounding). A row is
    repaired when its typical error could change ``exp(-D / 2)`` by more than
    ``450 eps`` relative (1e-13 in float64); within such a row, the pairs
    repaired are those whose true distance can be below
    :data:`_NEGLIGIBLE_SQUARED_DISTANCE` given the worst-case error. At the
    usual length scales (``||z||^2`` of order d) no row qualifies and the cost is
    the GEMM's alone.
    """
    eps = float(np.finfo(np.result_type(Z1, Z2, np.float32)).eps)
    d = Z1.shape[1]
    sq1 = np.einsum("ij,ij->i", Z1, Z1)
    sq2 = np.einsum("ij,ij->i", Z2, Z2)
    if sq1.size == 0 or sq2.size == 0:
        return np.zeros((Z1.shape[0], Z2.shape[0]), dtype=np.result_type(Z1, Z2))
    row_norm = sq1 + sq2.max()  # >= ||z1_i||^2 + ||z2_j||^2 for every j
    repair = 0.5 * (2.0 + math.sqrt(d)) * eps * row_norm > _KERNEL_RTOL_EPS * eps
    if not repair.any():
        return _gemm_squared_distances(Z1, Z2, sq1, sq2)
    # row blocks, so that finding the close pairs reads a block still in cache
    d2 = np.empty((Z1.shape[0], Z2.shape[0]), dtype=np.result_type(Z1, Z2))
    threshold = _NEGLIGIBLE_SQUARED_DISTANCE + (d + 4.0) * eps * row_norm
    block = max(1, _REPAIR_BLOCK_ENTRIES // Z2.shape[0])
    for start in range(0, Z1.shape[0], block):
        rows = slice(start, start + block)
        d2[rows] = _gemm_squared_distances(Z1[rows], Z2, sq1[rows], sq2)
        if not repair[rows].any():
            continue
        local = np.flatnonzero(repair[rows])
        if local.size == d2[rows].shape[0]:  # the whole block: a view, not a copy
            near = d2[rows] < threshold[rows, None]
        else:
            near = d2[start + local] < threshold[start + local, None]
        # flat indices: np.nonzero on a 2-D mask is about twice as slow
        i, j = np.divmod(np.flatnonzero(near), Z2.shape[0])
        i = start + local[i]
        diff = Z1[i] - Z2[j]
        d2[i, j] = np.einsum("ij,ij->i", diff, diff)
    return d2


def _gemm_squared_distances(
    Z1: np.ndarray, Z2: np.ndarray, sq1: np.ndarray, sq2: np.ndarray
) -> np.ndarray:
    """``||z||^2 + ||z'||^2 - 2 z.z'`` clipped at 0, (n1, d), (n2, d) -> (n1, n2)."""
    d2 = Z1 @ Z2.T
    d2 *= -2.0
    d2 += sq1[:, None]
    d2 += sq2[None, :]
    np.maximum(d2, 0.0, out=d2)
    return d2


class SquaredExponentialARD:
    """SE-ARD kernel ``k(x, x') = sf2 exp(-0.5 ||(x - x') / ell||^2)`` (eq. 14).

    Parameters
    ----------
    log_lengthscale : ndarray of shape (d,)
    log_signal_var : float
    """

    def __init__(self, log_lengthscale: np.ndarray, log_signal_var: float):
        self.log_lengthscale = np.asarray(log_lengthscale, dtype=np.float64)
        self.log_signal_var = float(log_signal_var)
        self.lengthscale = np.exp(self.log_lengthscale)
        self.signal_var = float(np.exp(self.log_signal_var))

    def scale(self, X: np.ndarray) -> np.ndarray:
        """Inputs divided by the length scales, ``Z = X / ell``, shape (n, d)."""
        return X / self.lengthscale

    def evaluate_scaled(self, Z1: np.ndarray, Z2: np.ndarray) -> np.ndarray:
        """Kernel matrix from pre-scaled inputs ``Z1`` (n1, d), ``Z2`` (n2, d) -> (n1, n2).

        The bulk uses ``||z - z'||^2 = ||z||^2 + ||z'||^2 - 2 z.z'`` (one GEMM),
        clipped at 0. That formula's absolute error grows with
        ``||z||^2 + ||z'||^2``, which is large at small length scales; the pairs
        where it can change the kernel value by more than about 1e-13 relative
        (:func:`squared_distances`) are recomputed from exact differences.
        """
        d2 = squared_distances(Z1, Z2)
        d2 *= -0.5
        np.exp(d2, out=d2)
        d2 *= self.signal_var
        return d2

    def evaluate(self, X1: np.ndarray, X2: np.ndarray) -> np.ndarray:
        """Kernel matrix ``K[i, j] = k(X1[i], X2[j])``, X1 (n1, d), X2 (n2, d) -> (n1, n2)."""
        return self.evaluate_scaled(self.scale(X1), self.scale(X2))

    def diag(self, X: np.ndarray) -> np.ndarray:
        """``k(x_i, x_i) = sf2`` for every row of X (n, d) -> (n,)."""
        return np.full(X.shape[0], self.signal_var)

    def contract_hyper_gradient(self, E: np.ndarray, X1: np.ndarray, X2: np.ndarray) -> np.ndarray:
        """Contracted hyperparameter derivatives of ``K = k(X1, X2)``.

        Parameters
        ----------
        E : ndarray of shape (n1, n2)
            The elementwise product ``W * K`` of a weight matrix and the kernel.
        X1 : ndarray of shape (n1, d)
        X2 : ndarray of shape (n2, d)

        Returns
        -------
        grad : ndarray of shape (d + 1,)
            ``[sum_ij W_ij dK_ij/dlog ell_k for k < d, sum_ij W_ij dK_ij/dlog sf2]``.
            With ``dK_ij/dlog ell_k = K_ij (z1_ik - z2_jk)^2`` (``z = x / ell``) the
            first part is ``r . z1_k^2 + q . z2_k^2 - 2 z1_k^T E z2_k`` with the row
            sums ``r = E 1`` and column sums ``q = E^T 1``; ``dK/dlog sf2 = K``.
        """
        Z1 = self.scale(X1)
        Z2 = self.scale(X2)
        row = E.sum(axis=1)
        col = E.sum(axis=0)
        cross = np.einsum("ik,ik->k", Z1, E @ Z2)
        g_ell = row @ (Z1 * Z1) + col @ (Z2 * Z2) - 2.0 * cross
        return np.concatenate([g_ell, [row.sum()]])

    def contract_input_gradient(self, E: np.ndarray, X1: np.ndarray, X2: np.ndarray) -> np.ndarray:
        """Gradient of ``sum_ij W_ij K_ij`` with respect to ``X1``.

        Parameters
        ----------
        E : ndarray of shape (n1, n2)
            ``W * K``.
        X1 : ndarray of shape (n1, d)
        X2 : ndarray of shape (n2, d)

        Returns
        -------
        grad : ndarray of shape (n1, d)
            ``dK_ij/dX1_ik = -K_ij (X1_ik - X2_jk) / ell_k^2``, so the gradient is
            ``-(X1 * (E 1) - E X2) / ell^2``.
        """
        return -(X1 * E.sum(axis=1)[:, None] - E @ X2) / self.lengthscale**2
