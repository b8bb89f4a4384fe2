"""Stationary ARD covariance functions: SE (paper eq. 14), Matern-5/2 and Matern-3/2.

Every kernel here is a function of the scaled squared distance
``r^2 = sum_k ((x_k - x'_k) / ell_k)^2``:

``k(x, x') = sf2 * g(r^2)``, with ``g(0) = 1``,

* SE-ARD (eq. 14): ``g = exp(-r^2 / 2)``;
* Matern-5/2-ARD: ``g = (1 + s + s^2 / 3) exp(-s)``, ``s = sqrt(5) r``;
* Matern-3/2-ARD: ``g = (1 + s) exp(-s)``, ``s = sqrt(3) r``.

Hyperparameters live in log space: ``log_lengthscale`` [d] and ``log_signal_var``.
The likelihood's ``log_noise_var`` is kept beside them in :class:`Hyperparameters`
(with the kernel's name) because every model optimises the three together.

Derivatives. With ``K = k(X1, X2)`` and ``K' = -2 sf2 g'(r^2)`` elementwise,

``dK_ij/dlog ell_k = K'_ij (z1_ik - z2_jk)^2``,  ``dK_ij/dlog sf2 = K_ij``,
``dK_ij/dX1_ik = -K'_ij (X1_ik - X2_jk) / ell_k^2``  (``z = x / ell``).

For SE, ``K' = K``. The kernels offer *contracted* derivatives: for a weight matrix
``W`` of the shape of ``K``, ``sum_ij W_ij dK_ij/dtheta`` for every hyperparameter
(:meth:`StationaryARD.contract_hyper_gradient`) and the gradient of ``sum_ij W_ij K_ij``
with respect to ``X1`` (:meth:`StationaryARD.contract_input_gradient`). Both take
``E = W * K`` and ``E' = W * K'`` and reduce to GEMMs with the inputs, so the models
never build a derivative matrix per hyperparameter; for SE ``E' = E`` and nothing extra
is computed. ``K'`` is finite at ``r = 0`` for all three kernels (Matern-5/2:
``K' = 5/3 sf2 (1 + s) exp(-s)``, Matern-3/2: ``K' = 3 sf2 exp(-s)``), so no
``dk/dr / r`` is ever formed.

A new stationary ARD kernel is a subclass that names itself and gives ``g`` and
``-2 g'`` as functions of ``r^2`` (:meth:`StationaryARD.profile`,
:meth:`StationaryARD.profile_with_derivative`), the largest ``|d log g / d r^2|``
and the ``r^2`` beyond which ``g < 1e-20``; :class:`Matern32ARD` is the example
(about fifteen lines). To be saved in a model file it also needs a ``file_id``
(docs/model-format.md) and a branch in the C predictor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

__all__ = [
    "KERNELS",
    "Hyperparameters",
    "Matern32ARD",
    "Matern52ARD",
    "SquaredExponentialARD",
    "StationaryARD",
    "kernel_class",
    "kernel_from_file_id",
    "squared_distances",
]


@dataclass(frozen=True)
class Hyperparameters:
    """Kernel and Gaussian-noise hyperparameters, in log space, with the kernel's name.

    Attributes
    ----------
    log_lengthscale : ndarray of shape (d,)
        ``log ell_k``.
    log_signal_var : float
        ``log sf2``.
    log_noise_var : float
        ``log sn2``.
    kernel_name : str
        A key of :data:`KERNELS`: ``"se"`` (default), ``"matern52"`` or ``"matern32"``.
    """

    log_lengthscale: np.ndarray
    log_signal_var: float
    log_noise_var: float
    kernel_name: str = "se"

    def __post_init__(self) -> None:
        kernel_class(self.kernel_name)  # raises ValueError for an unknown name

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
    def from_vector(cls, theta: np.ndarray, kernel_name: str = "se") -> Hyperparameters:
        """Inverse of :meth:`to_vector`; ``theta`` has shape (d + 2,)."""
        theta = np.asarray(theta, dtype=np.float64)
        return cls(theta[:-2].copy(), float(theta[-2]), float(theta[-1]), kernel_name)

    def with_vector(self, theta: np.ndarray) -> Hyperparameters:
        """The same kernel at ``theta`` (d + 2,): ``from_vector(theta, self.kernel_name)``."""
        return Hyperparameters.from_vector(theta, self.kernel_name)

    @classmethod
    def from_values(
        cls,
        lengthscale: np.ndarray | float,
        signal_var: float,
        noise_var: float,
        n_features: int,
        kernel_name: str = "se",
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
        return cls(np.log(ell), float(np.log(signal_var)), float(np.log(noise_var)), kernel_name)

    def kernel(self) -> StationaryARD:
        """The covariance function named by :attr:`kernel_name` at these values."""
        return kernel_class(self.kernel_name)(self.log_lengthscale, self.log_signal_var)


# Squared distances beyond which exp(-d2 / 2) < 1e-20 (SE): a kernel value that small
# cannot matter beside sf2, so its exact distance is not needed.
_NEGLIGIBLE_SQUARED_DISTANCE = 2.0 * 20.0 * math.log(10.0)
# Relative kernel accuracy the repair aims at, in units of the dtype's eps
# (450 eps = 1e-13 in float64, a tenth of the C library's 1e-12 agreement).
_KERNEL_RTOL_EPS = 450.0
# Entries per row block (2 MiB of float64) when close pairs are repaired.
_REPAIR_BLOCK_ENTRIES = 1 << 18


def squared_distances(
    Z1: np.ndarray,
    Z2: np.ndarray,
    *,
    profile_slope: float = 0.5,
    negligible: float = _NEGLIGIBLE_SQUARED_DISTANCE,
) -> np.ndarray:
    """``D[i, j] = ||Z1[i] - Z2[j]||^2`` for Z1 (n1, d), Z2 (n2, d) -> (n1, n2).

    One GEMM for the bulk; then, for the pairs where the GEMM formula can be
    inaccurate where it matters, exact differences. The GEMM result's error is
    bounded by ``c eps (||z1||^2 + ||z2||^2)`` (``c = d + 4`` for the worst
    case, ``c = 2 + sqrt(d)`` for the typical, random-walk rounding). A row is
    repaired when its typical error could change the kernel ``g(D)`` by more than
    ``450 eps`` relative (1e-13 in float64), ``profile_slope`` being the largest
    ``|d log g / dD|`` (1/2 for SE's ``exp(-D / 2)``); within such a row, the pairs
    repaired are those whose true distance can be below ``negligible`` (where
    ``g < 1e-20``; :data:`_NEGLIGIBLE_SQUARED_DISTANCE` for SE) given the
    worst-case error. At the usual length scales (``||z||^2`` of order d) no row
    qualifies and the cost is the GEMM's alone.
    """
    eps = float(np.finfo(np.result_type(Z1, Z2, np.float32)).eps)
    d = Z1.shape[1]
    sq1 = np.einsum("ij,ij->i", Z1, Z1)
    sq2 = np.einsum("ij,ij->i", Z2, Z2)
    if sq1.size == 0 or sq2.size == 0:
        return np.zeros((Z1.shape[0], Z2.shape[0]), dtype=np.result_type(Z1, Z2))
    row_norm = sq1 + sq2.max()  # >= ||z1_i||^2 + ||z2_j||^2 for every j
    repair = profile_slope * (2.0 + math.sqrt(d)) * eps * row_norm > _KERNEL_RTOL_EPS * eps
    if not repair.any():
        return _gemm_squared_distances(Z1, Z2, sq1, sq2)
    # row blocks, so that finding the close pairs reads a block still in cache
    d2 = np.empty((Z1.shape[0], Z2.shape[0]), dtype=np.result_type(Z1, Z2))
    threshold = negligible + (d + 4.0) * eps * row_norm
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


def _scaled_root(r2: np.ndarray, c: float) -> np.ndarray:
    """``s = sqrt(c r^2)``, in ``r2``'s buffer."""
    s = np.multiply(r2, c, out=r2)
    return np.sqrt(s, out=s)


def _exp_minus(s: np.ndarray) -> np.ndarray:
    """``exp(-s)`` in one new array."""
    e = np.negative(s)
    return np.exp(e, out=e)


class StationaryARD:
    """A stationary ARD kernel ``k(x, x') = sf2 g(||(x - x') / ell||^2)``, ``g(0) = 1``.

    Subclasses set :attr:`name`, :attr:`file_id`, :attr:`profile_slope`,
    :attr:`negligible_squared_distance` and implement :meth:`profile` and
    :meth:`profile_with_derivative`; everything else (scaling, evaluation, the
    contracted derivatives) is shared.

    Parameters
    ----------
    log_lengthscale : ndarray of shape (d,)
    log_signal_var : float
    """

    #: the ``kernel=`` string of the estimators and :attr:`Hyperparameters.kernel_name`
    name: ClassVar[str]
    #: the model file's ``kernel`` field (docs/model-format.md)
    file_id: ClassVar[int]
    #: ``max |d log g / d r^2|``, used by :func:`squared_distances` to decide what to repair
    profile_slope: ClassVar[float]
    #: ``r^2`` beyond which ``g(r^2) < 1e-20``
    negligible_squared_distance: ClassVar[float]
    #: ``K' = K`` (SE): the derivative weights are the value weights, nothing extra to compute
    derivative_is_kernel: ClassVar[bool] = False

    def __init__(self, log_lengthscale: np.ndarray, log_signal_var: float):
        self.log_lengthscale = np.asarray(log_lengthscale, dtype=np.float64)
        self.log_signal_var = float(log_signal_var)
        self.lengthscale = np.exp(self.log_lengthscale)
        self.signal_var = float(np.exp(self.log_signal_var))

    def profile(self, r2: np.ndarray) -> np.ndarray:
        """``g(r^2)`` elementwise; may overwrite and return ``r2`` (any shape, float dtype)."""
        raise NotImplementedError

    def profile_with_derivative(self, r2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(g(r^2), -2 g'(r^2))`` elementwise; may overwrite ``r2``.

        When :attr:`derivative_is_kernel` the two are the same array.
        """
        raise NotImplementedError

    def scale(self, X: np.ndarray) -> np.ndarray:
        """Inputs divided by the length scales, ``Z = X / ell``, shape (n, d)."""
        return X / self.lengthscale

    def squared_distances(self, Z1: np.ndarray, Z2: np.ndarray) -> np.ndarray:
        """``r^2`` [n1, n2] between scaled inputs Z1 (n1, d) and Z2 (n2, d), see
        :func:`squared_distances` (accurate where this kernel's value needs it)."""
        return squared_distances(
            Z1,
            Z2,
            profile_slope=self.profile_slope,
            negligible=self.negligible_squared_distance,
        )

    def evaluate_scaled(self, Z1: np.ndarray, Z2: np.ndarray) -> np.ndarray:
        """Kernel matrix from pre-scaled inputs ``Z1`` (n1, d), ``Z2`` (n2, d) -> (n1, n2).

        The bulk uses ``||z - z'||^2 = ||z||^2 + ||z'||^2 - 2 z.z'`` (one GEMM),
        clipped at 0. That formula's absolute error grows with
        ``||z||^2 + ||z'||^2``, which is large at small length scales; the pairs
        where it can change the kernel value by more than about 1e-13 relative
        (:func:`squared_distances`) are recomputed from exact differences.
        """
        K = self.profile(self.squared_distances(Z1, Z2))
        K *= self.signal_var
        return K

    def evaluate_scaled_with_derivative(
        self, Z1: np.ndarray, Z2: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(K, K')`` [n1, n2] from scaled inputs, ``K' = -2 sf2 g'(r^2)``.

        For SE the second is the first (the same array, no copy).
        """
        K, K_prime = self.profile_with_derivative(self.squared_distances(Z1, Z2))
        K *= self.signal_var
        if K_prime is not K:
            K_prime *= self.signal_var
        return K, K_prime

    def evaluate(self, X1: np.ndarray, X2: np.ndarray) -> np.ndarray:
        """Kernel matrix ``K[i, j] = k(X1[i], X2[j])``, X1 (n1, d), X2 (n2, d) -> (n1, n2)."""
        return self.evaluate_scaled(self.scale(X1), self.scale(X2))

    def evaluate_with_derivative(
        self, X1: np.ndarray, X2: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(K, K')`` [n1, n2] for X1 (n1, d), X2 (n2, d); see
        :meth:`evaluate_scaled_with_derivative`."""
        return self.evaluate_scaled_with_derivative(self.scale(X1), self.scale(X2))

    def diag(self, X: np.ndarray) -> np.ndarray:
        """``k(x_i, x_i) = sf2`` for every row of X (n, d) -> (n,)."""
        return np.full(X.shape[0], self.signal_var)

    def weighted(
        self, W: np.ndarray, K: np.ndarray, K_prime: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(E, E') = (W * K, W * K')``, all (n1, n2); for SE one product, returned twice."""
        E = W * K
        return E, (E if K_prime is K else W * K_prime)

    def contract_hyper_gradient(
        self,
        E: np.ndarray,
        X1: np.ndarray,
        X2: np.ndarray,
        E_prime: np.ndarray | None = None,
    ) -> np.ndarray:
        """Contracted hyperparameter derivatives of ``K = k(X1, X2)``.

        Parameters
        ----------
        E : ndarray of shape (n1, n2)
            The elementwise product ``W * K`` of a weight matrix and the kernel.
        X1 : ndarray of shape (n1, d)
        X2 : ndarray of shape (n2, d)
        E_prime : ndarray of shape (n1, n2) or None
            ``W * K'`` (:meth:`weighted`); ``None`` means ``E`` and is allowed only
            when :attr:`derivative_is_kernel` (SE).

        Returns
        -------
        grad : ndarray of shape (d + 1,)
            ``[sum_ij W_ij dK_ij/dlog ell_k for k < d, sum_ij W_ij dK_ij/dlog sf2]``.
            With ``dK_ij/dlog ell_k = K'_ij (z1_ik - z2_jk)^2`` (``z = x / ell``) the
            first part is ``r . z1_k^2 + q . z2_k^2 - 2 z1_k^T E' z2_k`` with the row
            sums ``r = E' 1`` and column sums ``q = E'^T 1``; ``dK/dlog sf2 = K``,
            so the last entry is ``sum_ij E_ij``.
        """
        E_prime = self._derivative_weights(E, E_prime)
        Z1 = self.scale(X1)
        Z2 = self.scale(X2)
        row = E_prime.sum(axis=1)
        col = E_prime.sum(axis=0)
        cross = np.einsum("ik,ik->k", Z1, E_prime @ Z2)
        g_ell = row @ (Z1 * Z1) + col @ (Z2 * Z2) - 2.0 * cross
        g_sf2 = row.sum() if E_prime is E else E.sum()
        return np.concatenate([g_ell, [g_sf2]])

    def contract_input_gradient(
        self, E_prime: np.ndarray, X1: np.ndarray, X2: np.ndarray
    ) -> np.ndarray:
        """Gradient of ``sum_ij W_ij K_ij`` with respect to ``X1``.

        Parameters
        ----------
        E_prime : ndarray of shape (n1, n2)
            ``W * K'`` (for SE, ``W * K``).
        X1 : ndarray of shape (n1, d)
        X2 : ndarray of shape (n2, d)

        Returns
        -------
        grad : ndarray of shape (n1, d)
            ``dK_ij/dX1_ik = -K'_ij (X1_ik - X2_jk) / ell_k^2``, so the gradient is
            ``-(X1 * (E' 1) - E' X2) / ell^2``.
        """
        return -(X1 * E_prime.sum(axis=1)[:, None] - E_prime @ X2) / self.lengthscale**2

    def _derivative_weights(self, E: np.ndarray, E_prime: np.ndarray | None) -> np.ndarray:
        if E_prime is not None:
            return E_prime
        if not self.derivative_is_kernel:
            raise ValueError(
                f"the {self.name!r} kernel's derivative weights W * K' differ from W * K: "
                "pass E_prime (see StationaryARD.weighted)"
            )
        return E


class SquaredExponentialARD(StationaryARD):
    """SE-ARD kernel ``k(x, x') = sf2 exp(-0.5 ||(x - x') / ell||^2)`` (eq. 14); ``K' = K``."""

    name = "se"
    file_id = 1
    profile_slope = 0.5
    negligible_squared_distance = _NEGLIGIBLE_SQUARED_DISTANCE
    derivative_is_kernel = True

    def profile(self, r2: np.ndarray) -> np.ndarray:
        r2 *= -0.5
        np.exp(r2, out=r2)
        return r2

    def profile_with_derivative(self, r2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        g = self.profile(r2)
        return g, g


class Matern52ARD(StationaryARD):
    """Matern-5/2 ARD kernel ``k = sf2 (1 + s + s^2 / 3) exp(-s)``, ``s = sqrt(5) r``.

    ``r = ||(x - x') / ell||``. Twice differentiable, against SE's infinitely
    many: sample paths may bend more sharply, as torques with friction do.
    ``K' = -2 dk/dr^2 = 5/3 sf2 (1 + s) exp(-s)``, ``5/3 sf2`` at ``r = 0``.
    """

    name = "matern52"
    file_id = 2
    profile_slope = 5.0 / 6.0  # |d log g / d r^2| is largest at r = 0
    negligible_squared_distance = 561.0  # (1 + s + s^2/3) e^-s = 1e-20 at s^2 / 5 = 560.7

    def profile(self, r2: np.ndarray) -> np.ndarray:
        s = _scaled_root(r2, 5.0)
        e = _exp_minus(s)
        # 1 + s + s^2/3 = (s + 3/2)^2 / 3 + 1/4 (all terms positive), in place
        s += 1.5
        s *= s
        s *= 1.0 / 3.0
        s += 0.25
        s *= e
        return s

    def profile_with_derivative(self, r2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = _scaled_root(r2, 5.0)
        e = _exp_minus(s)
        k_prime = s + 1.0
        k_prime *= e
        k_prime *= 5.0 / 3.0
        s += 1.5
        s *= s
        s *= 1.0 / 3.0
        s += 0.25
        s *= e
        return s, k_prime


class Matern32ARD(StationaryARD):
    """Matern-3/2 ARD kernel ``k = sf2 (1 + s) exp(-s)``, ``s = sqrt(3) r``.

    Once differentiable. ``K' = -2 dk/dr^2 = 3 sf2 exp(-s)``, ``3 sf2`` at ``r = 0``,
    where it has a kink: the rounding of a GEMM distance ``r^2 ~ eps ||z||^2`` between
    equal points moves ``K'`` by about ``sqrt(eps)`` relative (the kernel value by
    ``eps``), which a gradient does not notice.
    """

    name = "matern32"
    file_id = 3
    profile_slope = 1.5  # |d log g / d r^2| = 3 / (2 (1 + s)), largest at r = 0
    negligible_squared_distance = 833.0  # (1 + s) e^-s = 1e-20 at s^2 / 3 = 832.8

    def profile(self, r2: np.ndarray) -> np.ndarray:
        return self.profile_with_derivative(r2)[0]

    def profile_with_derivative(self, r2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = _scaled_root(r2, 3.0)
        e = _exp_minus(s)
        s += 1.0
        s *= e
        e *= 3.0
        return s, e


#: ``kernel=`` name -> class, for the estimators, :class:`Hyperparameters` and the model file
KERNELS: dict[str, type[StationaryARD]] = {
    cls.name: cls for cls in (SquaredExponentialARD, Matern52ARD, Matern32ARD)
}


def kernel_class(name: str) -> type[StationaryARD]:
    """The kernel class called ``name`` (a key of :data:`KERNELS`); ``ValueError`` otherwise."""
    try:
        return KERNELS[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown kernel {name!r}; use one of {', '.join(map(repr, KERNELS))}"
        ) from None


def kernel_from_file_id(file_id: int) -> type[StationaryARD]:
    """The kernel class whose model-file id is ``file_id``; ``ValueError`` otherwise."""
    for cls in KERNELS.values():
        if cls.file_id == file_id:
            return cls
    raise ValueError(f"unknown kernel id {file_id}")
