"""FITC sparse GP regression (Snelson & Ghahramani 2006), the paper's main baseline.

DESIGN §5. ``m`` pseudo-inputs ``Z`` [m, d] (not tied to training rows) and the kernel's
hyperparameters (any stationary ARD kernel of :mod:`greedygp.kernels`) are optimized
jointly on the FITC marginal likelihood

    p(y) = N(y | 0, C),    C = Q + Λ,    Q = K_nm K_mm^-1 K_mn,
    Λ = diag(K_nn - Q) + sn2 I                               (diagonal, n entries).

Notation (all computed in row chunks of the training set, never an n×n matrix):

=========  =========  ============================================================
symbol     shape      meaning
=========  =========  ============================================================
``L``      [m, m]     ``chol(K_mm + j sf2 I)`` with a fixed relative jitter ``j``
``V``      [m, n]     ``L^-1 K_mn``
``lam``    [n]        ``λ_j = sf2 - ||V[:, j]||^2 + sn2`` (the diagonal of Λ)
``V~``     [m, n]     ``V Λ^-1/2`` (what the code keeps);  ``y~ = Λ^-1/2 y`` [n]
``A``      [m, m]     ``I + V Λ^-1 V^T = I + V~ V~^T``;  ``L_A = chol(A)``
``r``      [m]        ``V Λ^-1 y = V~ y~``;  ``β = L_A^-1 r``
``γ``      [m]        ``A^-1 r = L_A^-T β``
``α``      [n]        ``C^-1 y = Λ^-1 (y - V^T γ) = Λ^-1/2 α~``, ``α~ = y~ - V~^T γ``
=========  =========  ============================================================

Negative log marginal likelihood (matrix determinant lemma and Woodbury):

    NLL = ½ Σ_j log λ_j + Σ_i log L_A[i, i] + ½ (y^T Λ^-1 y - β^T β) + n/2 log 2π.

Gradient. With ``W = C^-1 - α α^T``, ``dNLL = ½ tr(W dC)``; write ``w = diag(W)``,
``W~ = W - diag(w)`` and ``B = K_mm^-1 K_mn = L^-T V``. Because ``dC = dQ +
diag(dK_nn - dQ) + dsn2 I``,

    dNLL = Σ_ij (W_mn)_ij d(K_mn)_ij + Σ_ij (W_mm)_ij d(K_mm)_ij + ½ Σ_j w_j (d(K_nn)_jj + dsn2)

with the two weight matrices

    W_mn = B W~ = L^-T [A^-1 V Λ^-1 - V diag(w)] - (Bα) α^T                    [m, n]
    W_mm = -½ B W~ B^T = -½ (L^-T (I - A^-1 - V diag(w) V^T) L^-1 - (Bα)(Bα)^T)  [m, m]

using ``B C^-1 = L^-T A^-1 V Λ^-1`` and ``B C^-1 B^T = L^-T (I - A^-1) L^-1``;
``diag(C^-1)_j = 1/λ_j - V_j^T A^-1 V_j / λ_j^2`` and ``Bα = L^-T (r - A γ + γ)``
(since ``V α = r - (A - I) γ``).

In the scaled columns, with ``q~_j = V~_j^T A^-1 V~_j`` and ``t_j = q~_j + α~_j^2 >= 0``,
``w_j = (1 - t_j) / λ_j``, so the ``w``-weighted Gram matrix is one SYRK with
non-negative weights, ``V diag(w) V^T = (A - I) - Σ_j t_j V~_j V~_j^T``, and

    W_mn = L^-T [(A^-1 V~ - V~ diag(1 - t) - b α~^T) Λ^-1/2],   b = r - A γ + γ
    W_mm = -½ (L^-T (2 I - A - A^-1 + Σ_j t_j V~_j V~_j^T) L^-1 - (Bα)(Bα)^T)

(the rank-one part of ``W_mn`` goes through the same triangular solve). Both weights
are contracted against the kernel's derivatives by the kernel's own
:meth:`~greedygp.kernels.StationaryARD.weighted` (``E = W * K``, ``E' = W * K'``),
:meth:`~greedygp.kernels.StationaryARD.contract_hyper_gradient` and
:meth:`~greedygp.kernels.StationaryARD.contract_input_gradient` (the latter twice
for ``K_mm``, whose both arguments are ``Z``), chunk by chunk; ``K'`` is formed only
by :meth:`~greedygp.kernels.StationaryARD.evaluate_scaled_with_derivative` (for SE
it is ``K`` itself). One evaluation costs ``6 n m^2`` flops plus ``O(m^3 + n m d)``
(:func:`fitc_nll_and_grad`) and O(m^2 + chunk·m) memory, plus ``K_mn`` and ``V~``
when they fit the cache budget, which saves recomputing ``V~``.

Prediction at ``x*`` with ``k = k(Z, x*)``: mean ``k^T a`` with ``a = L^-T γ``;
latent variance ``sf2 - ||L^-1 k||^2 + ||L_A^-1 L^-1 k||^2``. This is the model-file
formula ``sf2 - ||L^-1 k||^2 + sn2 ||L_M^-1 L^-1 k||^2`` with ``L_M = sqrt(sn2) L_A``,
which is how :meth:`greedygp.FITCRegressor.save` stores it (``chol_active = L``,
``chol_m = sqrt(sn2) L_A``, ``active_inputs = Z``, ``alpha = a``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import lapack

from ._blocks import row_shards, shard_chunks
from ._linalg import (
    jittered_cholesky,
    precision_for_factor,
    solve_lower,
    solve_upper_from_lower,
    tolerances,
    working_dtype,
)
from ._optimize import (
    LOG_2PI,
    Evaluation,
    EvaluationLog,
    OptimizerRecord,
    OptimizerStateStore,
    argument_digest,
    guarded,
    hyperparameter_bounds,
    logged_evaluation,
    minimize_lbfgsb,
)
from ._parallel import ThreadPlan, map_shards, sum_in_order
from ._warnings import warn_at_caller
from .dtc import RankOneContraction
from .kernels import Hyperparameters
from .predictor import OutputPredictor

__all__ = ["FITCState", "fitc_fit_state", "fitc_nll", "fitc_nll_and_grad"]

#: fixed jitter on K_mm relative to sf2; part of the model (so the gradient is exact)
KMM_JITTER = 1e-8

#: largest K_mn and V (m×n each, working dtype) kept between the two passes, in bytes
_CACHE_BYTES = 2 << 30

@dataclass
class _Pass1:
    """Quantities of the first pass over the data (see the module docstring)."""

    L: np.ndarray  # chol(K_mm + j sf2 I)            [m, m]
    L_A: np.ndarray  # chol(I + V~ V~^T)              [m, m]
    A: np.ndarray  # I + V~ V~^T = I + V Λ^-1 V^T     [m, m]
    r: np.ndarray  # V~ y~ = V Λ^-1 y                 [m]
    beta: np.ndarray  # L_A^-1 r                      [m]
    lam: np.ndarray  # λ                              [n]
    yLy: float  # y^T Λ^-1 y = ||y~||^2
    # per row shard, per chunk (K_c, K'_c, V~_c); K'_c is K_c itself when K' = K (SE)
    cache: list[list[Any]] | None
    work: np.dtype  # the dtype the n-sized products ran in
    K_mm: np.ndarray  # K(Z, Z) without jitter       [m, m]
    Kp_mm: np.ndarray  # K'(Z, Z) (K_mm itself for SE)  [m, m]
    Z_scaled: np.ndarray  # Z / ell in the working dtype  [m, d]


def _first_pass(
    hyp: Hyperparameters,
    Z: np.ndarray,
    X: np.ndarray,
    y: np.ndarray,
    chunk_size: int,
    cache_bytes: int,
    work: np.dtype,
    thread_plan: ThreadPlan | None = None,
) -> _Pass1:
    kern = hyp.kernel()
    sf2, sn2 = hyp.signal_var, hyp.noise_var
    m, n = Z.shape[0], X.shape[0]
    # L = chol(K_mm + j sf2 I): the fixed jitter is part of the model
    K_mm, Kp_mm = kern.evaluate_with_derivative(Z, Z)
    L, _ = jittered_cholesky(K_mm + (KMM_JITTER * sf2) * np.eye(m))
    work = precision_for_factor(work, L, sf2)
    # K_mn (and K'_mn unless it is K_mn) and V~ kept for the gradient pass if they fit
    per_chunk_arrays = 2 if kern.derivative_is_kernel else 3
    keep = 0 < per_chunk_arrays * m * n * work.itemsize <= cache_bytes
    L_work = L.astype(work)
    Z_scaled = kern.scale(Z).astype(work)
    lam = np.empty(n)
    y64 = np.asarray(y, dtype=np.float64)

    def shard_sums(shard: slice) -> tuple[np.ndarray, np.ndarray, list[Any]]:
        A_s, r_s = np.zeros((m, m)), np.zeros(m)
        cache_s: list[Any] = []  # filled when keep
        for sl in shard_chunks(shard, chunk_size):
            Z_c = _scaled(kern, X[sl], work)
            if keep:
                # the gradient pass needs K' too (for SE it is K, no copy)
                K_c, Kp_c = kern.evaluate_scaled_with_derivative(Z_scaled, Z_c)
            else:
                K_c = Kp_c = kern.evaluate_scaled(Z_scaled, Z_c)
            # V_c = L^-1 K_c (TRSM)
            V_c = solve_lower(L_work, K_c)
            # λ_j = sf2 - ||V_j||^2 + sn2 (diag(K - Q) >= 0 up to rounding: clip)
            lam_c = np.maximum(sf2 - np.einsum("ij,ij->j", V_c, V_c, dtype=np.float64), 0.0)
            lam_c += sn2
            lam[sl] = lam_c  # each shard writes its own rows
            # V~_c = V_c Λ_c^-1/2 in place;  A += V~_c V~_c^T (SYRK),  r += V~_c y~_c
            s_c = 1.0 / np.sqrt(lam_c)
            V_c *= s_c.astype(work)
            A_s += V_c @ V_c.T
            r_s += (V_c @ (y64[sl] * s_c).astype(work)).astype(np.float64, copy=False)
            if keep:
                cache_s.append((K_c, Kp_c, V_c))
        return A_s, r_s, cache_s

    # sums over the fixed row shards, in their order: the same bits on any threads
    (A, r), shard_caches = sum_in_order(map_shards(shard_sums, row_shards(n), thread_plan),
                                        collect_last=True)
    cache = shard_caches if keep else None
    A[np.diag_indices(m)] += 1.0
    L_A, _ = jittered_cholesky(A)
    beta = solve_lower(L_A, r)
    yLy = float(np.sum(y64 * y64 / lam))
    return _Pass1(L, L_A, A, r, beta, lam, yLy, cache, work, K_mm, Kp_mm, Z_scaled)


def _warn_ran_in_float64(requested: np.dtype, what: str) -> None:
    # attributed to the user's call (of fit, or of fitc_nll): from an optimiser
    # evaluation, a fixed stacklevel pointed into SciPy's L-BFGS-B, which calls it back
    warn_at_caller(
        f"{what} ran in float64 instead of {requested.name}: K_mm is too ill-conditioned "
        f"(smallest Cholesky pivot below sqrt(eps) sf2 = "
        f"{tolerances(requested).variance:.1e} sf2)",
        RuntimeWarning,
    )


def _inverse_from_cholesky(L: np.ndarray) -> np.ndarray:
    """``(L L^T)^-1`` [m, m] from the lower Cholesky factor ``L`` [m, m] (LAPACK potri,
    ``2 m^3 / 3`` flops; a solve with the identity and a product would take ``3 m^3``)."""
    inv, info = lapack.dpotri(L, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"potri failed (info={info}): the factor is singular")
    return np.tril(inv) + np.tril(inv, -1).T


def _inverse_transpose_congruence(L: np.ndarray, S: np.ndarray) -> np.ndarray:
    """``L^-T S L^-1`` [m, m] for lower-triangular ``L`` and symmetric ``S`` [m, m].

    LAPACK sygst computes ``N^-1 S' N^-T`` for a lower ``N`` in ``m^3`` flops (two
    triangular solves take ``2 m^3``). With the reversal ``J``, ``N = J L^T J`` is
    lower triangular and ``J (L^-T S L^-1) J = N^-1 (J S J) N^-T``.
    """
    N = np.ascontiguousarray(L.T[::-1, ::-1])
    out, info = lapack.dsygst(np.asfortranarray(S[::-1, ::-1]), N, itype=1, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"sygst failed (info={info})")
    lower = np.tril(out)
    return (lower + np.tril(lower, -1).T)[::-1, ::-1]


def _scaled(kern, X: np.ndarray, work: np.dtype) -> np.ndarray:
    """``X / ell`` computed in float64, then stored in the working dtype, (c, d)."""
    return kern.scale(np.asarray(X, dtype=np.float64)).astype(work, copy=False)


def _nll_from_pass(p: _Pass1, n: int) -> float:
    # NLL = ½ Σ log λ + Σ log diag L_A + ½ (y^T Λ^-1 y - β^T β) + n/2 log 2π
    return float(
        0.5 * np.sum(np.log(p.lam))
        + np.sum(np.log(np.diag(p.L_A)))
        + 0.5 * (p.yLy - p.beta @ p.beta)
        + 0.5 * n * LOG_2PI
    )


def real_array(name: str, value: Any) -> np.ndarray:
    """``value`` as a float64 array; ``ValueError`` naming ``name`` unless it holds real
    numbers (a complex array would lose its imaginary part, a string one fail later)."""
    try:
        array = np.asarray(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an array of real numbers") from None
    if array.dtype.kind not in "biuf":
        raise ValueError(f"{name} must hold real numbers, got dtype {array.dtype}")
    return array.astype(np.float64, copy=False)


def _check_problem(
    hyp: Hyperparameters, Z: Any, X: Any, y: Any, chunk_size: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``Z`` (m, d), ``X`` (n, d) and ``y`` (n,) as float64 arrays, checked.

    ``ValueError`` naming the problem for what would otherwise fail deep inside (or
    give a number): shapes that do not fit, no pseudo-input, length scales for
    another ``d``, values that are not finite, a ``chunk_size`` below 1.
    """
    Z, X, y = (real_array(name, value) for name, value in (("Z", Z), ("X", X), ("y", y)))
    if Z.ndim != 2 or X.ndim != 2 or Z.shape[1] != X.shape[1]:
        raise ValueError(f"Z {Z.shape} and X {X.shape} must be 2-D with the same columns")
    if y.shape != (X.shape[0],):
        raise ValueError(f"y must have shape ({X.shape[0]},), got {y.shape}")
    if Z.shape[0] == 0:
        raise ValueError("FITC needs at least one pseudo-input, Z has 0 rows")
    if hyp.n_features != X.shape[1]:
        raise ValueError(
            f"the hyperparameters have {hyp.n_features} length scales for inputs of "
            f"{X.shape[1]} columns"
        )
    for name, A in (("Z", Z), ("X", X), ("y", y)):
        if not np.all(np.isfinite(A)):
            raise ValueError(f"{name} contains NaN or infinity")
    if isinstance(chunk_size, (bool, np.bool_)) or not isinstance(chunk_size, (int, np.integer)):
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    return Z, X, y


