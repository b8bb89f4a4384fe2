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
pure function :func:`negative_log_likelihood` serves the M-step, and
:meth:`DTCState.predictor` hands the state to :func:`greedygp.predictor.predict`.
"""

from __future__ import annotations

import math

import numpy as np

from ._blas import blas_funcs
from ._blocks import (
    gram,
    insertion_products,
    new_v_rows,
    nll_pass1_sums,
    nll_pass2_sums,
    posterior_u2,
    row_shards,
    update_mean,
)
from ._linalg import (
    gram_of_lower_inverse,
    jittered_cholesky,
    lower_inverse,
    pivoted_block_cholesky,
    precision_for_factor,
    solve_lower,
    solve_upper_from_lower,
    tolerances,
    working_dtype,
)
from ._optimize import LOG_2PI
from ._parallel import ThreadPlan, map_shards, sum_in_order
from ._warnings import warn_at_caller
from .kernels import Hyperparameters, StationaryARD
from .predictor import OutputPredictor

__all__ = ["DTCState", "RankOneContraction", "negative_log_likelihood"]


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
    dtype : {"float64", "float32"} or None
        Precision of ``V`` and of the products with it (default float64). The
        m x m factors ``L``, ``L_M``, the vector ``b`` and the n-vectors ``c``,
        ``p``, ``u2`` stay float64; the duplicate threshold is keyed by this dtype
        (``sqrt(eps)``: 3.4e-4 sf2 in float32, which capped real SARCOS at 931
        active points). float32 is for experiments only and :func:`greedygp.em.fit_dtc`
        never uses it: step 4's Schur complement ``sn2 I + V_J V_J^T - P^T P``
        cancels down to ``~sn2``, and float32 sums of ``V V_J^T`` over n rows
        lose that (on SARCOS with a lower threshold its Cholesky failed).
    track_u2 : bool
        Keep ``u2`` (hence ``s``) up to date at every insertion. Only the ``ig`` and
        ``cs`` criteria read it; without it an insertion skips the ``[B, m] x [m, n]``
        product of DESIGN §2 step 6 (a third of its flops) and updates ``c`` by two
        matrix-vector products instead. ``u2`` is then computed when first read.
    """

    def __init__(
        self,
        X: np.ndarray,
        y: np.ndarray,
        hyperparameters: Hyperparameters,
        capacity: int,
        *,
        dtype: np.dtype | str | None = None,
        track_u2: bool = True,
    ):
        n = X.shape[0]
        capacity = int(min(max(capacity, 0), n))
        self.dtype = working_dtype(dtype)
        self.X = X
        self.y = y
        self._y_work = np.asarray(y, dtype=self.dtype)
        self.capacity = capacity
        self.tol = tolerances(self.dtype)
        self.track_u2 = bool(track_u2)
        self.L = np.zeros((capacity, capacity))
        self.V = np.empty((capacity, n), dtype=self.dtype)
        self.L_M = np.zeros((capacity, capacity))
        self.b = np.zeros(capacity)
        self.c = np.zeros(n)
        self.p = np.empty(n)
        self._u2 = np.zeros(n)
        self._u2_current = True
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
        # X / ell, shared by every kernel evaluation (float64 for the B x B blocks)
        self.Z = self.kernel.scale(np.asarray(self.X, dtype=np.float64))
        self._Z_work = self.Z if self.dtype == np.float64 else self.Z.astype(self.dtype)
        self.m = 0
        self.L[:] = 0.0
        self.L_M[:] = 0.0
        self.b[:] = 0.0
        self.c[:] = 0.0
        self.p[:] = self.kernel.diag(self.X)
        self._u2[:] = 0.0
        self._u2_current = True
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
    def u2(self) -> np.ndarray:
        """``||L_M^-1 V[:, j]||^2`` [n]; computed here (``n m^2``) if not tracked."""
        if not self._u2_current:
            m = self.m
            posterior_u2(self.V[:m], self.L_M[:m, :m], self._u2)
            self._u2_current = True
        return self._u2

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
        """``K(x_rows, x_columns)`` in float64 from the pre-scaled inputs, (len(rows), n_cols)."""
        return self.kernel.evaluate_scaled(self.Z[rows], self.Z[columns])

    def _kernel_rows_work(self, rows: np.ndarray) -> np.ndarray:
        """``K(x_rows, X)`` in the working dtype, shape (len(rows), n)."""
        return self.kernel.evaluate_scaled(self._Z_work[rows], self._Z_work)

    def conditional_block(self, candidates: np.ndarray) -> np.ndarray:
        """``K_JJ - V[:, J]^T V[:, J]``, the prior covariance of ``f_J`` given ``f_I``, [B, B]."""
        VJ = self.V[: self.m, candidates].astype(np.float64, copy=False)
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
        J, L_JJ = self._pivoted_block(candidates)
        if J.size == 0:
            return J
        m = self.m
        B = J.size
        V_I = self.V[:m]
        V_J = self._new_v_rows(J, L_JJ)
        # the sums over columns of steps 3-5 (greedygp._blocks, shared with the Dask shards)
        V_I_V_J, V_J_V_J, V_J_y = insertion_products(V_I, V_J, self._y_work)

        # 3. P = L_M^-1 (V V_J^T)                                               [m, B]
        L_M = self.L_M[:m, :m]
        P = solve_lower(L_M, V_I_V_J) if m else np.zeros((0, B))

        # 4. L_MJJ = chol(sn2 I + V_J V_J^T - P^T P)
        L_MJJ, _ = jittered_cholesky(self.noise_var * np.eye(B) + V_J_V_J - P.T @ P)

        # 5. b_J = L_MJJ^-1 (V_J y - P^T b)
        b_J = solve_lower(L_MJJ, V_J_y - P.T @ self.b[:m])

        # 6.-7. U_J = L_MJJ^-1 (V_J - Q^T V) with Q = L_M^-T P;  c += U_J^T b_J (and u2)
        Q = solve_upper_from_lower(L_M, P) if m else P
        track = self.track_u2 and self._u2_current
        update_mean(V_I, V_J, Q, L_MJJ, b_J, self.c, self._u2 if track else None)
        if not track:
            self._u2_current = False

        # 8. append the blocks to L_M and b (L, V, p, I were appended by _new_v_rows)
        end = m + B
        self.L_M[m:end, :m] = P.T
        self.L_M[m:end, m:end] = L_MJJ
        self.b[m:end] = b_J
        self.m = end
        return J

    def _pivoted_block(self, candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Step 1: ``L_JJ = chol(K_JJ - L_JI L_JI^T)``, pivots checked one at a time.

        A candidate whose conditional variance given ``I`` and the candidates kept
        before it falls below ``tol * sf2`` is dropped and marked unavailable.

        Returns
        -------
        kept : ndarray of int, shape (B',)
        L_JJ : ndarray of shape (B', B')
        """
        keep, L_JJ = pivoted_block_cholesky(
            self.conditional_block(candidates), self.variance_threshold
        )
        dropped = candidates[np.setdiff1d(np.arange(candidates.size), keep)]
        self.available[dropped] = False
        return candidates[keep], L_JJ

    def _new_v_rows(self, J: np.ndarray, L_JJ: np.ndarray) -> np.ndarray:
        """Step 2 for an accepted block, appending ``L``, ``V``, ``p`` and ``I``.

        ``V_J = L_JJ^-1 (K_{J,.} - L_JI V)`` [B, n] with ``L_JI = V[:, J]^T``; returns
        the view of ``V_J`` inside ``V``. ``self.m`` is not advanced.
        """
        m, B = self.m, J.size
        V_I = self.V[:m]
        L_JI = V_I[:, J].T.astype(np.float64)  # [B, m]
        V_J = new_v_rows(self.kernel, self._Z_work[J], self._Z_work, L_JI, L_JJ, V_I, self.p)
        end = m + B
        self.L[m:end, :m] = L_JI
        self.L[m:end, m:end] = L_JJ
        self.V[m:end] = V_J
        self.p[J] = 0.0
        self.active[m:end] = J
        self.available[J] = False
        return self.V[m:end]

    def rebuild(
        self,
        hyperparameters: Hyperparameters,
        block_size: int = 256,
        active: np.ndarray | None = None,
    ) -> None:
        """The current active points (same order) under ``hyperparameters``, in place.

        ``active`` (int array of shape (m',)), if given, replaces the current points:
        the EM's revert of a rejected M-step rebuilds the set it had before that step,
        including points the rejected hyperparameters dropped. Points the new
        hyperparameters make numerical duplicates are dropped, as :meth:`insert` would.
        Instead of the insertions' steps 3-7 per block, ``V`` is built block by block
        (step 2, ``n m^2`` flops over the whole set), then
        ``M = sn2 I + V V^T`` by one SYRK (``n m^2``), ``L_M = chol(M)``,
        ``b = L_M^-1 V y``, ``c = V^T L_M^-T b``: ``2 n m^2`` in all, against
        ``3 n m^2`` for inserting the same blocks. ``u2`` follows lazily.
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
        M, Vy = gram(self.V[:m], self._y_work)
        M[np.diag_indices(m)] += self.noise_var
        L_M, _ = jittered_cholesky(M)
        self.L_M[:m, :m] = np.tril(L_M)
        self.b[:m] = solve_lower(L_M, Vy)
        self.c[:] = self.V[:m].T @ solve_upper_from_lower(L_M, self.b[:m]).astype(self.dtype)
        self._u2_current = False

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
            + 0.5 * n * LOG_2PI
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


class RankOneContraction:
    """Sums over column chunks for the contraction of a weight ``W`` [m, n] with ``dK``.

    For a stationary kernel (:class:`greedygp.kernels.StationaryARD`) the gradients
    of ``sum_ij W_ij K_ij`` with respect to the hyperparameters and to the first
    argument's inputs need only ``E' 1`` [m], ``E' Z`` [m, d], ``(1^T E') Z^2`` [d]
    and ``sum_ij E_ij``, with ``E = W * K``, ``E' = W * K'`` (``K' = -2 dk/dr^2``;
    ``K' = K`` for SE) and ``Z = X / ell`` (see
    :meth:`StationaryARD.contract_hyper_gradient`).

    Two ways to add a chunk:

    * :meth:`add_weights`: the whole weight ``W_c`` [m, c] is given (the DTC
      gradient forms ``A^-1 K_c - a alpha_c^T`` by one GEMM);
    * :meth:`add`: ``W = W0 - u v^T`` with ``E0 = W0 * K`` given, the rank-one part
      summed without forming it: ``(u v^T * K) 1 = u * (K v)``,
      ``1^T (u v^T * K) = v * (K^T u)``, ``(u v^T * K) Z = u * (K (v Z))``.
      This path assumes ``K' = K`` (SE).

    Parameters
    ----------
    m, d : int
        Rows of ``E`` and input dimension.
    """

    def __init__(self, m: int, d: int):
        self.row = np.zeros(m)
        self.EZ = np.zeros((m, d))
        self.col_z2 = np.zeros(d)
        # sum_ij W_ij K_ij when K' is not K (the sf2 derivative); None: equal to row.sum()
        self.value_sum: float | None = None

    def add_weights(
        self, W: np.ndarray, K: np.ndarray, K_prime: np.ndarray, Z: np.ndarray
    ) -> None:
        """Add one chunk given its whole weight matrix; ``W`` is overwritten.

        Parameters
        ----------
        W : ndarray of shape (m, c)
            Weights in the working dtype; on return it holds ``E' = W * K'``.
        K : ndarray of shape (m, c)
        K_prime : ndarray of shape (m, c)
            ``K' = -2 dk/dr^2``; the same array as ``K`` for SE.
        Z : ndarray of shape (c, d)
            Scaled inputs of the chunk's columns, in the working dtype.
        """
        if K_prime is not K:
            # the sf2 derivative contracts W with K itself
            total = float(np.einsum("ij,ij->", W, K, dtype=np.float64))
            self.value_sum = (self.value_sum or 0.0) + total
        W *= K_prime  # the one place the contraction's input E' is formed
        d = Z.shape[1]
        # [E' Z, E' 1] from one product with [Z, 1]
        Z1 = np.empty((Z.shape[0], d + 1), dtype=Z.dtype)
        Z1[:, :d] = Z
        Z1[:, d] = 1.0
        EZ1 = (W @ Z1).astype(np.float64, copy=False)
        self.EZ += EZ1[:, :d]
        self.row += EZ1[:, d]
        col = W.sum(axis=0, dtype=np.float64)
        Z64 = Z.astype(np.float64, copy=False)
        self.col_z2 += col @ (Z64 * Z64)

    def add(
        self,
        E0: np.ndarray,
        K: np.ndarray,
        u: np.ndarray,
        v: np.ndarray,
        uK: np.ndarray,
        Z: np.ndarray,
    ) -> None:
        """Add one chunk of ``E = E0 - (u v^T) * K`` (SE: ``K' = K``).

        Parameters
        ----------
        E0 : ndarray of shape (m, c)
            ``W0 * K`` in the working dtype.
        K : ndarray of shape (m, c)
        u : ndarray of shape (m,)
        v : ndarray of shape (c,)
        uK : ndarray of shape (c,)
            ``K^T u`` (already computed by the caller).
        Z : ndarray of shape (c, d)
            Scaled inputs of the chunk's columns.
        """
        work = E0.dtype
        v_work = v.astype(work)
        col = E0.sum(axis=0, dtype=np.float64) - v * uK
        self.row += E0.sum(axis=1, dtype=np.float64)
        self.row -= u * (K @ v_work).astype(np.float64, copy=False)
        self.EZ += (E0 @ Z).astype(np.float64, copy=False)
        self.EZ -= u[:, None] * (K @ (v_work[:, None] * Z)).astype(np.float64, copy=False)
        Z64 = Z.astype(np.float64, copy=False)
        self.col_z2 += col @ (Z64 * Z64)

    def __iadd__(self, other: RankOneContraction) -> RankOneContraction:
        """Add the sums of ``other`` (the same m and d, other columns) to these."""
        self.row += other.row
        self.EZ += other.EZ
        self.col_z2 += other.col_z2
        if other.value_sum is not None:
            self.value_sum = (self.value_sum or 0.0) + other.value_sum
        return self

    def hyper_gradient(self, Z_I: np.ndarray) -> np.ndarray:
        """``[sum W dK/dlog ell_k (d), sum W dK/dlog sf2]``, shape (d + 1,); Z_I (m, d)."""
        g_ell = self.row @ (Z_I * Z_I) + self.col_z2 - 2.0 * np.einsum("ik,ik->k", Z_I, self.EZ)
        g_sf2 = self.row.sum() if self.value_sum is None else self.value_sum
        return np.concatenate([g_ell, [g_sf2]])

    def input_gradient(self, Z_I: np.ndarray, lengthscale: np.ndarray) -> np.ndarray:
        """Gradient with respect to the unscaled first-argument inputs, shape (m, d).

        ``-(X1 * (E' 1) - E' X2) / ell^2 = -(Z_I * (E' 1) - E' Z) / ell``.
        """
        return -(Z_I * self.row[:, None] - self.EZ) / lengthscale


def _weights_minus_rank_one(
    A_inv: np.ndarray,
    K: np.ndarray,
    a: np.ndarray,
    alpha: np.ndarray,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """``A_inv K - a alpha^T`` [m, c] by one GEMM that starts from ``-a alpha^T``.

    ``A_inv`` (m, m) is symmetric and ``K`` (m, c) C-ordered; BLAS sees the
    transposed problem ``K^T A_inv - alpha a^T`` on Fortran-ordered views, so
    nothing is copied and no [m, c] temporary besides the result is made; ``out``
    (m, c), C-ordered, holds the result when given.
    """
    W = np.multiply.outer(-a, alpha, out=out)  # [m, c], C order
    (gemm,) = blas_funcs(("gemm",), (K, A_inv))
    out = gemm(1.0, K.T, A_inv.T, beta=1.0, c=W.T, overwrite_c=1)
    return out.T


def _float32_or_float64(L: np.ndarray, signal_var: float, work: np.dtype) -> np.dtype:
    """``work`` if float32 can hold the active set whose ``chol(K_I)`` is ``L`` (m, m).

    The rule is :func:`greedygp._linalg.precision_for_factor` (shared with FITC):
    ``V = L^-1 K`` in float32 has errors that grow as the smallest conditional
    variance (pivot) ``p_min = min L_ii^2`` shrinks, and the gradient's weights
    amplify them further. Measured on real SARCOS (m = 200, n = 13,922): gradient
    relative errors of 1e-6 to 2e-3 for ``p_min >= 5e-5 sf2`` but 0.3-1.5 at
    ``p_min = 9e-7 sf2``, which ME's active sets reach at learned length scales.
    Below ``sqrt(eps32) sf2`` (3.4e-4 sf2, the smallest pivot a float32 state
    accepts) the evaluation runs in float64, with a ``RuntimeWarning``.
    """
    used = precision_for_factor(work, L, signal_var)
    if used == work:
        return work
    min_pivot = float(np.min(np.diag(L))) ** 2
    threshold = tolerances(work).variance * signal_var
    # at the user's call (of fit, or of negative_log_likelihood): inside a fit this runs
    # in an M-step's evaluation, which SciPy's L-BFGS-B calls back
    warn_at_caller(
        f"float32 cannot hold this active set: its smallest conditional variance "
        f"{min_pivot / signal_var:.1e} sf2 is below sqrt(eps32) = "
        f"{threshold / signal_var:.1e} sf2, where float32's L^-1 K loses the likelihood "
        "gradient; this NLL + gradient runs in float64",
        RuntimeWarning,
    )
    return used


def negative_log_likelihood(
    theta: np.ndarray,
    X: np.ndarray,
    y: np.ndarray,
    active: np.ndarray,
    *,
    chunk_size: int = 8192,
    cache_bytes: int = 2 << 30,
    dtype: np.dtype | str | None = None,
    active_inputs: np.ndarray | None = None,
    kernel_name: str = "se",
    thread_plan: ThreadPlan | None = None,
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
    ``tr Sigma^-1 = (n - m)/sn2 + tr M^-1``.

    Work per evaluation, in row chunks ``c``: **``4 n m^2`` flops** (plus
    ``O(n m d)`` for the kernel and the contraction and ``~3 m^3`` for the m x m
    matrices):

    1. pass 1: ``K_c = K_{I,c}``, ``V_c = L^-1 K_c`` (a triangular solve,
       ``m^2 c``) and ``M += V_c V_c^T`` (SYRK, ``m^2 c``);
    2. pass 2: ``W_c = A^-1 K_c - a alpha_c^T`` (one GEMM, ``2 m^2 c``, started
       from ``-a alpha_c^T`` so the rank-one part costs nothing) from the m x m
       ``A^-1 = R^T R``, ``R = L_M^-1 L^-1``; then ``E'_c = W_c * K'_c`` in place and
       its sums by one ``[m, c] x [c, d + 1]`` product
       (:meth:`RankOneContraction.add_weights`).

    The ``3 n m^2`` of a SYRK of ``K_{I,.}`` plus the pass-2 GEMM would need
    ``M = sn2 I + L^-1 (K K^T) L^-T``, which skips the solve but is unstable:
    ``K K^T`` carries rounding ``~eps |K| |K|^T`` and ``L^-1 ... L^-T`` amplifies it
    by up to ``1 / lambda_min(K_I)`` exactly where ``M ~ sn2``. Measured on real
    SARCOS (DoF 1, m = 1000 by ME, pivots down to ``1.5e-8 sf2``): that ``M``
    differed from ``sn2 I + V V^T`` by ``186 sn2`` and was indefinite
    (docs/benchmarks.md, "Roofline").

    Both passes are sums over the fixed row shards of
    :func:`greedygp._blocks.row_shards`, taken in shard order; the shards run on the
    cores ``thread_plan`` can borrow (:func:`greedygp._parallel.map_shards`), which
    leaves the result's bits unchanged.

    Memory is ``O(m^2 + chunk_size * m)`` per running shard (the shards' sums are
    added as they come) plus ``K_{I,.}`` itself (and ``K'`` for a kernel whose
    ``K' != K``) when it fits ``cache_bytes``; then pass 2 does not re-evaluate the
    kernel.

    Parameters
    ----------
    theta : ndarray of shape (d + 2,)
    X : ndarray of shape (n, d)
    y : ndarray of shape (n,)
    active : ndarray of int, shape (m,)
    chunk_size : int
    cache_bytes : int
        Keep ``K_{I,.}`` between the two passes if it fits in this many bytes.
    dtype : {"float64", "float32"} or None
        Precision of the n-sized products (``K_c``, ``V_c``, ``W_c``; default
        float64). The m x m matrices (``L``, ``M``, ``A^-1``), their factorisations
        and every sum over rows stay in float64. float32 is used only when the
        active set's smallest conditional variance is at least ``sqrt(eps32) sf2``;
        otherwise this evaluation runs in float64 with a ``RuntimeWarning``.
    active_inputs : ndarray of shape (m, d) or None
        Inducing inputs that are not rows of ``X`` (the online M-step on a row
        buffer); ``active`` then only gives ``m``. ``None``: ``X[active]``.
    kernel_name : str
        The covariance function (:data:`greedygp.kernels.KERNELS`), SE by default.
    thread_plan : ThreadPlan or None
        Where the row shards may borrow idle cores (``None``: one thread).

    Returns
    -------
    nll : float
    grad : ndarray of shape (d + 2,)
    """
    work = working_dtype(dtype)
    hyp = Hyperparameters.from_vector(theta, kernel_name)
    kernel = hyp.kernel()
    sn2 = hyp.noise_var
    n, d = X.shape
    active = np.asarray(active, dtype=np.intp)
    m = active.size
    if m == 0:
        raise ValueError("the active set is empty")
    X_I = np.asarray(X[active] if active_inputs is None else active_inputs, dtype=np.float64)
    Z_I = kernel.scale(X_I)
    K_I, K_I_prime = kernel.evaluate_scaled_with_derivative(Z_I, Z_I)
    L, _ = jittered_cholesky(K_I)
    if work != np.float64:
        work = _float32_or_float64(L, kernel.signal_var, work)
    y64 = np.asarray(y, dtype=np.float64)
    same_derivative = kernel.derivative_is_kernel
    keep = work.itemsize * m * n * (1 if same_derivative else 2) <= cache_bytes

    shards = row_shards(n)
    nll, L_M, b, caches = _nll_pass1(
        kernel, Z_I, L, X, y64, sn2, work, chunk_size, keep, shards, thread_plan
    )
    L_inv, A_inv, a = _nll_middle(L, L_M, b)  # the m x m matrices between the passes
    grad = np.zeros(d + 2)
    grad[: d + 1], alpha_sq = _nll_pass2(
        kernel, Z_I, A_inv, a, sn2, X, y64, work, chunk_size, caches, shards, thread_plan
    )
    grad[: d + 1] -= 0.5 * _nll_k_i_term(kernel, X_I, K_I, K_I_prime, L_inv, A_inv, a, sn2)
    grad[d + 1] = _nll_noise_gradient(L_M, sn2, n, m, alpha_sq)
    return float(nll), grad


def _nll_pass1(
    kernel: StationaryARD,
    Z_I: np.ndarray,
    L: np.ndarray,
    X: np.ndarray,
    y: np.ndarray,
    sn2: float,
    work: np.dtype,
    chunk_size: int,
    keep: bool,
    shards: list[slice],
    thread_plan: ThreadPlan | None,
) -> tuple[float, np.ndarray, np.ndarray, list]:
    """Pass 1 of :func:`negative_log_likelihood`: the NLL value and ``L_M``, ``b``.

    ``M = sn2 I + V V^T`` and ``V y`` are sums over the row shards, each from one sweep
    over its chunks (:func:`greedygp._blocks.nll_pass1_sums`, shared with the Dask
    shards), which also returns the shard's ``K_{I,.}`` cache for pass 2 when ``keep``.
    """
    n = X.shape[0]
    m = L.shape[0]

    def shard_sums(rows: slice) -> tuple[np.ndarray, np.ndarray, list | None]:
        return nll_pass1_sums(kernel, Z_I, L, X[rows], y[rows], work, chunk=chunk_size,
                              keep=keep)

    (M, Vy), caches = sum_in_order(map_shards(shard_sums, shards, thread_plan),
                                   collect_last=True)
    M[np.diag_indices(m)] += sn2
    L_M, _ = jittered_cholesky(M)
    b = solve_lower(L_M, Vy)
    yty = float(y @ y)
    nll = (
        0.5 * (n - m) * math.log(sn2)
        + np.sum(np.log(np.diag(L_M)))
        + (yty - b @ b) / (2.0 * sn2)
        + 0.5 * n * LOG_2PI
    )
    return nll, L_M, b, caches


def _nll_middle(
    L: np.ndarray, L_M: np.ndarray, b: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The m x m step between the passes: ``L^-1``, ``A^-1`` and ``a``.

    ``A^-1 = L^-T M^-1 L^-1 = R^T R`` with ``R = L_M^-1 L^-1`` (one SYRK), and
    ``a = L^-T L_M^-T b``.
    """
    L_inv = lower_inverse(L)
    R = solve_lower(L_M, L_inv)
    A_inv = R.T @ R  # SYRK
    a = solve_upper_from_lower(L, solve_upper_from_lower(L_M, b))
    return L_inv, A_inv, a


def _nll_pass2(
    kernel: StationaryARD,
    Z_I: np.ndarray,
    A_inv: np.ndarray,
    a: np.ndarray,
    sn2: float,
    X: np.ndarray,
    y: np.ndarray,
    work: np.dtype,
    chunk_size: int,
    caches: list,
    shards: list[slice],
    thread_plan: ThreadPlan | None,
) -> tuple[np.ndarray, float]:
    """Pass 2 of :func:`negative_log_likelihood`: ``<W_mn, dK_{I,.}/dtheta>`` and ``alpha^T alpha``.

    ``W_mn = A^-1 K - a alpha^T`` chunk by chunk (:func:`greedygp._blocks.nll_pass2_sums`,
    shared with the Dask shards), from each shard's pass-1 cache of ``K_{I,.}`` when it
    has one; the shards' sums are added in shard order.
    """

    def shard_sums(index: int) -> tuple[RankOneContraction, float]:
        rows = shards[index]
        cache, caches[index] = caches[index], None  # pass 2 empties it: free it as it goes
        return nll_pass2_sums(kernel, Z_I, A_inv, a, sn2, X[rows], y[rows], work,
                              chunk=chunk_size, cache=cache)

    (sums, alpha_sq), _ = sum_in_order(map_shards(shard_sums, range(len(shards)), thread_plan))
    return sums.hyper_gradient(Z_I), alpha_sq


def _nll_k_i_term(
    kernel: StationaryARD,
    X_I: np.ndarray,
    K_I: np.ndarray,
    K_I_prime: np.ndarray,
    L_inv: np.ndarray,
    A_inv: np.ndarray,
    a: np.ndarray,
    sn2: float,
) -> np.ndarray:
    """``<W_mm, dK_I/dtheta>`` over the kernel parameters, ``W_mm = K_I^-1 - sn2 A^-1 - a a^T``."""
    W_mm = gram_of_lower_inverse(L_inv) - sn2 * A_inv - np.outer(a, a)
    E_mm, E_mm_prime = kernel.weighted(W_mm, K_I, K_I_prime)
    return kernel.contract_hyper_gradient(E_mm, X_I, X_I, E_mm_prime)


def _nll_noise_gradient(L_M: np.ndarray, sn2: float, n: int, m: int, alpha_sq: float) -> float:
    """``dNLL/dlog sn2 = sn2/2 (tr Sigma^-1 - alpha^T alpha)``, ``tr M^-1 = ||L_M^-1||_F^2``."""
    trace_m_inv = float(np.sum(lower_inverse(L_M) ** 2))
    trace_sigma_inv = (n - m) / sn2 + trace_m_inv
    return 0.5 * sn2 * (trace_sigma_inv - alpha_sq)
