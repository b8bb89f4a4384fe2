"""The DTC sparse GP (paper Sec. III-A) and its incremental block updates (Sec. III-B).

Glossary (DESIGN §1; ``n`` training points, ``m`` active points, ``B`` a block):

=========  =========  ==================================================================
symbol     shape      meaning
=========  =========  ==================================================================
``I``      [m]        active set, indices into the training rows
``L``      [m, m]     ``chol(K_I)``, lower
``V``      [m, n]     ``L^-1 K_{I,.}``; column ``V[:, j] = L^-1 k_I(x_j)``
``L_M``    [m, m]     ``chol(M)``, ``M = sn2 I + V V^T``
``b``      [m]        ``L_M^-1 V y``
``c``      [n]        posterior mean at the training points ``V^T L_M^-T b`` (eq. 5)
``p``      [n]        prior conditional variance ``k_jj - ||V[:, j]||^2`` (0 if active)
``u2``     [n]        ``||L_M^-1 V[:, j]||^2``
``s``      [n]        latent posterior variance ``p + sn2 u2`` (eq. 5)
``a``      [m]        prediction vector ``L^-T L_M^-T b`` (eq. 6)
=========  =========  ==================================================================

:class:`DTCState` grows ``I`` by blocks (B = 1 is the paper's rank-one update); the
pure functions :func:`negative_log_likelihood` and :func:`predict` serve the M-step
and prediction.
"""

from __future__ import annotations

import math

import numpy as np

from ._linalg import jittered_cholesky, solve_lower, solve_upper_from_lower, tolerances
from .kernels import Hyperparameters
from .model_file import OutputPredictor

__all__ = ["DTCState", "negative_log_likelihood", "predict"]

_LOG_2PI = math.log(2.0 * math.pi)