def fitc_nll(
    hyp: Hyperparameters,
    Z: np.ndarray,
    X: np.ndarray,
    y: np.ndarray,
    *,
    chunk_size: int = 4096,
    dtype: np.dtype | str | None = None,
) -> float:
    """FITC negative log marginal likelihood ``-log N(y | 0, Q + Λ)``.

    One pass over the rows, ``2 n m^2`` flops (``V_c`` by TRSM, ``A`` by SYRK).

    Parameters
    ----------
    hyp : Hyperparameters
        Kernel and noise hyperparameters (d length scales).
    Z : ndarray of shape (m, d)
        Pseudo-inputs.
    X : ndarray of shape (n, d)
        Training inputs.
    y : ndarray of shape (n,)
        Training targets.
    chunk_size : int
        Rows of ``X`` processed at a time.
    dtype : {"float64", "float32"} or None
        Precision of the n-sized products (default float64); m x m matrices,
        factorisations and sums over rows stay float64. float32 runs only while
        ``p_min >= sqrt(eps32) sf2`` (``p_min``: the smallest Cholesky pivot of
        ``K_mm``; :func:`greedygp._linalg.precision_for_factor`); otherwise
        float64, with a ``RuntimeWarning``.

    Returns
    -------
    float

    Raises
    ------
    ValueError
        Shapes that do not fit, no pseudo-input, length scales for another ``d``,
        a value that is not finite, or ``chunk_size`` below 1.
    """
    Z, X, y = _check_problem(hyp, Z, X, y, chunk_size)
    work = working_dtype(dtype)
    p = _first_pass(hyp, Z, X, y, chunk_size, 0, work)
    if p.work != work:
        _warn_ran_in_float64(work, "the FITC NLL")
    return _nll_from_pass(p, X.shape[0])


