"""Shared-kernel multi-output DTC: one active set and one set of length scales for k outputs.

Beyond the paper (issue 11, item 5). The ``k`` outputs (e.g. the 7 joint torques of
an arm, which share their inputs) are modelled as independent GPs that share the
correlation function: output ``j`` has the kernel ``K_j = sf2_j R`` with ``R`` the
unit-variance correlation kernel (shared length scales ``ell``) and its own noise
``sn2_j``. All outputs use the same active set ``I``.

The algebra that makes one fit cost about one output's
-------------------------------------------------------

With ``L = chol(R_I)`` [m, m] and ``V = L^-1 R_{I,.}`` [m, n] (shared by every
output), output ``j``'s DTC quantities (DESIGN §1, ``K = sf2_j R``) are

* ``L_j = sqrt(sf2_j) L``, ``V_j = sqrt(sf2_j) V``;
* ``M_j = sn2_j I + V_j V_j^T = sf2_j A_j`` with ``A_j = rho_j I + S``,
  ``rho_j = sn2_j / sf2_j`` and ``S = V V^T`` [m, m];
* the posterior mean at the training rows ``c_j = V^T A_j^-1 V y_j`` and the
  prediction vector ``a_j = L^-T A_j^-1 V y_j / sf2_j`` (eq. 5, 6).

Only the ratio ``rho_j`` differs between outputs. One eigendecomposition
``S = U diag(lam) U^T`` (``m^3``, shared) gives every output's inverse,
``A_j^-1 = U diag(1 / (rho_j + lam)) U^T``; ``rho_j > 0``, so eigenvalues at or near 0
(active points that explain each other well) are harmless, and the tiny negative
ones that rounding can give are clipped to 0, a change of ``eps ||S||``.

Negative log marginal likelihood (eq. 4 / corrected eq. 11) of output ``j``, with
``q_j = U^T V y_j`` [m] and ``t_j = sn2_j + sf2_j lam`` [m]::

    NLL_j = (n - m)/2 log sn2_j + 1/2 sum_i log t_ji + y_j^T y_j / (2 sn2_j)
            - sf2_j / (2 sn2_j) sum_i q_ji^2 / t_ji + n/2 log 2 pi

(``log |sn2 I + V_j^T V_j| = (n - m) log sn2 + log |sn2 I + sf2 S|``). ``lam`` and
``q`` do not depend on ``sf2_j``, ``sn2_j``, so their derivatives are closed forms::

    dNLL_j/dlog sf2_j = 1/2 sum sf2 lam / t - sf2/2 sum q^2 / t^2
    dNLL_j/dlog sn2_j = (n - m)/2 + sn2/2 sum 1/t - y^T y / (2 sn2)
                        + sf2 / (2 sn2) sum q^2 / t + sf2/2 sum q^2 / t^2

The shared length scales enter through ``R``. With ``dK_j = sf2_j dR``, the single
output gradient ``<W_mn, dK_{I,.}> - 1/2 <W_mm, dK_I>`` (:func:`greedygp.dtc.
negative_log_likelihood`) summed over outputs is ``<W, dR_{I,.}> - 1/2 <W_I, dR_I>``
with the sums of the per-output weights times ``sf2_j``. In terms of
``H = L^-T U`` [m, m] and ``â_j = sf2_j a_j = H diag(sf2_j / t_j) q_j``:

* ``W = C R_{I,.} - Â Alpha^T``, ``C = H diag(sum_j sf2_j / t_j) H^T`` and
  ``Alpha[:, j] = (y_j - R_{.,I} â_j) / sn2_j`` [n, k];
* ``W_I = H diag(sum_j sf2_j lam / t_j) H^T - Â diag(1 / sf2) Â^T``
  (from ``k R_I^-1 - sum_j rho_j L^-T A_j^-1 L^-1 - sum_j â_j â_j^T / sf2_j`` and
  ``H H^T = R_I^-1``, written without the cancellation).

So one evaluation of the summed NLL and its ``d + 2k`` derivatives streams the rows
twice, like a single output: pass 1 forms ``V_c = L^-1 R_c``, ``S += V_c V_c^T`` and
``V Y`` (one GEMM for all outputs); pass 2 forms ``C R_c`` (one GEMM) and contracts it
with the kernel's derivatives. The ``k`` outputs add ``O(n m k + m^2 k)`` to
``4 n m^2 + m^3``.

Growing the active set
----------------------

:class:`SharedDTCState` keeps ``L``, ``V``, ``p`` for ``R`` (shared) and per output
the factor ``F_j = chol(A_j)`` and ``b_j = F_j^-1 V y_j``, updated per block as in
DESIGN §2 (steps 3-5 per output on ``m x B`` matrices; ``V V_J^T`` and ``V_J Y``
shared). The posterior means of all outputs move by one ``[n, m] x [m, k]`` product,
``c += V_J^T G - V^T (Q G)``, which reads ``V`` once for all ``k`` outputs. The
criterion is the maximum error across outputs: point ``i``'s score is
``max_j |y_ij - c_ij|`` on the standardised targets (every target has unit
variance, so the residuals are comparable).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ._blocks import row_shards, shard_chunks
from ._linalg import (
    jittered_cholesky,
    pivoted_block_cholesky,
    solve_lower,
    solve_upper_from_lower,
    tolerances,
)
from ._optimize import (
    LOG_2PI,
    LOG_LENGTHSCALE_BOUNDS,
    LOG_NOISE_VAR_BOUNDS,
    LOG_SIGNAL_VAR_BOUNDS,
    OptimizerRecord,
    minimize_lbfgsb,
)
from ._parallel import ThreadPlan, map_shards, sum_in_order
from .criteria import _nan_last, choose_diverse_block, top_ranked
from .em import BLAS3_BATCH, REBUILD_BLOCK, Progress
from .kernels import Hyperparameters
from .predictor import OutputPredictor

__all__ = [
    "SHARED_CRITERIA",
    "SharedFitResult",
    "SharedHyperparameters",
    "SharedDTCState",
    "SharedPredictor",
    "fit_shared",
    "negative_log_likelihood",
    "select_block",
    "shared_section_arrays",
]

#: criteria that the shared model can use (ME across outputs, and the label-free ones)
SHARED_CRITERIA = ("me", "random", "variance")


@dataclass(frozen=True)
class SharedHyperparameters:
    """Shared length scales, per-output signal and noise variances, in log space.

    Attributes
    ----------
    log_lengthscale : ndarray of shape (d,)
    log_signal_var : ndarray of shape (k,)
    log_noise_var : ndarray of shape (k,)
    kernel_name : str
        The stationary kernel (:func:`greedygp.kernels.kernel_class`).
    """

    log_lengthscale: np.ndarray
    log_signal_var: np.ndarray
    log_noise_var: np.ndarray
    kernel_name: str = "se"

    @property
    def n_outputs(self) -> int:
        return int(np.asarray(self.log_signal_var).size)

    @property
    def signal_var(self) -> np.ndarray:
        """``sf2`` [k]."""
        return np.exp(np.asarray(self.log_signal_var, dtype=np.float64))

    @property
    def noise_var(self) -> np.ndarray:
        """``sn2`` [k]."""
        return np.exp(np.asarray(self.log_noise_var, dtype=np.float64))

    def to_vector(self) -> np.ndarray:
        """``theta = [log ell (d), log sf2 (k), log sn2 (k)]``, shape (d + 2k,)."""
        return np.concatenate(
            [self.log_lengthscale, self.log_signal_var, self.log_noise_var]
        ).astype(np.float64)

    def with_vector(self, theta: np.ndarray) -> SharedHyperparameters:
        """The same kernel and ``k`` at ``theta`` of shape (d + 2k,)."""
        theta = np.asarray(theta, dtype=np.float64)
        k = self.n_outputs
        d = theta.size - 2 * k
        return SharedHyperparameters(
            theta[:d].copy(), theta[d : d + k].copy(), theta[d + k :].copy(), self.kernel_name
        )

    def output(self, j: int) -> Hyperparameters:
        """Output ``j``'s own hyperparameters (``ell``, ``sf2_j``, ``sn2_j``)."""
        return Hyperparameters(
            np.asarray(self.log_lengthscale, dtype=np.float64).copy(),
            float(self.log_signal_var[j]),
            float(self.log_noise_var[j]),
            self.kernel_name,
        )

    def correlation(self) -> Hyperparameters:
        """The unit-variance correlation kernel ``R`` (``sf2 = 1``) as Hyperparameters."""
        return Hyperparameters(
            np.asarray(self.log_lengthscale, dtype=np.float64).copy(), 0.0, 0.0, self.kernel_name
        )

    @classmethod
    def from_outputs(cls, outputs: list[Hyperparameters]) -> SharedHyperparameters:
        """Length scales averaged in log space over ``outputs``; their own sf2 and sn2."""
        if not outputs:
            raise ValueError("at least one output is needed")
        return cls(
            np.mean([h.log_lengthscale for h in outputs], axis=0),
            np.array([h.log_signal_var for h in outputs]),
            np.array([h.log_noise_var for h in outputs]),
            outputs[0].kernel_name,
        )