class DTCState:
    """The DTC posterior for a growing active set, updated in place.

    Parameters
    ----------
    X : ndarray of shape (n, d)
        Training inputs (standardised).
    y : ndarray of shape (n,)
        Training targets (standardised).
    hyperparameters : Hyperparameters
    capacity : int
        Largest active-set size this state will hold; ``V`` is allocated as
        ``[capacity, n]`` once, so growth never copies it.
    """

    def __init__(
        self, X: np.ndarray, y: np.ndarray, hyperparameters: Hyperparameters, capacity: int
    ):
        n = X.shape[0]
        capacity = int(min(max(capacity, 0), n))
        self.X = X
        self.y = y
        self.capacity = capacity
        self.tol = tolerances(X.dtype)
        self.L = np.zeros((capacity, capacity))
        self.V = np.empty((capacity, n))
        self.L_M = np.zeros((capacity, capacity))
        self.b = np.zeros(capacity)
        self.c = np.zeros(n)
        self.p = np.empty(n)
        self.u2 = np.zeros(n)
        self.active = np.empty(capacity, dtype=np.intp)
        # points that may still be inserted: not active and not a numerical duplicate
        self.available = np.ones(n, dtype=bool)
        self.yty = float(y @ y)
        self.reset(hyperparameters)

    def reset(self, hyperparameters: Hyperparameters) -> None:
        """Empty the active set and switch to ``hyperparameters``, reusing all buffers.

        ``V`` alone is ``capacity * n`` doubles (4.1 GB at n = 517k, m = 1000), so
        the EM rebuild after each M-step resets the state instead of allocating a
        second one.
        """
        self.hyperparameters = hyperparameters
        self.kernel = hyperparameters.kernel()
        self.noise_var = hyperparameters.noise_var
        self.signal_var = self.kernel.signal_var
        self.Z = self.kernel.scale(self.X)  # X / ell, shared by every kernel evaluation
        self.m = 0
        self.L[:] = 0.0
        self.L_M[:] = 0.0
        self.b[:] = 0.0
        self.c[:] = 0.0
        self.p[:] = self.kernel.diag(self.X)
        self.u2[:] = 0.0
        self.available[:] = True

    # ----------------------------------------------------------------- views
    @property
    def n(self) -> int:
        return int(self.X.shape[0])

    @property
    def active_set(self) -> np.ndarray:
        """``I`` [m], in insertion order."""
        return self.active[: self.m]

    @property
    def residual(self) -> np.ndarray:
        """``y - c`` [n]."""
        return self.y - self.c

    @property
    def posterior_var(self) -> np.ndarray:
        """``s = p + sn2 u2`` [n], the latent posterior variance (eq. 5)."""
        return np.maximum(self.p, 0.0) + self.noise_var * self.u2

    @property
    def variance_threshold(self) -> float:
        """Conditional variance below which a point counts as a duplicate (``tol * sf2``)."""
        return self.tol.variance * self.signal_var

    def candidate_mask(self) -> np.ndarray:
        """Points that may be inserted: available and ``p_i > tol * sf2`` [n] bool."""
        return self.available & (self.p > self.variance_threshold)

    # ------------------------------------------------------------ insertion
    def _kernel_rows(self, rows: np.ndarray, columns: slice | np.ndarray = slice(None)):
        """``K(x_rows, x_columns)`` from the pre-scaled inputs, shape (len(rows), n_cols)."""
        return self.kernel.evaluate_scaled(self.Z[rows], self.Z[columns])

    def conditional_block(self, candidates: np.ndarray) -> np.ndarray:
        """``K_JJ - V[:, J]^T V[:, J]``, the prior covariance of ``f_J`` given ``f_I``, [B, B]."""
        VJ = self.V[: self.m, candidates]
        return self._kernel_rows(candidates, candidates) - VJ.T @ VJ

    def insert(self, candidates: np.ndarray) -> np.ndarray:
        """Insert a block ``J`` of training points (DESIGN §2, steps 1–8).

        Candidates are taken in the given order; one whose conditional variance given
        ``I`` and the candidates accepted before it falls below ``tol * sf2`` is
        dropped and marked unavailable, so near-duplicates never break ``L``.

        Parameters
        ----------
        candidates : ndarray of int, shape (B,)
            Training-row indices, highest priority first; must be available.

        Returns
        -------
        accepted : ndarray of int, shape (B',)
            The indices actually inserted, ``B' <= B``.
        """
        candidates = np.asarray(candidates, dtype=np.intp).ravel()
        if candidates.size == 0:
            return candidates
        if not np.all(self.available[candidates]):
            raise ValueError("insert() was given a point that is active or unavailable")
        if np.unique(candidates).size != candidates.size:
            raise ValueError("insert() was given the same point twice")
        candidates = candidates[: self.capacity - self.m]
        m = self.m

        # 1. L_JJ = chol(K_JJ - L_JI L_JI^T), pivots checked one candidate at a time
        S = self.conditional_block(candidates)
        threshold = self.variance_threshold
        keep: list[int] = []
        L_JJ = np.zeros((candidates.size, candidates.size))
        for t in range(candidates.size):
            k = len(keep)
            row = solve_lower(L_JJ[:k, :k], S[keep, t]) if k else np.zeros(0)
            pivot = S[t, t] - row @ row
            if pivot > threshold:
                L_JJ[k, :k] = row
                L_JJ[k, k] = math.sqrt(pivot)
                keep.append(t)
        dropped = candidates[np.setdiff1d(np.arange(candidates.size), keep)]
        self.available[dropped] = False
        J = candidates[keep]
        B = J.size
        if B == 0:
            return J
        L_JJ = L_JJ[:B, :B]
        V_I = self.V[:m]
        L_JI = V_I[:, J].T  # [B, m]

        # 2. V_J = L_JJ^-1 (K_{J,.} - L_JI V)                                  [B, n]
        V_J = self._kernel_rows(J)
        if m:
            V_J -= L_JI @ V_I
        V_J = solve_lower(L_JJ, V_J)

        # 3. P = L_M^-1 (V V_J^T)                                               [m, B]
        L_M = self.L_M[:m, :m]
        P = solve_lower(L_M, V_I @ V_J.T) if m else np.zeros((0, B))

        # 4. L_MJJ = chol(sn2 I + V_J V_J^T - P^T P)
        L_MJJ, _ = jittered_cholesky(self.noise_var * np.eye(B) + V_J @ V_J.T - P.T @ P)

        # 5. b_J = L_MJJ^-1 (V_J y - P^T b)
        b_J = solve_lower(L_MJJ, V_J @ self.y - P.T @ self.b[:m])

        # 6. U_J = L_MJJ^-1 (V_J - (L_M^-T P)^T V)                              [B, n]
        U_J = V_J.copy()
        if m:
            U_J -= solve_upper_from_lower(L_M, P).T @ V_I
        U_J = solve_lower(L_MJJ, U_J)

        # 7. c += U_J^T b_J;  p -= colsumsq(V_J);  u2 += colsumsq(U_J)
        self.c += U_J.T @ b_J
        self.p -= np.einsum("ij,ij->j", V_J, V_J)
        self.p[J] = 0.0
        self.u2 += np.einsum("ij,ij->j", U_J, U_J)

        # 8. append the blocks to L, V, L_M, b and I
        end = m + B
        self.L[m:end, :m] = L_JI
        self.L[m:end, m:end] = L_JJ
        self.V[m:end] = V_J
        self.L_M[m:end, :m] = P.T
        self.L_M[m:end, m:end] = L_MJJ
        self.b[m:end] = b_J
        self.active[m:end] = J
        self.available[J] = False
        self.m = end
        return J

    # ------------------------------------------------------------- outputs
    def negative_log_likelihood(self) -> float:
        """Eq. 11 with the corrected sign (DESIGN §1).

        ``NLL = (n-m)/2 log sn2 + sum_i log L_M[i,i] + (y^T y - b^T b)/(2 sn2) + n/2 log 2pi``
        """
        n, m = self.n, self.m
        b = self.b[:m]
        return float(
            0.5 * (n - m) * math.log(self.noise_var)
            + np.sum(np.log(np.diag(self.L_M[:m, :m])))
            + (self.yty - b @ b) / (2.0 * self.noise_var)
            + 0.5 * n * _LOG_2PI
        )

    def prediction_vector(self) -> np.ndarray:
        """``a = L^-T L_M^-T b`` [m] (eq. 6)."""
        m = self.m
        return solve_upper_from_lower(
            self.L[:m, :m], solve_upper_from_lower(self.L_M[:m, :m], self.b[:m])
        )

    def predictor(self) -> OutputPredictor:
        """Everything prediction needs, copied out of the state (standardised units)."""
        if self.m == 0:
            raise ValueError("the active set is empty")
        m = self.m
        return OutputPredictor(
            hyperparameters=self.hyperparameters,
            active_inputs=self.X[self.active_set].copy(),
            alpha=self.prediction_vector(),
            chol_active=np.tril(self.L[:m, :m]).copy(),
            chol_m=np.tril(self.L_M[:m, :m]).copy(),
        )