def fitc_nll_and_grad(
    hyp: Hyperparameters,
    Z: np.ndarray,
    X: np.ndarray,
    y: np.ndarray,
    *,
    chunk_size: int = 4096,
    dtype: np.dtype | str | None = None,
    cache_bytes: int = _CACHE_BYTES,
) -> tuple[float, np.ndarray, np.ndarray]:
    """FITC NLL with its analytic gradient (module docstring for the formulas).

    Work per evaluation, per row chunk ``c`` of ``X``; a TRSM or SYRK with an
    ``[m, c]`` operand counts ``m^2 c`` flops, a GEMM ``[m, m] x [m, c]`` ``2 m^2 c``:

    * pass 1: ``V_c = L^-1 K_c`` (TRSM), ``A += V~_c V~_c^T`` (SYRK);
    * pass 2: ``H_c = A^-1 V~_c`` (GEMM), ``Σ_j t_j V~_j V~_j^T`` (SYRK),
      ``W_c = L^-T T_c`` (TRSM),

    ``6 n m^2`` in all, plus ``n m^2`` when ``K_mn`` and ``V~`` do not fit
    ``cache_bytes`` and pass 2 recomputes ``V~_c``; the kernel evaluations and the
    contractions with the inputs add ``O(n m d)``. Why not fewer: pass 1 must form
    ``V`` (``λ`` needs ``||V_j||^2``) and ``A`` before anything of pass 2 is known;
    pass 2 needs ``L^-T`` applied to an ``[m, n]`` matrix (the contraction is
    elementwise with ``K``), ``A^-1 V`` inside it (``C^-1``'s Woodbury term) and
    one ``w``-weighted Gram matrix of ``V`` (``d diag(Q)``). The cheaper routes go
    through ``K K^T`` and ``L^-1 ... L^-T``, which amplify rounding by ``1 / p_min``
    (docs/benchmarks.md, "Roofline").

    Parameters
    ----------
    hyp : Hyperparameters
        Kernel and noise hyperparameters (d length scales).
    Z : ndarray of shape (m, d)
        Pseudo-inputs.
    X : ndarray of shape (n, d)
        Training inputs.
    y : ndarray of shape (n,)
        Training targets.
    chunk_size : int
        Rows of ``X`` processed at a time.
    dtype : {"float64", "float32"} or None
        Precision of the n-sized products (default float64); m x m matrices, their
        factorisations and every sum over rows stay float64. float32 runs only while
        ``p_min >= sqrt(eps32) sf2`` (``p_min``: the smallest Cholesky pivot of
        ``K_mm``; :func:`greedygp._linalg.precision_for_factor`), the regime where
        the gradient keeps about three digits; otherwise the evaluation runs in
        float64, with a ``RuntimeWarning``.
    cache_bytes : int
        Keep ``K_mn`` (and ``K'_mn`` unless it is ``K_mn``) and ``V~`` between the
        passes if they fit in this many bytes.

    Returns
    -------
    nll : float
    grad_theta : ndarray of shape (d + 2,)
        ``dNLL / d[log ell, log sf2, log sn2]``.
    grad_Z : ndarray of shape (m, d)
        ``dNLL / dZ``.

    Raises
    ------
    ValueError
        Shapes that do not fit, no pseudo-input, length scales for another ``d``,
        a value that is not finite, or ``chunk_size`` below 1.
    """
    Z, X, y = _check_problem(hyp, Z, X, y, chunk_size)
    work = working_dtype(dtype)
    nll, grad_theta, grad_Z, used = _nll_and_grad(hyp, Z, X, y, chunk_size, work, cache_bytes)
    if used != work:
        _warn_ran_in_float64(work, "the FITC NLL and gradient")
    return nll, grad_theta, grad_Z