def bounds(n_features: int, n_outputs: int) -> list[tuple[float, float]]:
    """L-BFGS-B bounds for ``[log ell (d), log sf2 (k), log sn2 (k)]`` (:mod:`._optimize`)."""
    return (
        [LOG_LENGTHSCALE_BOUNDS] * n_features
        + [LOG_SIGNAL_VAR_BOUNDS] * n_outputs
        + [LOG_NOISE_VAR_BOUNDS] * n_outputs
    )


@dataclass
class SharedPredictor:
    """The shared factorisation for the mean and variance of every output (standardised).

    For a standardised input ``x`` with correlations ``r = R(X_I, x)`` [m] and
    ``z = G r`` [m], ``G = U^T L^-1``:

    * ``mean_j = r . mean_weights[:, j]`` (``mean_weights[:, j] = sf2_j a_j``);
    * ``var_j = sf2_j - sum_i z_i^2 var_weights[i, j]`` (latent), with
      ``var_weights[i, j] = sf2_j^2 lam_i / (sn2_j + sf2_j lam_i)``.

    The variance follows from eq. 6 with ``L_j^-1 k_* = sqrt(sf2_j) L^-1 r`` and
    ``M_j^-1 = U diag(1 / (sn2_j + sf2_j lam)) U^T``: ``sf2_j - sf2_j ||L^-1 r||^2 +
    sn2_j sf2_j sum_i z_i^2 / t_ji``, and ``||L^-1 r|| = ||z||`` because ``U`` is
    orthogonal. One ``m x m`` matrix-vector product serves every output; each output
    then costs ``O(m)``.

    Attributes
    ----------
    hyperparameters : SharedHyperparameters
    active_inputs : ndarray of shape (m, d)
    mean_weights : ndarray of shape (m, k)
    transform : ndarray of shape (m, m)
        ``G = U^T L^-1``.
    var_weights : ndarray of shape (m, k)
    """

    hyperparameters: SharedHyperparameters
    active_inputs: np.ndarray
    mean_weights: np.ndarray
    transform: np.ndarray
    var_weights: np.ndarray

    def predict(
        self, X: np.ndarray, *, return_var: bool = False, chunk_size: int = 4096
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Means [n, k] and latent variances [n, k] (or None) for standardised ``X`` (n, d)."""
        kernel = self.hyperparameters.correlation().kernel()
        Z_I = kernel.scale(self.active_inputs)
        k = self.mean_weights.shape[1]
        mean = np.empty((X.shape[0], k))
        var = np.empty((X.shape[0], k)) if return_var else None
        sf2 = self.hyperparameters.signal_var
        for start in range(0, X.shape[0], chunk_size):
            rows = slice(start, start + chunk_size)
            R = kernel.evaluate_scaled(kernel.scale(X[rows]), Z_I)  # [chunk, m]
            mean[rows] = R @ self.mean_weights
            if var is not None:
                z = R @ self.transform.T
                var[rows] = np.maximum(sf2[None, :] - (z * z) @ self.var_weights, 0.0)
        return mean, var


class SharedDTCState:
    """The DTC posteriors of ``k`` outputs with one growing active set, updated in place.

    Parameters
    ----------
    X : ndarray of shape (n, d)
        Standardised inputs.
    Y : ndarray of shape (n, k)
        Standardised targets.
    hyperparameters : SharedHyperparameters
    capacity : int
        Largest active-set size (``V`` is allocated once as ``[capacity, n]``).
    """

    def __init__(
        self,
        X: np.ndarray,
        Y: np.ndarray,
        hyperparameters: SharedHyperparameters,
        capacity: int,
    ):
        if Y.ndim != 2 or Y.shape[0] != X.shape[0]:
            raise ValueError(f"Y must have shape ({X.shape[0]}, k), got {Y.shape}")
        if hyperparameters.n_outputs != Y.shape[1]:
            raise ValueError(
                f"{hyperparameters.n_outputs} outputs' hyperparameters for {Y.shape[1]} targets"
            )
        n, k = Y.shape
        capacity = int(min(max(capacity, 0), n))
        self.X = X
        self.Y = np.ascontiguousarray(Y, dtype=np.float64)
        self.capacity = capacity
        self.tol = tolerances(np.float64)
        self.L = np.zeros((capacity, capacity))
        self.V = np.empty((capacity, n))
        self.S = np.zeros((capacity, capacity))  # V V^T, kept for the final eigensolve
        self.VY = np.zeros((capacity, k))
        self.F = np.zeros((k, capacity, capacity))
        self.b = np.zeros((capacity, k))
        self.c = np.zeros((n, k))
        self.p = np.empty(n)
        self.active = np.empty(capacity, dtype=np.intp)
        self.available = np.ones(n, dtype=bool)
        self.yty = np.einsum("ij,ij->j", self.Y, self.Y)
        self.reset(hyperparameters)

    def reset(self, hyperparameters: SharedHyperparameters) -> None:
        """Empty the active set and switch to ``hyperparameters``, reusing all buffers."""
        self.hyperparameters = hyperparameters
        self.kernel = hyperparameters.correlation().kernel()
        self.rho = hyperparameters.noise_var / hyperparameters.signal_var  # [k]
        self.Z = self.kernel.scale(np.asarray(self.X, dtype=np.float64))
        self.m = 0
        for array in (self.L, self.S, self.VY, self.F, self.b, self.c):
            array[:] = 0.0
        self.p[:] = self.kernel.diag(self.X)
        self.available[:] = True

    @property
    def n(self) -> int:
        return int(self.X.shape[0])

    @property
    def n_outputs(self) -> int:
        return int(self.Y.shape[1])

    @property
    def active_set(self) -> np.ndarray:
        """``I`` [m], in insertion order."""
        return self.active[: self.m]

    @property
    def residual(self) -> np.ndarray:
        """``Y - C`` [n, k]."""
        return self.Y - self.c

    @property
    def variance_threshold(self) -> float:
        """Conditional correlation variance below which a point is a duplicate."""
        return self.tol.variance

    def candidate_mask(self) -> np.ndarray:
        """Points that may be inserted [n] bool."""
        return self.available & (self.p > self.variance_threshold)

    def conditional_block(self, candidates: np.ndarray) -> np.ndarray:
        """``R_JJ - V[:, J]^T V[:, J]`` [B, B] (used by :func:`choose_diverse_block`)."""
        VJ = self.V[: self.m, candidates]
        Z = self.Z[candidates]
        return self.kernel.evaluate_scaled(Z, Z) - VJ.T @ VJ

    def _pivoted_block(self, candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        keep, L_JJ = pivoted_block_cholesky(
            self.conditional_block(candidates), self.variance_threshold
        )
        dropped = candidates[np.setdiff1d(np.arange(candidates.size), keep)]
        self.available[dropped] = False
        return candidates[keep], L_JJ

    def _new_v_rows(self, J: np.ndarray, L_JJ: np.ndarray) -> np.ndarray:
        """``V_J = L_JJ^-1 (R_{J,.} - L_JI V)`` [B, n]; appends ``L``, ``V``, ``p``, ``I``."""
        m, B = self.m, J.size
        V_I = self.V[:m]
        L_JI = V_I[:, J].T.copy()
        V_J = self.kernel.evaluate_scaled(self.Z[J], self.Z)
        if m:
            V_J -= L_JI @ V_I
        V_J = solve_lower(L_JJ, V_J)
        end = m + B
        self.L[m:end, :m] = L_JI
        self.L[m:end, m:end] = L_JJ
        self.V[m:end] = V_J
        self.p -= np.einsum("ij,ij->j", V_J, V_J)
        self.p[J] = 0.0
        self.active[m:end] = J
        self.available[J] = False
        return self.V[m:end]

    def insert(self, candidates: np.ndarray) -> np.ndarray:
        """Insert a block ``J`` (DESIGN §2) into every output's posterior at once.

        Parameters
        ----------
        candidates : ndarray of int, shape (B,)
            Available training rows, highest priority first; near-duplicates are
            dropped (and marked unavailable) as in :meth:`greedygp.dtc.DTCState.insert`.

        Returns
        -------
        accepted : ndarray of int, shape (B',)
        """
        candidates = np.asarray(candidates, dtype=np.intp).ravel()
        if candidates.size == 0:
            return candidates
        if not np.all(self.available[candidates]):
            raise ValueError("insert() was given a point that is active or unavailable")
        if np.unique(candidates).size != candidates.size:
            raise ValueError("insert() was given the same point twice")
        candidates = candidates[: self.capacity - self.m]
        J, L_JJ = self._pivoted_block(candidates)
        if J.size == 0:
            return J
        m, B, k = self.m, J.size, self.n_outputs
        end = m + B
        V_I = self.V[:m]
        V_J = self._new_v_rows(J, L_JJ)
        VVJ = V_I @ V_J.T if m else np.zeros((0, B))  # [m, B], shared by every output
        VJVJ = V_J @ V_J.T
        VJY = V_J @ self.Y  # [B, k]
        G = np.empty((B, k))
        QG = np.empty((m, k))
        for j in range(k):
            F = self.F[j, :m, :m]
            P = solve_lower(F, VVJ) if m else VVJ
            F_JJ, _ = jittered_cholesky(self.rho[j] * np.eye(B) + VJVJ - P.T @ P)
            b_J = solve_lower(F_JJ, VJY[:, j] - P.T @ self.b[:m, j])
            G[:, j] = solve_upper_from_lower(F_JJ, b_J)
            if m:
                QG[:, j] = solve_upper_from_lower(F, P @ G[:, j])
            self.F[j, m:end, :m] = P.T
            self.F[j, m:end, m:end] = F_JJ
            self.b[m:end, j] = b_J
        # c_j += U_J^T b_J = V_J^T g_j - V^T (Q_j g_j), for every output in two products
        self.c += V_J.T @ G
        if m:
            self.c -= V_I.T @ QG
        self.S[:m, m:end] = VVJ
        self.S[m:end, :m] = VVJ.T
        self.S[m:end, m:end] = VJVJ
        self.VY[m:end] = VJY
        self.m = end
        return J

    def rebuild(
        self,
        hyperparameters: SharedHyperparameters,
        block_size: int = REBUILD_BLOCK,
        active: np.ndarray | None = None,
    ):
        """The current active points (same order) under ``hyperparameters``, in place.

        ``active`` (int array of shape (m',)), if given, replaces the current points
        (the revert of a rejected M-step restores the set from before that step).

        ``V`` block by block (``n m^2``), ``S = V V^T`` and ``V Y`` (``n m^2``), then per
        output ``F_j = chol(rho_j I + S)`` and ``b_j`` (``m^3 / 3`` each) and all the
        means ``c = V^T [F_j^-T b_j]`` in one product.
        """
        active = self.active_set.copy() if active is None else np.asarray(active, dtype=np.intp)
        self.reset(hyperparameters)
        for start in range(0, active.size, block_size):
            block = active[start : start + block_size]
            if block.size == 0 or self.m >= self.capacity:
                break
            J, L_JJ = self._pivoted_block(block[: self.capacity - self.m])
            if J.size:
                self._new_v_rows(J, L_JJ)
                self.m += J.size
        m = self.m
        if m == 0:
            return
        S = np.zeros((m, m))
        VY = np.zeros((m, self.n_outputs))
        for start in range(0, self.n, 8192):
            V_c = self.V[:m, start : start + 8192]
            S += V_c @ V_c.T
            VY += V_c @ self.Y[start : start + 8192]
        self.S[:m, :m] = S
        self.VY[:m] = VY
        weights = np.empty((m, self.n_outputs))
        for j in range(self.n_outputs):
            F, _ = jittered_cholesky(self.rho[j] * np.eye(m) + S)
            self.F[j, :m, :m] = np.tril(F)
            self.b[:m, j] = solve_lower(F, VY[:, j])
            weights[:, j] = solve_upper_from_lower(F, self.b[:m, j])
        self.c[:] = self.V[:m].T @ weights

    def negative_log_likelihoods(self) -> np.ndarray:
        """Every output's NLL (corrected eq. 11) [k].

        ``(n-m)/2 log sn2 + m/2 log sf2 + sum log diag F + (y^T y - b^T b)/(2 sn2) +
        n/2 log 2pi``, since ``L_M = sqrt(sf2) F`` and ``b`` is the same vector.
        """
        n, m = self.n, self.m
        sf2 = self.hyperparameters.signal_var
        sn2 = self.hyperparameters.noise_var
        logdet = np.array(
            [np.sum(np.log(np.diag(self.F[j, :m, :m]))) for j in range(self.n_outputs)]
        )
        btb = np.einsum("ij,ij->j", self.b[:m], self.b[:m])
        return (
            0.5 * (n - m) * np.log(sn2)
            + 0.5 * m * np.log(sf2)
            + logdet
            + (self.yty - btb) / (2.0 * sn2)
            + 0.5 * n * LOG_2PI
        )

    def negative_log_likelihood(self) -> float:
        """The summed NLL of all outputs."""
        return float(np.sum(self.negative_log_likelihoods()))

    def predictors(self) -> list[OutputPredictor]:
        """One :class:`OutputPredictor` per output (standardised), equal to its own DTC.

        ``L_j = sqrt(sf2_j) L``, ``L_Mj = sqrt(sf2_j) F_j`` and
        ``a_j = L^-T F_j^-T b_j / sf2_j``; any reader of the per-output format (the
        Python predictor, the C library) therefore predicts the shared model.
        """
        if self.m == 0:
            raise ValueError("the active set is empty")
        m = self.m
        L = np.tril(self.L[:m, :m])
        X_I = np.asarray(self.X[self.active_set], dtype=np.float64)
        out = []
        for j in range(self.n_outputs):
            hyp = self.hyperparameters.output(j)
            scale = math.sqrt(hyp.signal_var)
            F = np.tril(self.F[j, :m, :m])
            a_hat = solve_upper_from_lower(L, solve_upper_from_lower(F, self.b[:m, j]))
            out.append(
                OutputPredictor(
                    hyperparameters=hyp,
                    active_inputs=X_I.copy(),
                    alpha=a_hat / hyp.signal_var,
                    chol_active=scale * L,
                    chol_m=scale * F,
                )
            )
        return out

    def shared_predictor(self) -> SharedPredictor:
        """The shared factorisation (:class:`SharedPredictor`) from ``S`` and ``V Y``."""
        if self.m == 0:
            raise ValueError("the active set is empty")
        m = self.m
        return shared_predictor_from(
            self.hyperparameters,
            np.asarray(self.X[self.active_set], dtype=np.float64),
            np.tril(self.L[:m, :m]),
            self.S[:m, :m],
            self.VY[:m],
        )


def shared_predictor_from(
    hyperparameters: SharedHyperparameters,
    active_inputs: np.ndarray,
    L: np.ndarray,
    S: np.ndarray,
    VY: np.ndarray,
) -> SharedPredictor:
    """:class:`SharedPredictor` from ``L = chol(R_I)`` [m, m], ``S = V V^T`` [m, m], ``V Y`` [m, k].

    ``S = U diag(lam) U^T`` (eigenvalues clipped at 0), ``G = U^T L^-1`` by one
    triangular solve, ``q = U^T V Y``, ``t = sn2 + sf2 lam``; the mean weights are
    ``â_j = G^T (sf2_j q_j / t_j)`` and the variance weights ``sf2_j^2 lam / t_j``.
    """
    lam, U = np.linalg.eigh(S)
    lam = np.maximum(lam, 0.0)
    sf2 = hyperparameters.signal_var
    sn2 = hyperparameters.noise_var
    t = sn2[None, :] + sf2[None, :] * lam[:, None]  # [m, k]
    H = solve_upper_from_lower(L, U)  # L^-T U = G^T
    q = U.T @ VY
    return SharedPredictor(
        hyperparameters=hyperparameters,
        active_inputs=active_inputs.copy(),
        mean_weights=H @ (sf2[None, :] * q / t),
        transform=np.ascontiguousarray(H.T),
        var_weights=sf2[None, :] ** 2 * lam[:, None] / t,
    )


def shared_section_arrays(
    outputs: list[OutputPredictor],
) -> tuple[np.ndarray, np.ndarray] | None:
    """``G = U^T L^-1`` [m, m] and the variance weights [m, k] of per-output predictors
    that still form one shared-kernel model; ``None`` where they do not.

    The shared factorisation (model file version 2) is recovered from the outputs'
    own factors: with ``sf2_j``, ``sn2_j`` output ``j``'s variances,
    ``L = L_j / sqrt(sf2_j)`` and ``V V^T = (L_Mj L_Mj^T - sn2_j I) / sf2_j``. This is
    what ``partial_fit`` needs: its updates change every output's ``L_Mj`` and keep
    these two shared (the same rows, the same weights, the same active set), so the
    model stays a shared one and is saved as such.

    ``None`` (the outputs are written as independent ones, version 1) when an output
    lacks the variance factors, when the outputs' active inputs, length scales or
    kernels differ (online growth or ``online_m_step`` made them), or when ``L`` or
    ``V V^T`` differ between outputs by more than ``sqrt(eps)`` of their largest entry
    (more than rounding).

    Parameters
    ----------
    outputs : list of OutputPredictor
        The ``k`` outputs (standardised units).

    Returns
    -------
    (transform, var_weights) : tuple of ndarray of shapes (m, m) and (m, k), or None
    """
    if not outputs or not all(o.has_variance for o in outputs):
        return None
    first = outputs[0]
    for out in outputs[1:]:
        if not (
            out.hyperparameters.kernel_name == first.hyperparameters.kernel_name
            and np.array_equal(out.active_inputs, first.active_inputs)
            and np.array_equal(
                out.hyperparameters.log_lengthscale, first.hyperparameters.log_lengthscale
            )
        ):
            return None
    m = first.n_active
    if m == 0:
        return None
    factors, data_terms = [], []
    for out in outputs:
        assert out.chol_active is not None and out.chol_m is not None  # has_variance
        hyp = out.hyperparameters
        L_M = np.tril(out.chol_m)
        S = L_M @ L_M.T
        S[np.diag_indices_from(S)] -= hyp.noise_var
        factors.append(np.tril(out.chol_active) / math.sqrt(hyp.signal_var))
        data_terms.append(S / hyp.signal_var)
    tol = tolerances(np.float64).variance
    for stack in (np.stack(factors), np.stack(data_terms)):
        scale = max(float(np.abs(stack[0]).max()), 1.0)
        if float(np.abs(stack - stack[0]).max()) > tol * scale:
            return None
    S = np.mean(data_terms, axis=0)
    shared = shared_predictor_from(
        SharedHyperparameters.from_outputs([o.hyperparameters for o in outputs]),
        first.active_inputs,
        factors[0],
        0.5 * (S + S.T),
        np.zeros((m, len(outputs))),  # the means come from the outputs' own alpha
    )
    return shared.transform, shared.var_weights


def select_block(
    state: SharedDTCState,
    criterion: str,
    count: int,
    rng: np.random.Generator,
    *,
    pool_factor: int = 4,
    min_novelty: float = 0.5,
) -> np.ndarray:
    """Up to ``count`` points to insert next, best first (empty when none is left).

    ``"me"``: ``max_j |y_ij - c_ij|`` on the standardised targets; ``"variance"``:
    the conditional correlation variance ``p_i``; ``"random"``: uniform. Blocks
    (``count > 1``) come from the ``pool_factor * count`` best through
    :func:`greedygp.criteria.choose_diverse_block`, as for one output, and ranked as
    :meth:`greedygp.criteria.Selector.select` ranks them: ties go to the lower row, a
    NaN score (a row of a broken state) comes last.
    """
    if criterion not in SHARED_CRITERIA:
        raise ValueError(
            f"criterion {criterion!r} is not available with multi_output='shared'; "
            f"choose one of {', '.join(SHARED_CRITERIA)}"
        )
    remaining = np.flatnonzero(state.candidate_mask())
    if remaining.size == 0 or count < 1:
        return remaining[:0]
    count = min(count, remaining.size)
    if criterion == "random":
        return rng.choice(remaining, size=count, replace=False)
    if criterion == "me":
        score = np.max(np.abs(state.Y[remaining] - state.c[remaining]), axis=1)
    else:
        score = state.p[remaining]
    score = _nan_last(score)  # np.argmax would take a NaN first
    if count == 1:
        return remaining[[int(np.argmax(score))]]
    pool = min(remaining.size, pool_factor * count)
    # ties at the pool's cut: the lower rows (np.argpartition alone takes any of them)
    ranked = remaining[top_ranked(score, remaining, pool)]
    return choose_diverse_block(state, ranked, count, min_novelty)  # type: ignore[arg-type]


def negative_log_likelihood(
    theta: np.ndarray,
    X: np.ndarray,
    Y: np.ndarray,
    active: np.ndarray,
    *,
    kernel_name: str = "se",
    chunk_size: int = 8192,
    cache_bytes: int = 2 << 30,
    thread_plan: ThreadPlan | None = None,
) -> tuple[float, np.ndarray]:
    """Summed DTC NLL of ``k`` outputs with a shared correlation kernel, and its gradient.

    The module docstring derives every term. Work per evaluation: ``4 n m^2`` (a
    triangular solve, a SYRK and one GEMM per row chunk, as for one output) plus one
    ``m x m`` eigendecomposition and ``O(n m k + n m d)``.

    Parameters
    ----------
    theta : ndarray of shape (d + 2k,)
        ``[log ell (d), log sf2 (k), log sn2 (k)]``.
    X : ndarray of shape (n, d)
    Y : ndarray of shape (n, k)
    active : ndarray of int, shape (m,)
    kernel_name : str
    chunk_size : int
        Rows per block.
    cache_bytes : int
        Keep ``R_{I,.}`` between the two passes if it fits in this many bytes.
    thread_plan : ThreadPlan or None
        Idle cores the row shards (:func:`greedygp._blocks.row_shards`) may borrow
        (:func:`greedygp._parallel.map_shards`); the result does not depend on it.

    Returns
    -------
    nll : float
        ``sum_j NLL_j``.
    grad : ndarray of shape (d + 2k,)
    """
    n, d = X.shape
    k = Y.shape[1]
    theta = np.asarray(theta, dtype=np.float64)
    if theta.size != d + 2 * k:
        raise ValueError(f"theta has {theta.size} entries, expected d + 2k = {d + 2 * k}")
    active = np.asarray(active, dtype=np.intp)
    m = active.size
    if m == 0:
        raise ValueError("the active set is empty")
    log_ell = theta[:d]
    sf2 = np.exp(theta[d : d + k])
    sn2 = np.exp(theta[d + k :])
    kernel = Hyperparameters(log_ell, 0.0, 0.0, kernel_name).kernel()
    X_I = np.asarray(X[active], dtype=np.float64)
    Z_I = kernel.scale(X_I)
    R_I, R_I_prime = kernel.evaluate_scaled_with_derivative(Z_I, Z_I)
    L, _ = jittered_cholesky(R_I)
    Y = np.asarray(Y, dtype=np.float64)
    # both passes sum over the fixed row shards in order: the same bits on any threads
    shards = row_shards(n)
    keep = 8 * m * n * (1 if kernel.derivative_is_kernel else 2) <= cache_bytes

    def scaled_rows(rows: slice) -> np.ndarray:
        return kernel.scale(np.asarray(X[rows], dtype=np.float64))

    # pass 1: S = V V^T and V Y, shared by every output
    def pass1(shard: slice) -> tuple[np.ndarray, np.ndarray, list]:
        S_s, VY_s = np.zeros((m, m)), np.zeros((m, k))
        cache_s: list[tuple[np.ndarray, np.ndarray] | None] = []
        for rows in shard_chunks(shard, chunk_size):
            R_c, R_c_prime = kernel.evaluate_scaled_with_derivative(Z_I, scaled_rows(rows))
            V_c = solve_lower(L, R_c)
            S_s += V_c @ V_c.T
            VY_s += V_c @ Y[rows]
            if keep:
                cache_s.append((R_c, R_c_prime))
            del V_c
        return S_s, VY_s, cache_s

    (S, VY), caches = sum_in_order(map_shards(pass1, shards, thread_plan), collect_last=True)
    lam, U = np.linalg.eigh(S)
    lam = np.maximum(lam, 0.0)
    q = U.T @ VY  # [m, k]
    t = sn2[None, :] + sf2[None, :] * lam[:, None]  # [m, k]
    yty = np.einsum("ij,ij->j", Y, Y)
    q2t = np.sum(q * q / t, axis=0)  # sum_i q^2 / t      [k]
    q2t2 = np.sum(q * q / (t * t), axis=0)  # sum_i q^2 / t^2  [k]
    nll = (
        0.5 * (n - m) * np.log(sn2)
        + 0.5 * np.sum(np.log(t), axis=0)
        + yty / (2.0 * sn2)
        - sf2 / (2.0 * sn2) * q2t
        + 0.5 * n * LOG_2PI
    )
    grad = np.zeros(d + 2 * k)
    grad[d : d + k] = 0.5 * np.sum(sf2[None, :] * lam[:, None] / t, axis=0) - 0.5 * sf2 * q2t2
    grad[d + k :] = (
        0.5 * (n - m)
        + 0.5 * sn2 * np.sum(1.0 / t, axis=0)
        - yty / (2.0 * sn2)
        + sf2 / (2.0 * sn2) * q2t
        + 0.5 * sf2 * q2t2
    )

    # length scales: <W, dR_{I,.}> - 1/2 <W_I, dR_I> with the weights summed over outputs
    H = solve_upper_from_lower(L, U)  # L^-T U
    A_hat = H @ (sf2[None, :] * q / t)  # [m, k], column j = sf2_j a_j
    C = (H * np.sum(sf2[None, :] / t, axis=1)[None, :]) @ H.T

    def pass2(index: int) -> tuple[np.ndarray]:
        cache_s, caches[index] = caches[index], []  # emptied as it goes
        g_s = np.zeros(d)
        for position, rows in enumerate(shard_chunks(shards[index], chunk_size)):
            Z_c = scaled_rows(rows)
            if keep:
                R_c, R_c_prime = cache_s[position]
                cache_s[position] = None
            else:
                R_c, R_c_prime = kernel.evaluate_scaled_with_derivative(Z_I, Z_c)
            alpha = (Y[rows] - R_c.T @ A_hat) / sn2[None, :]  # [c, k]
            W = C @ R_c
            W -= A_hat @ alpha.T
            E, E_prime = kernel.weighted(W, R_c, R_c_prime)
            g_s += kernel.contract_hyper_gradient(
                E, X_I, np.asarray(X[rows], dtype=np.float64), E_prime
            )[:d]
            del W, E, E_prime
        return (g_s,)

    (g_ell,), _ = sum_in_order(map_shards(pass2, range(len(shards)), thread_plan))
    W_I = (H * np.sum(sf2[None, :] * lam[:, None] / t, axis=1)[None, :]) @ H.T
    W_I -= (A_hat / sf2[None, :]) @ A_hat.T
    E, E_prime = kernel.weighted(W_I, R_I, R_I_prime)
    g_ell -= 0.5 * kernel.contract_hyper_gradient(E, X_I, X_I, E_prime)[:d]
    grad[:d] = g_ell
    return float(np.sum(nll)), grad


@dataclass
class SharedFitResult:
    """Outcome of :func:`fit_shared`.

    Attributes
    ----------
    state : SharedDTCState
    hyperparameters : SharedHyperparameters
    nll_trace : list of float
        Summed NLL after the first E-step and after every M-step.
    n_m_step_accepted : int
    optimizer : OptimizerRecord
        How the M-steps' L-BFGS-B runs ended (``n_accepted``: the M-steps taken).
    """

    state: SharedDTCState
    hyperparameters: SharedHyperparameters
    nll_trace: list[float] = field(default_factory=list)
    n_m_step_accepted: int = 0
    optimizer: OptimizerRecord = field(default_factory=OptimizerRecord)


def m_step(
    X: np.ndarray,
    Y: np.ndarray,
    active: np.ndarray,
    hyperparameters: SharedHyperparameters,
    *,
    max_iter: int,
    chunk_size: int,
    rows: np.ndarray | None = None,
    thread_plan: ThreadPlan | None = None,
    record: OptimizerRecord | None = None,
) -> tuple[SharedHyperparameters, bool]:
    """Bounded L-BFGS-B on the summed NLL with ``I`` fixed; the old point if no step lowered it.

    ``rows`` (sorted, containing ``active``) restricts the NLL to a row subset;
    ``thread_plan`` lends the NLL's row shards idle cores; ``record`` counts the run
    (:class:`greedygp._optimize.OptimizerRecord`).
    """
    if rows is not None:
        position = np.full(X.shape[0], -1)
        position[rows] = np.arange(rows.size)
        X, Y, active = X[rows], Y[rows], position[active]
    theta0 = hyperparameters.to_vector()

    def objective(theta: np.ndarray) -> tuple[float, np.ndarray]:
        return negative_log_likelihood(
            theta, X, Y, active, kernel_name=hyperparameters.kernel_name, chunk_size=chunk_size,
            thread_plan=thread_plan,
        )

    result, accepted = minimize_lbfgsb(
        objective,
        theta0,
        max_iter=max_iter,
        bounds=bounds(X.shape[1], hyperparameters.n_outputs),
    )
    if record is not None:
        record.add(result, accepted)
    if accepted:
        return hyperparameters.with_vector(result.x), True
    return hyperparameters, False


def fit_shared(
    X: np.ndarray,
    Y: np.ndarray,
    hyperparameters: SharedHyperparameters,
    *,
    n_active: int,
    criterion: str = "me",
    batch_size: int = 1,
    n_em_iter: int = 10,
    m_step_iter: int = 10,
    m_step_max_samples: int | None = None,
    min_novelty: float = 0.5,
    chunk_size: int = 8192,
    rng: np.random.Generator | None = None,
    callback: Callable[[Progress], None] | None = None,
    thread_plan: ThreadPlan | None = None,
) -> SharedFitResult:
    """Greedy shared-kernel DTC for ``k`` outputs with generalized EM on the summed NLL.

    The paper's incremental schedule (:func:`greedygp.em.fit_dtc`): ``n_em_iter``
    M-steps interleaved with the growth of ``I``, each followed by a rebuild; a step
    that does not lower the summed NLL (on all rows, when ``m_step_max_samples``
    restricts the M-step to a subset) is not taken.

    Parameters
    ----------
    X : ndarray of shape (n, d)
        Standardised inputs.
    Y : ndarray of shape (n, k)
        Standardised targets.
    hyperparameters : SharedHyperparameters
        Initial values.
    n_active : int
    criterion : {"me", "random", "variance"}
    batch_size : int
    n_em_iter : int
    m_step_iter : int
    m_step_max_samples : int or None
    min_novelty : float
    chunk_size : int
    rng : numpy.random.Generator or None
    callback : callable or None
        Called with a :class:`greedygp.em.Progress` (``n_outputs = k``) after each
        block and M-step.
    thread_plan : ThreadPlan or None

    Returns
    -------
    SharedFitResult
    """
    if criterion not in SHARED_CRITERIA:
        raise ValueError(
            f"criterion {criterion!r} is not available with multi_output='shared'; "
            f"choose one of {', '.join(SHARED_CRITERIA)}"
        )
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if n_em_iter < 0:
        raise ValueError(f"n_em_iter must be >= 0, got {n_em_iter}")
    rng = rng if rng is not None else np.random.default_rng()
    plan = thread_plan if thread_plan is not None else ThreadPlan(None, None)
    n, k = Y.shape
    target = int(min(n_active, n))
    state = SharedDTCState(X, Y, hyperparameters, target)
    result = SharedFitResult(state=state, hyperparameters=hyperparameters)
    select_threads = plan.matrix_threads(n, target) if batch_size >= BLAS3_BATCH else plan.blas2
    done = 0

    def emit(stage: str, nll: float | None = None) -> None:
        if callback is not None:
            callback(Progress(stage, state.m, target, done, n_em_iter, nll, 0, k))

    def grow(goal: int) -> None:
        goal = min(goal, state.capacity)
        with plan.limit(select_threads):
            while state.m < goal:
                block = select_block(
                    state, criterion, min(batch_size, goal - state.m), rng, min_novelty=min_novelty
                )
                if block.size == 0:
                    return
                state.insert(block)
                emit("select")

    def subset_rows(active: np.ndarray) -> np.ndarray | None:
        if m_step_max_samples is None or n <= m_step_max_samples:
            return None
        others = np.setdiff1d(np.arange(n), active)
        extra = max(m_step_max_samples - active.size, 0)
        picked = rng.choice(others, size=min(extra, others.size), replace=False)
        return np.sort(np.concatenate([active, picked]))

    def do_m_step() -> None:
        nonlocal done
        hyp = result.hyperparameters
        active = state.active_set.copy()
        rows = subset_rows(active)
        nll_all_rows = state.negative_log_likelihood()
        # k outputs share the M-step's products: k times one output's work
        with plan.limit(plan.matrix_threads(k * (n if rows is None else rows.size), state.m)):
            new_hyp, accepted = m_step(
                X,
                Y,
                active,
                hyp,
                max_iter=m_step_iter,
                chunk_size=chunk_size,
                rows=rows,
                thread_plan=plan,
                record=result.optimizer,
            )
            done += 1
            if accepted:
                state.rebuild(new_hyp)
                if rows is not None and state.negative_log_likelihood() > nll_all_rows:
                    accepted = False  # lower on the subset, higher on all rows
                    result.optimizer.n_accepted -= 1  # counted by m_step, not taken
                    state.rebuild(hyp, active=active)  # the set from before the step
        if accepted:
            result.n_m_step_accepted += 1
            result.hyperparameters = new_hyp
        result.nll_trace.append(state.negative_log_likelihood())
        emit("m_step", result.nll_trace[-1])

    if n_em_iter == 0:
        grow(target)
        result.nll_trace.append(state.negative_log_likelihood())
    else:
        for t in range(1, n_em_iter + 1):
            grow(math.ceil(target * t / n_em_iter))
            if t == 1:
                result.nll_trace.append(state.negative_log_likelihood())
            do_m_step()
        if state.m < target:  # the rebuild dropped points that became duplicates
            grow(target)
            result.nll_trace.append(state.negative_log_likelihood())
    emit("done", result.nll_trace[-1])
    return result
