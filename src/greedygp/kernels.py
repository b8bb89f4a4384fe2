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

Evaluation cost. One GEMM with inner dimension ``d + 2`` returns the profile's
argument ``u = c r^2 + shift`` directly (the norms and constants ride in the
operands, :func:`_affine_squared_distances`): for SE ``u = log sf2 - r^2 / 2`` and
``K = exp(u)`` in place is the only elementwise pass; the Matern profiles run on
row tiles that stay in cache. The close-pair repair keeps the accuracy at small
length scales (:func:`squared_distances`).

A new stationary ARD kernel is a subclass that names itself and gives ``g`` and
``-2 g'`` as functions of ``r^2`` (:meth:`StationaryARD.profile`,
:meth:`StationaryARD.profile_with_derivative`; the generic
:meth:`StationaryARD.values_from_argument` clamps ``r^2`` and scales by ``sf2``),
the largest ``|d log g / d r^2|`` and the ``r^2`` beyond which ``g < 1e-20``. For
the fewest passes it gives instead an ``argument_scale`` and one function of
``u`` for ``(K, K')``, as :class:`Matern32ARD` does with :func:`_matern32_values`
(about twenty lines). To be saved in a model file it also needs a ``file_id``
(docs/model-format.md) and a branch in the C predictor.
"""

from __future__ import annotations

import math
from collections.abc import Callable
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
    qualifies and the cost is the GEMM's alone. The result is clipped at 0.
    """
    d2 = _affine_squared_distances(
        Z1, Z2, 1.0, 0.0, profile_slope=profile_slope, negligible=negligible
    )
    return np.maximum(d2, 0.0, out=d2)


def _affine_squared_distances(
    Z1: np.ndarray,
    Z2: np.ndarray,
    scale: float,
    shift: float,
    *,
    profile_slope: float,
    negligible: float,
) -> np.ndarray:
    """``u = scale ||Z1[i] - Z2[j]||^2 + shift`` for Z1 (n1, d), Z2 (n2, d) -> (n1, n2).

    One GEMM with inner dimension ``d + 2`` on operands that carry the norms and
    the constants, ``[-2 scale Z1, scale ||z1||^2 + shift, 1] [Z2, 1, ||z2||^2]^T``,
    so the kernel's argument leaves the GEMM finished: no elementwise pass to add
    the norms or to scale, and the only pass left is the kernel's own profile
    (``exp`` in place for SE). ``u`` is *not* clipped: where the GEMM's rounding
    makes ``r^2`` slightly negative the error is the same size as anywhere else
    (the rows where it matters are repaired, see :func:`squared_distances`), and
    each profile clamps only where it must (``sqrt`` for the Matern kernels).
    The close-pair repair is that of :func:`squared_distances`; its repaired
    entries are ``scale * r^2 + shift`` from exact differences.
    """
    dtype = np.result_type(Z1, Z2, np.float32)
    eps = float(np.finfo(dtype).eps)
    n1, d = Z1.shape
    n2 = Z2.shape[0]
    if n1 == 0 or n2 == 0:
        return np.full((n1, n2), shift, dtype=dtype)
    sq1 = np.einsum("ij,ij->i", Z1, Z1)
    sq2 = np.einsum("ij,ij->i", Z2, Z2)
    left = np.empty((n1, d + 2), dtype=dtype)
    np.multiply(Z1, -2.0 * scale, out=left[:, :d])  # exact for SE's scale = -1/2
    left[:, d] = scale * sq1 + shift
    left[:, d + 1] = 1.0
    right = np.empty((n2, d + 2), dtype=dtype)
    right[:, :d] = Z2
    right[:, d] = 1.0
    right[:, d + 1] = scale * sq2
    u = left @ right.T
    row_norm = sq1 + sq2.max()  # >= ||z1_i||^2 + ||z2_j||^2 for every j
    repair = profile_slope * (2.0 + math.sqrt(d + 2)) * eps * row_norm > _KERNEL_RTOL_EPS * eps
    if repair.any():
        _repair_close_pairs(u, Z1, Z2, scale, shift, row_norm, repair, negligible, eps)
    return u


def _repair_close_pairs(
    u: np.ndarray,
    Z1: np.ndarray,
    Z2: np.ndarray,
    scale: float,
    shift: float,
    row_norm: np.ndarray,
    repair: np.ndarray,
    negligible: float,
    eps: float,
) -> None:
    """Overwrite ``u`` (n1, n2) with exact ``scale r^2 + shift`` for the close pairs of the
    rows in ``repair`` (n1,) bool, in row blocks so the search reads cached entries.

    The entries the GEMM left ``nan`` count as close: rows of norm ``inf`` (inputs of
    about 1e154 length scales or more, where ``||z||^2`` overflows) always qualify, and
    their exact differences are ``0`` for a point and itself and ``inf`` (a kernel of
    0) for a far pair.
    """
    d = Z1.shape[1]
    threshold = negligible + (d + 4.0) * eps * row_norm  # on r^2, worst-case error
    block = max(1, _REPAIR_BLOCK_ENTRIES // Z2.shape[0])
    for start in range(0, Z1.shape[0], block):
        local = np.flatnonzero(repair[start : start + block])
        if local.size == 0:
            continue
        rows = start + local
        d2 = u[rows]
        d2 -= shift
        d2 /= scale
        # "not >=" rather than "<": a nan (the GEMM's inf - inf at inputs ~1e154 length
        # scales from the origin, even for a point and itself) is repaired too
        near = np.logical_not(d2 >= threshold[rows, None])
        # flat indices: np.nonzero on a 2-D mask is about twice as slow
        i, j = np.divmod(np.flatnonzero(near), Z2.shape[0])
        i = rows[i]
        diff = Z1[i] - Z2[j]
        u[i, j] = scale * np.einsum("ij,ij->i", diff, diff) + shift


#: cap on ``u = s^2`` in the Matern profiles: ``e^-1000`` is 0 in float64 and float32
_MAX_ROOT_ARGUMENT = 1e6


def _root_and_scaled_exp(u: np.ndarray, log_signal_var: float) -> tuple[np.ndarray, np.ndarray]:
    """``s = sqrt(|u|)`` in ``u``'s buffer and ``sf2 exp(-s)`` in one new array.

    ``u = c r^2`` comes from the GEMM; ``|u|`` is the clamp: a ``u`` below 0 by
    rounding gives an ``s`` of the same size as the rounding of a positive one (both
    ``~sqrt(eps ||z||^2)``), and ``abs`` is one cheap pass where ``np.maximum``
    costs twice as much. ``exp(log sf2 - s)`` makes ``sf2`` cost no pass.

    ``u`` is then capped at ``_MAX_ROOT_ARGUMENT`` (``s <= 1000``, where ``e^-s`` is 0
    in either dtype): points ~1e154 length scales apart overflow the distance GEMM to
    ``inf`` (or ``inf - inf = nan``), and the Matern polynomial times ``e^-s`` would be
    ``inf * 0 = nan``; ``fmin`` maps both to the cap, so such entries are exactly 0, as
    the kernel is. Below the cap nothing changes.
    """
    np.abs(u, out=u)
    np.fmin(u, _MAX_ROOT_ARGUMENT, out=u)
    s = np.sqrt(u, out=u)
    e = np.subtract(log_signal_var, s, dtype=s.dtype)
    return s, np.exp(e, out=e)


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
    #: ``c`` of the GEMM's output ``u = c r^2 + argument_shift()`` (:meth:`values_from_argument`)
    argument_scale: ClassVar[float] = 1.0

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

    def argument_shift(self) -> float:
        """The constant the GEMM adds to ``argument_scale * r^2`` (0; SE: ``log sf2``)."""
        return 0.0

    def values_from_argument(
        self, u: np.ndarray, with_derivative: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """``(K, K')`` from ``u = argument_scale * r^2 + argument_shift()``, any shape.

        May overwrite ``u``; ``K'`` is ``None`` unless ``with_derivative`` (and ``K``
        itself when :attr:`derivative_is_kernel`). This generic version (``u = r^2``)
        clamps ``u`` at 0 and applies :meth:`profile_with_derivative` and ``sf2``;
        the kernels below override it with the fewest elementwise passes.
        """
        np.maximum(u, 0.0, out=u)
        if not with_derivative:
            K = self.profile(u)
            K *= self.signal_var
            return K, None
        K, K_prime = self.profile_with_derivative(u)
        K *= self.signal_var
        if K_prime is not K:
            K_prime *= self.signal_var
        return K, K_prime

    def _argument(self, Z1: np.ndarray, Z2: np.ndarray) -> np.ndarray:
        """``u = argument_scale * r^2 + argument_shift()`` [n1, n2] by one GEMM, close pairs
        repaired (:func:`_affine_squared_distances`)."""
        return _affine_squared_distances(
            Z1,
            Z2,
            self.argument_scale,
            self.argument_shift(),
            profile_slope=self.profile_slope,
            negligible=self.negligible_squared_distance,
        )

    def evaluate_scaled(self, Z1: np.ndarray, Z2: np.ndarray) -> np.ndarray:
        """Kernel matrix from pre-scaled inputs ``Z1`` (n1, d), ``Z2`` (n2, d) -> (n1, n2).

        The bulk is one GEMM whose operands carry the norms and the kernel's
        constants (:func:`_affine_squared_distances`), so the GEMM returns the
        profile's argument (``log sf2 - r^2 / 2`` for SE) and the profile runs in
        place (SE: one ``exp``). The formula's absolute error grows with
        ``||z||^2 + ||z'||^2``, which is large at small length scales; the pairs
        where it can change the kernel value by more than about 1e-13 relative
        (:func:`squared_distances`) are recomputed from exact differences.
        """
        return self.values_from_argument(self._argument(Z1, Z2), False)[0]

    def evaluate_scaled_with_derivative(
        self, Z1: np.ndarray, Z2: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(K, K')`` [n1, n2] from scaled inputs, ``K' = -2 sf2 g'(r^2)``.

        For SE the second is the first (the same array, no copy).
        """
        K, K_prime = self.values_from_argument(self._argument(Z1, Z2), True)
        assert K_prime is not None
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
    argument_scale = -0.5

    def argument_shift(self) -> float:
        return self.log_signal_var

    def values_from_argument(
        self, u: np.ndarray, with_derivative: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """``K = exp(u)``, ``u = log sf2 - r^2 / 2``, in place: the only elementwise pass.

        No clamp of ``r^2`` at 0: a GEMM ``r^2`` below 0 by rounding moves ``K``
        above ``sf2`` by no more than the rounding moves any other entry, within the
        accuracy :func:`squared_distances` guarantees.
        """
        K = np.exp(u, out=u)
        return K, (K if with_derivative else None)

    def profile(self, r2: np.ndarray) -> np.ndarray:
        r2 *= -0.5
        np.exp(r2, out=r2)
        return r2

    def profile_with_derivative(self, r2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        g = self.profile(r2)
        return g, g


#: entries per row tile of the Matern profiles (256 KiB of float64): their temporaries
#: stay in cache, which halves the cost of their ~10 elementwise passes at [1000, 8192]
_PROFILE_TILE_ENTRIES = 1 << 15


def _in_row_tiles(
    values, u: np.ndarray, with_derivative: bool, log_signal_var: float
) -> tuple[np.ndarray, np.ndarray | None]:
    """``values(u, with_derivative, log_signal_var)`` applied to row tiles of a 2-D ``u``.

    ``K`` is written into ``u``'s buffer, ``K'`` into one new array; the result is
    the same, bit for bit, as one call on the whole array.
    """
    if u.ndim != 2 or u.size <= _PROFILE_TILE_ENTRIES:
        return values(u, with_derivative, log_signal_var)
    rows_per_tile = max(1, _PROFILE_TILE_ENTRIES // u.shape[1])
    K_prime = np.empty_like(u) if with_derivative else None
    for start in range(0, u.shape[0], rows_per_tile):
        tile = u[start : start + rows_per_tile]
        k, k_prime = values(tile, with_derivative, log_signal_var)
        if k is not tile:
            tile[...] = k
        if K_prime is not None:
            K_prime[start : start + rows_per_tile] = k_prime
    return u, K_prime


def _matern52_values(
    u: np.ndarray, with_derivative: bool, log_signal_var: float
) -> tuple[np.ndarray, np.ndarray | None]:
    """``sf2 (1 + s + s^2/3) e^-s`` and ``5/3 sf2 (1 + s) e^-s`` from ``u = s^2`` (overwritten)."""
    s, e = _root_and_scaled_exp(u, log_signal_var)  # s and sf2 e^-s
    if not with_derivative:
        poly = s + 3.0  # 1 + s + s^2/3 = s (s + 3) / 3 + 1, all terms positive
        poly *= s
        poly *= 1.0 / 3.0
        poly += 1.0
        poly *= e
        return poly, None
    k_prime = s + 1.0
    k_prime *= e  # sf2 (1 + s) e^-s
    s *= s
    s *= e
    s *= 1.0 / 3.0
    s += k_prime  # sf2 (1 + s + s^2/3) e^-s
    k_prime *= 5.0 / 3.0
    return s, k_prime


def _matern32_values(
    u: np.ndarray, with_derivative: bool, log_signal_var: float
) -> tuple[np.ndarray, np.ndarray | None]:
    """``sf2 (1 + s) e^-s`` and ``3 sf2 e^-s`` from ``u = s^2`` (overwritten)."""
    s, e = _root_and_scaled_exp(u, log_signal_var)  # s and sf2 e^-s
    s += 1.0
    s *= e
    if not with_derivative:
        return s, None
    e *= 3.0
    return s, e


class _ClosedFormProfile(StationaryARD):
    """A kernel whose ``(K, K')`` come from one function of ``u = argument_scale r^2``.

    Subclasses set ``_values(u, with_derivative, log_signal_var) -> (K, K' or None)``;
    it runs on row tiles of the kernel matrix (:func:`_in_row_tiles`).
    """

    _values: ClassVar[Callable[..., tuple[np.ndarray, np.ndarray | None]]]

    def values_from_argument(
        self, u: np.ndarray, with_derivative: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        return _in_row_tiles(self._values, u, with_derivative, self.log_signal_var)

    def profile(self, r2: np.ndarray) -> np.ndarray:
        r2 *= self.argument_scale
        return self._values(r2, False, 0.0)[0]

    def profile_with_derivative(self, r2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r2 *= self.argument_scale
        g, g_prime = self._values(r2, True, 0.0)
        assert g_prime is not None
        return g, g_prime


class Matern52ARD(_ClosedFormProfile):
    """Matern-5/2 ARD kernel ``k = sf2 (1 + s + s^2 / 3) exp(-s)``, ``s = sqrt(5) r``.

    ``r = ||(x - x') / ell||``. Twice differentiable, against SE's infinitely
    many: sample paths may bend more sharply, as torques with friction do.
    ``K' = -2 dk/dr^2 = 5/3 sf2 (1 + s) exp(-s)``, ``5/3 sf2`` at ``r = 0``.
    """

    name = "matern52"
    file_id = 2
    profile_slope = 5.0 / 6.0  # |d log g / d r^2| is largest at r = 0
    negligible_squared_distance = 561.0  # (1 + s + s^2/3) e^-s = 1e-20 at s^2 / 5 = 560.7
    argument_scale = 5.0  # u = s^2
    _values = staticmethod(_matern52_values)


class Matern32ARD(_ClosedFormProfile):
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
    argument_scale = 3.0  # u = s^2
    _values = staticmethod(_matern32_values)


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