def _nll_and_grad(
    hyp: Hyperparameters,
    Z: np.ndarray,
    X: np.ndarray,
    y: np.ndarray,
    chunk_size: int,
    work: np.dtype,
    cache_bytes: int,
    thread_plan: ThreadPlan | None = None,
) -> tuple[float, np.ndarray, np.ndarray, np.dtype]:
    """:func:`fitc_nll_and_grad` and the dtype its n-sized products ran in.

    Both passes are sums over the fixed row shards of
    :func:`greedygp._blocks.row_shards` in shard order, run on the cores
    ``thread_plan`` can borrow (:func:`greedygp._parallel.map_shards`); the result
    does not depend on how many.
    """
    kern = hyp.kernel()
    sf2, sn2 = hyp.signal_var, hyp.noise_var
    m, n, d = Z.shape[0], X.shape[0], X.shape[1]
    p = _first_pass(hyp, Z, X, y, chunk_size, cache_bytes, work, thread_plan)
    work = p.work
    nll = _nll_from_pass(p, n)
    y64 = np.asarray(y, dtype=np.float64)

    eye = np.eye(m)
    # A^-1 from L_A (LAPACK potri): A >= I is well conditioned, and a GEMM with A^-1
    # runs at twice the rate of the two triangular solves it replaces
    A_inv = _inverse_from_cholesky(p.L_A)
    A_inv_work = A_inv.astype(work)
    L_work = p.L.astype(work)
    # γ = A^-1 r = L_A^-T β;  Bα = L^-T b with b = r - A γ + γ (V α = r - (A - I) γ)
    gamma = solve_upper_from_lower(p.L_A, p.beta)
    gamma_work = gamma.astype(work)
    b = p.r - p.A @ gamma + gamma
    b_work = b.astype(work)
    B_alpha = solve_upper_from_lower(p.L, b)

    shards = row_shards(n)

    def shard_sums(index: int) -> tuple[RankOneContraction, np.ndarray, float]:
        sums = RankOneContraction(m, d)  # Σ W_mn dK_mn, through E' = W * K'
        T_sum = np.zeros((m, m))  # Σ_j t_j V~_j V~_j^T
        sum_w = 0.0
        cache_s = None
        if p.cache is not None:
            cache_s, p.cache[index] = p.cache[index], []  # freed as the pass goes
        for ci, sl in enumerate(shard_chunks(shards[index], chunk_size)):
            lam_c = p.lam[sl]
            s_c = 1.0 / np.sqrt(lam_c)
            Z_c = _scaled(kern, X[sl], work)
            if cache_s is not None:
                K_c, Kp_c, Vt_c = cache_s[ci]
                cache_s[ci] = None
            else:
                K_c, Kp_c = kern.evaluate_scaled_with_derivative(p.Z_scaled, Z_c)
                Vt_c = solve_lower(L_work, K_c)
                Vt_c *= s_c.astype(work)
            # α~_c = y~_c - V~_c^T γ (α = Λ^-1/2 α~)
            alpha_t = y64[sl] * s_c - (gamma_work @ Vt_c).astype(np.float64, copy=False)
            # H_c = A^-1 V~_c (GEMM);  q~_j = V~_j^T A^-1 V~_j
            H_c = A_inv_work @ Vt_c
            q_t = np.einsum("ij,ij->j", Vt_c, H_c, dtype=np.float64)
            # w_j = 1/λ_j - V_j^T A^-1 V_j / λ_j^2 - α_j^2 = ω_j / λ_j with ω = 1 - t,
            # t = q~ + α~^2 >= 0:  Σ w_j V_j V_j^T = (A - I) - Σ t_j V~_j V~_j^T (one SYRK)
            t_c = q_t + alpha_t**2
            omega = 1.0 - t_c
            sum_w += float(np.sum(omega * s_c * s_c))
            Vs = Vt_c * np.sqrt(t_c).astype(work)
            T_sum += Vs @ Vs.T
            del Vs
            # W_mn[:, c] = L^-T T_c with T_c = (H_c - V~_c diag(ω) - b α~^T) Λ_c^-1/2:
            # the rank-one term of W_mn, (Bα) α^T, goes through the same solve
            H_c -= Vt_c * omega.astype(work)
            H_c -= np.outer(b_work, alpha_t.astype(work))
            H_c *= s_c.astype(work)
            W_c = solve_upper_from_lower(L_work, H_c)
            del H_c, Vt_c
            sums.add_weights(W_c, K_c, Kp_c, Z_c)
            del W_c, K_c, Kp_c
        return sums, T_sum, sum_w

    (sums, T_sum, sum_w), _ = sum_in_order(
        map_shards(shard_sums, range(len(shards)), thread_plan)
    )
    Z_I = kern.scale(np.asarray(Z, dtype=np.float64))
    g_kern = sums.hyper_gradient(Z_I)
    g_Z = sums.input_gradient(Z_I, kern.lengthscale)

    # W_mm = -½ (L^-T S L^-1 - (Bα)(Bα)^T) with S = I - A^-1 - Σ w_j V_j V_j^T
    #      = 2 I - A - A^-1 + Σ t_j V~_j V~_j^T
    S = 2.0 * eye - p.A - A_inv + T_sum
    W_mm = -0.5 * (_inverse_transpose_congruence(p.L, S) - np.outer(B_alpha, B_alpha))
    E_mm, Ep_mm = kern.weighted(W_mm, p.K_mm, p.Kp_mm)
    g_kern += kern.contract_hyper_gradient(E_mm, Z, Z, Ep_mm)
    # the fixed jitter j sf2 I in K_mm also scales with sf2
    g_kern[d] += KMM_JITTER * sf2 * float(np.trace(W_mm))
    # K_mm depends on Z through both arguments: twice the first-argument term
    g_Z += 2.0 * kern.contract_input_gradient(Ep_mm, Z, Z)
    # ½ Σ_j w_j (dK_jj + dsn2): dK_jj/dlog sf2 = sf2, dsn2/dlog sn2 = sn2
    g_kern[d] += 0.5 * sf2 * sum_w
    g_noise = 0.5 * sn2 * sum_w
    return nll, np.concatenate([g_kern, [g_noise]]), g_Z, work