def predict(
    predictor: OutputPredictor,
    X: np.ndarray,
    *,
    return_var: bool = False,
    chunk_size: int = 4096,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Predictive mean and latent variance (eq. 6) in standardised units.

    ``mean = k_*^T a``;  ``var = k_** - ||L^-1 k_*||^2 + sn2 ||L_M^-1 L^-1 k_*||^2``.

    Parameters
    ----------
    predictor : OutputPredictor
    X : ndarray of shape (n_test, d)
        Standardised test inputs.
    return_var : bool
        Also return the latent variance (needs the Cholesky factors).
    chunk_size : int
        Test rows per block, so memory stays ``O(chunk_size * m)``.

    Returns
    -------
    mean : ndarray of shape (n_test,)
    var : ndarray of shape (n_test,) or None
    """
    hyp = predictor.hyperparameters
    kernel = hyp.kernel()
    Z_active = kernel.scale(predictor.active_inputs)
    if return_var and (predictor.chol_active is None or predictor.chol_m is None):
        raise ValueError("this model was saved without the factors needed for the variance")
    mean = np.empty(X.shape[0])
    var = np.empty(X.shape[0]) if return_var else None
    for start in range(0, X.shape[0], chunk_size):
        rows = slice(start, start + chunk_size)
        K_star = kernel.evaluate_scaled(Z_active, kernel.scale(X[rows]))  # [m, chunk]
        mean[rows] = predictor.alpha @ K_star
        if return_var:
            W = solve_lower(predictor.chol_active, K_star)
            U = solve_lower(predictor.chol_m, W)
            v = kernel.signal_var - np.einsum("ij,ij->j", W, W)
            v += hyp.noise_var * np.einsum("ij,ij->j", U, U)
            var[rows] = np.maximum(v, 0.0)
    return mean, var


def negative_log_likelihood(
    theta: np.ndarray,
    X: np.ndarray,
    y: np.ndarray,
    active: np.ndarray,
    *,
    chunk_size: int = 8192,
    cache_bytes: int = 2 << 30,
) -> tuple[float, np.ndarray]:
    """DTC negative log marginal likelihood (eq. 4 / corrected eq. 11) and its gradient.

    For a fixed active set ``I`` and ``theta = [log ell, log sf2, log sn2]``:
    ``NLL = -log N(y | 0, Sigma)``, ``Sigma = sn2 I + Q``, ``Q = K_{.,I} K_I^-1 K_{I,.}``.

    With ``A = sn2 K_I + K_{I,.} K_{.,I} = L M L^T``, ``a = A^-1 K_{I,.} y`` and
    ``alpha = Sigma^-1 y = (y - K_{.,I} a) / sn2``, the kernel part of the gradient is

    ``dNLL/dtheta = <W_mn, dK_{I,.}/dtheta> - 1/2 <W_mm, dK_I/dtheta>``

    with ``W_mn = A^-1 K_{I,.} - a alpha^T`` [m, n] and
    ``W_mm = K_I^-1 - sn2 A^-1 - a a^T`` [m, m]; and
    ``dNLL/dlog sn2 = sn2/2 (tr Sigma^-1 - alpha^T alpha)`` with
    ``tr Sigma^-1 = (n - m)/sn2 + tr M^-1``. Both passes over the data stream row
    chunks, so memory is ``O(m^2 + chunk_size * m)`` and one call costs
    ``O(n m^2 + n m d)``.

    Parameters
    ----------
    theta : ndarray of shape (d + 2,)
    X : ndarray of shape (n, d)
    y : ndarray of shape (n,)
    active : ndarray of int, shape (m,)
    chunk_size : int
    cache_bytes : int
        If ``K_{I,.}`` and ``V`` together fit in this many bytes, the first pass
        keeps their chunks for the second (saving a kernel evaluation and a
        triangular solve per chunk); otherwise the second pass recomputes them.

    Returns
    -------
    nll : float
    grad : ndarray of shape (d + 2,)
    """
    hyp = Hyperparameters.from_vector(theta)
    kernel = hyp.kernel()
    sn2 = hyp.noise_var
    n, d = X.shape
    X_I = X[active]
    m = X_I.shape[0]
    Z_I = kernel.scale(X_I)
    K_I = kernel.evaluate_scaled(Z_I, Z_I)
    L, _ = jittered_cholesky(K_I)

    # pass 1: M = sn2 I + V V^T and V y, with V = L^-1 K_{I,.} streamed by chunks
    M = sn2 * np.eye(m)
    Vy = np.zeros(m)
    chunks = [slice(s, min(s + chunk_size, n)) for s in range(0, n, chunk_size)]
    keep = 16 * m * n <= cache_bytes
    cache: list[tuple[np.ndarray, np.ndarray]] = []

    def kernel_and_v(rows: slice) -> tuple[np.ndarray, np.ndarray]:
        K_c = kernel.evaluate_scaled(Z_I, kernel.scale(X[rows]))
        return K_c, solve_lower(L, K_c)

    for rows in chunks:
        K_c, V_c = kernel_and_v(rows)
        M += V_c @ V_c.T
        Vy += V_c @ y[rows]
        if keep:
            cache.append((K_c, V_c))
    L_M, _ = jittered_cholesky(M)
    b = solve_lower(L_M, Vy)
    yty = float(y @ y)
    nll = (
        0.5 * (n - m) * math.log(sn2)
        + np.sum(np.log(np.diag(L_M)))
        + (yty - b @ b) / (2.0 * sn2)
        + 0.5 * n * _LOG_2PI
    )

    # G = L^-T M^-1 (solves against the identity; the weight matrices need it)
    eye = np.eye(m)
    M_inv = solve_upper_from_lower(L_M, solve_lower(L_M, eye))
    G = solve_upper_from_lower(L, M_inv)
    a = solve_upper_from_lower(L, solve_upper_from_lower(L_M, b))

    # pass 2: W_mn = G V - a alpha^T, contracted with dK_{I,.} chunk by chunk
    grad = np.zeros(d + 2)
    alpha_sq = 0.0
    for index, rows in enumerate(chunks):
        K_c, V_c = cache[index] if keep else kernel_and_v(rows)
        alpha_c = (y[rows] - a @ K_c) / sn2
        alpha_sq += float(alpha_c @ alpha_c)
        W_c = G @ V_c
        W_c -= np.outer(a, alpha_c)
        grad[: d + 1] += kernel.contract_hyper_gradient(W_c * K_c, X_I, X[rows])

    # K_I term: W_mm = L^-T (I - sn2 M^-1) L^-1 - a a^T
    L_inv = solve_lower(L, eye)
    W_mm = L_inv.T @ (eye - sn2 * M_inv) @ L_inv - np.outer(a, a)
    grad[: d + 1] -= 0.5 * kernel.contract_hyper_gradient(W_mm * K_I, X_I, X_I)

    # noise: sn2/2 (tr Sigma^-1 - alpha^T alpha)
    trace_sigma_inv = (n - m) / sn2 + float(np.trace(M_inv))
    grad[d + 1] = 0.5 * sn2 * (trace_sigma_inv - alpha_sq)
    return float(nll), grad