@dataclass
class FITCState:
    """What prediction needs for one output (standardized units).

    Attributes
    ----------
    hyperparameters : Hyperparameters
    inducing_inputs : ndarray of shape (m, d)
        ``Z``.
    alpha : ndarray of shape (m,)
        ``a = L^-T A^-1 V Λ^-1 y``; mean is ``k(x*, Z) a``.
    chol_active : ndarray of shape (m, m)
        ``L = chol(K_mm + j sf2 I)``.
    chol_a : ndarray of shape (m, m)
        ``L_A = chol(I + V Λ^-1 V^T)``.
    nll : float
        FITC NLL at these parameters.
    """

    hyperparameters: Hyperparameters
    inducing_inputs: np.ndarray
    alpha: np.ndarray
    chol_active: np.ndarray
    chol_a: np.ndarray
    nll: float

    def predictor(self, y_mean: float = 0.0, y_scale: float = 1.0) -> OutputPredictor:
        """The state as the one prediction path holds it (:mod:`greedygp.predictor`).

        ``L_M = sqrt(sn2) L_A`` turns the DTC variance formula into FITC's latent
        variance ``sf2 - ||L^-1 k||^2 + ||L_A^-1 L^-1 k||^2``.
        """
        return OutputPredictor(
            hyperparameters=self.hyperparameters,
            active_inputs=self.inducing_inputs,
            alpha=self.alpha,
            chol_active=self.chol_active,
            chol_m=np.sqrt(self.hyperparameters.noise_var) * self.chol_a,
            y_mean=y_mean,
            y_scale=y_scale,
        )


def fitc_fit_state(
    hyp: Hyperparameters, Z: np.ndarray, X: np.ndarray, y: np.ndarray, *, chunk_size: int = 4096
) -> FITCState:
    """Prediction state for fixed ``hyp`` and pseudo-inputs ``Z`` (one pass over X).

    Parameters
    ----------
    hyp : Hyperparameters
        Kernel and noise hyperparameters (d length scales).
    Z : ndarray of shape (m, d)
        Pseudo-inputs.
    X : ndarray of shape (n, d)
        Training inputs.
    y : ndarray of shape (n,)
        Training targets.
    chunk_size : int
        Rows of ``X`` processed at a time.

    Returns
    -------
    FITCState

    Raises
    ------
    ValueError
        Shapes that do not fit, no pseudo-input, length scales for another ``d``,
        a value that is not finite, or ``chunk_size`` below 1.
    """
    Z, X, y = _check_problem(hyp, Z, X, y, chunk_size)
    p = _first_pass(hyp, Z, X, y, chunk_size, 0, np.dtype(np.float64))
    # a = L^-T γ = L^-T L_A^-T β
    alpha = solve_upper_from_lower(p.L, solve_upper_from_lower(p.L_A, p.beta))
    return FITCState(hyp, Z.copy(), alpha, p.L, p.L_A, _nll_from_pass(p, X.shape[0]))


def _optimize_one(
    X: np.ndarray,
    y: np.ndarray,
    hyp0: Hyperparameters,
    Z0: np.ndarray,
    n_steps: int,
    optimize_inducing: bool,
    chunk_size: int,
    callback: Callable[[dict], None] | None,
    output: int,
    dtype: str = "float64",
    evaluation_log: EvaluationLog | None = None,
    thread_plan: ThreadPlan | None = None,
    record: OptimizerRecord | None = None,
    state_store: OptimizerStateStore | None = None,
) -> tuple[Hyperparameters, np.ndarray, list[float]]:
    """L-BFGS-B on the FITC NLL over ``theta`` (and ``Z`` if ``optimize_inducing``).

    ``thread_plan`` lends each evaluation's row shards idle cores; ``record`` counts
    the run (none with ``n_steps=0``).

    ``evaluation_log`` answers the evaluations it holds, keyed by the digest of
    the argument and the working precision, with the precision each one ran in,
    so that a resumed optimisation switches from float32 to float64 at the same
    evaluation (:func:`greedygp._optimize.logged_evaluation`). ``state_store``
    keeps L-BFGS-B's state (with the working precision and the NLL trace), so that
    a resumed optimisation goes on from its last saved iteration without the
    evaluations before it (:func:`greedygp._optimize.minimize_lbfgsb`).

    Returns
    -------
    hyperparameters : Hyperparameters
    Z : ndarray of shape (m, d)
    trace : list of float
        The NLL at every evaluation.
    """
    m, d = Z0.shape
    n_theta = d + 2
    trace: list[float] = []
    precision = dtype
    # the evaluation (1-based) from which float32 gave way to float64, if it did
    switched_at: list[int] = []

    def unpack(v: np.ndarray) -> tuple[Hyperparameters, np.ndarray]:
        hyp = hyp0.with_vector(v[:n_theta])  # keeps the kernel's name
        Z = v[n_theta:].reshape(m, d) if optimize_inducing else Z0
        return hyp, Z

    def fun(v: np.ndarray) -> tuple[float, np.ndarray]:
        nonlocal precision
        hyp, Z = unpack(v)

        def compute() -> Evaluation:
            nll, g_t, g_Z, used = _nll_and_grad(
                hyp, Z, X, y, chunk_size, np.dtype(precision), _CACHE_BYTES, thread_plan
            )
            g = np.concatenate([g_t, g_Z.ravel()]) if optimize_inducing else g_t
            return Evaluation(float(nll), g, state={"work": used.name})

        # a degenerate trial point raises LinAlgError; minimize_lbfgsb's guard turns
        # it into (inf, 0) so that the line search backs off
        done = logged_evaluation(
            evaluation_log, argument_digest(v, precision.encode()), compute
        )
        nll, g, used = done.value, done.gradient, np.dtype(done.state["work"])
        if used.name != precision:
            # K_mm became too ill-conditioned for float32: the remaining evaluations
            # of this output run in float64 too, so that the objective stays one function
            _warn_ran_in_float64(
                np.dtype(precision),
                f"output {output}'s FITC optimisation from evaluation {len(trace) + 1} on",
            )
            switched_at[:] = [len(trace) + 1]
            precision = used.name
        trace.append(nll)
        if callback is not None:
            callback({"output": output, "evaluation": len(trace), "nll": nll})
        return nll, g

    v0 = np.concatenate([hyp0.to_vector(), Z0.ravel()]) if optimize_inducing else hyp0.to_vector()
    bounds: list[tuple[float | None, float | None]] = list(hyperparameter_bounds(d))
    if optimize_inducing:
        bounds += [(None, None)] * (m * d)
    v = v0
    if n_steps > 0:
        # In float32, the start is checked first (the run's first evaluation, at v0):
        # where float32 fails there, the whole run is float64. The check is made at the
        # optimiser's first call, not before the run, so that a run that goes on from a
        # saved state (which holds the precision) skips it with the evaluations before
        # the state: made before the run, it would ask a compacted log for its first
        # record and drop every record after the state.
        start_checked = precision == "float64"

        def objective(v: np.ndarray) -> tuple[float, np.ndarray]:
            nonlocal precision, start_checked
            if not start_checked:
                start_checked = True
                start = guarded(fun)(v0)
                if not math.isfinite(start[0]):
                    # float32 sums could not hold A (or L) positive definite at the start
                    warn_at_caller(
                        f"the {precision} FITC NLL failed at the starting point (a Gram "
                        "matrix not positive definite in single precision); this output "
                        "is optimized in float64",
                        RuntimeWarning,
                    )
                    precision = "float64"
                elif np.array_equal(v, v0):
                    return start
            return fun(v)

        def get_state() -> dict[str, Any]:
            return {"precision": precision, "trace": list(trace), "switched_at": switched_at}

        def set_state(state: dict[str, Any]) -> None:
            nonlocal precision, start_checked
            start_checked = True  # by the run the state goes on from
            trace[:] = [float(v) for v in state["trace"]]
            if state["precision"] != precision and state["switched_at"]:
                # the switch happened before the state: say so as the first fit did
                _warn_ran_in_float64(
                    np.dtype(precision),
                    f"output {output}'s FITC optimisation from evaluation "
                    f"{state['switched_at'][0]} on",
                )
            precision = str(state["precision"])
            switched_at[:] = [int(v) for v in state["switched_at"]]

        res, accepted = minimize_lbfgsb(
            objective, v0, max_iter=n_steps, max_fun=n_steps, bounds=bounds,
            state_store=state_store, caller_state=(get_state, set_state),
        )
        if record is not None:
            record.add(res, accepted)
        if accepted:
            v = res.x
    hyp, Z = unpack(v)
    return hyp, np.array(Z, copy=True), trace


def __getattr__(name: str) -> Any:
    """``FITCRegressor`` from its old home, imported lazily from :mod:`greedygp.estimator`.

    The scikit-learn estimator lives in the estimator layer (this module stays free
    of scikit-learn); ``from greedygp.fitc import FITCRegressor`` keeps working.
    """
    if name == "FITCRegressor":
        from .estimator import FITCRegressor

        return FITCRegressor
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
