"""Dense linear-algebra helpers shared by every model.

The library has exactly one Cholesky entry point, :func:`jittered_cholesky`; all
other code calls it, and all solves are triangular solves against its factors.
Every numerical tolerance is keyed by the floating-point type through
:func:`tolerances`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import LinAlgError, cholesky, get_lapack_funcs, solve_triangular

from ._blas import blas_funcs

__all__ = [
    "Tolerances",
    "gram_of_lower_inverse",
    "jittered_cholesky",
    "lower_inverse",
    "pivoted_block_cholesky",
    "precision_for_factor",
    "solve_lower",
    "solve_upper_from_lower",
    "tolerances",
    "working_dtype",
]


@dataclass(frozen=True)
class Tolerances:
    """Tolerances for one floating-point type.

    Attributes
    ----------
    eps : float
        Machine epsilon of the type.
    variance : float
        Relative threshold on a conditional (pivot) variance ``p_i / sf2`` below
        which a candidate is treated as a duplicate of the active set and never
        inserted.
    jitter_start : float
        First diagonal jitter (relative to the mean diagonal) tried by
        :func:`jittered_cholesky` after a plain factorisation fails.
    jitter_max : float
        Largest relative jitter tried before giving up.
    """

    eps: float
    variance: float
    jitter_start: float
    jitter_max: float


def tolerances(dtype: np.dtype | type) -> Tolerances:
    """Tolerances keyed by ``dtype`` (float64 unless told otherwise)."""
    eps = float(np.finfo(np.dtype(dtype)).eps)
    return Tolerances(
        eps=eps,
        variance=float(np.sqrt(eps)),
        jitter_start=100.0 * eps,
        jitter_max=1e4 * float(np.sqrt(eps)),
    )


def working_dtype(dtype: np.dtype | str | type | None) -> np.dtype:
    """The precision of the n-sized arrays and products: float64 (``None``) or float32.

    Raises
    ------
    ValueError
        For any other dtype.
    """
    dt = np.dtype(np.float64 if dtype is None else dtype)
    if dt not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ValueError(f"dtype must be 'float64' or 'float32', got {dtype!r}")
    return dt


def precision_for_factor(work: np.dtype, factor: np.ndarray, signal_var: float) -> np.dtype:
    """The precision a likelihood evaluation may use with ``chol(K_mm) = factor`` (m, m).

    The one rule for every model's reduced-precision fallback (DTC and FITC).
    ``work`` (float32) is kept while the factor's smallest pivot
    ``p_min = min diag(factor)^2``, the smallest conditional variance of the active
    set, is at least ``tolerances(work).variance * signal_var`` (``sqrt(eps) sf2``:
    3.4e-4 sf2 in float32), the duplicate threshold of a state kept in ``work``;
    otherwise float64. The float32 errors of ``L^-1 K`` and of both likelihoods'
    gradients grow as ``eps sf2 / p_min`` (measured on SARCOS: about three digits of
    the gradient left at ``p_min ~ 5e-4 sf2``, none at ``1e-6 sf2``;
    docs/benchmarks.md, "float32"). float64 is returned unchanged.
    """
    work = np.dtype(work)
    if work == np.float64 or factor.shape[0] == 0:
        return work
    min_pivot = float(np.min(np.diag(factor))) ** 2
    return work if min_pivot >= tolerances(work).variance * signal_var else np.dtype(np.float64)


def jittered_cholesky(matrix: np.ndarray, *, max_tries: int = 8) -> tuple[np.ndarray, float]:
    """Lower Cholesky factor of a symmetric positive (semi)definite matrix.

    Tries ``chol(A)`` first; if that fails, ``chol(A + j I)`` with
    ``j = jitter_start * mean(diag A)`` growing tenfold per try, up to
    ``jitter_max * mean(diag A)``.

    Parameters
    ----------
    matrix : ndarray of shape (k, k)
        Symmetric matrix ``A``; only its lower triangle is read.
    max_tries : int
        Number of jittered attempts after the plain one.

    Returns
    -------
    factor : ndarray of shape (k, k)
        Lower-triangular ``L`` with ``L L^T = A + j I``.
    jitter : float
        The absolute jitter ``j`` that was added (0.0 if none).

    Raises
    ------
    numpy.linalg.LinAlgError
        If the matrix has non-finite entries or is not positive definite even
        with the largest jitter.
    """
    if matrix.ndim != 2 or matrix.shape[0] != matrix.shape[1]:
        raise ValueError(f"expected a square matrix, got shape {matrix.shape}")
    if matrix.shape[0] == 0:
        return np.zeros((0, 0), dtype=matrix.dtype), 0.0
    if not np.all(np.isfinite(np.diag(matrix))):
        raise LinAlgError("matrix to factorise has non-finite diagonal entries")
    tol = tolerances(matrix.dtype)
    try:
        return cholesky(matrix, lower=True, check_finite=True), 0.0
    except LinAlgError:
        pass
    scale = float(np.mean(np.abs(np.diag(matrix)))) or 1.0
    jitter = tol.jitter_start * scale
    eye = np.eye(matrix.shape[0], dtype=matrix.dtype)
    for _ in range(max_tries):
        if jitter > tol.jitter_max * scale:
            break
        try:
            return cholesky(matrix + jitter * eye, lower=True, check_finite=False), jitter
        except LinAlgError:
            jitter *= 10.0
    raise LinAlgError(
        f"matrix of size {matrix.shape[0]} is not positive definite even with jitter "
        f"{tol.jitter_max * scale:.3g}; inputs may contain duplicates or the "
        "hyperparameters are degenerate"
    )


#: rows of the diagonal blocks that :func:`_recursive_triangular_solve` hands to ``trsm``
_TRSM_BLOCK = 16
#: smallest factor and right-hand side that :func:`_recursive_triangular_solve` serves
_RECURSIVE_MIN_ROWS = 256
_RECURSIVE_MIN_COLUMNS = 128


def _recursive_triangular_solve(
    factor: np.ndarray, rhs: np.ndarray, transpose: bool, out: np.ndarray | None = None
) -> np.ndarray:
    """``L^-1 rhs`` (or ``L^-T rhs``) for a large lower ``L`` (k, k) and a C-ordered rhs (k, r).

    By recursion on ``L = [L11 0; L21 L22]``: for ``L^-1``, ``X1 = L11^-1 R1``, then
    ``R2 -= L21 X1`` (one GEMM), then ``X2 = L22^-1 R2``; for ``L^-T``, ``X2 = L22^-T R2``,
    ``R1 -= L21^T X2``, ``X1 = L11^-T R1``; down to diagonal blocks of
    :data:`_TRSM_BLOCK` rows solved by ``trsm``. The same substitution as ``trsm``
    (same rounding bounds), but half of its ``k^2 r`` flops run in one GEMM of inner
    dimension ``k / 2``, a quarter in two of ``k / 4``, and so on: on the
    [1000, 8192] solves of the likelihood (one OpenBLAS thread, process CPU time,
    2-core machine under load) ``L^-1`` costs about 1.45 GEMM-equivalents with
    16-row diagonal blocks (1.5 with 64, 1.65 with 128) against 1.75 for 128-row
    left-looking blocks and 2.2 for ``trsm`` itself. Works on the Fortran-ordered
    view ``X^T`` so every BLAS call is in place; ``out`` (k, r), C-ordered,
    receives the result (a new array if None).
    """
    X = rhs.copy() if out is None else out
    if out is not None:
        np.copyto(X, rhs)
    (gemm, trsm) = blas_funcs(("gemm", "trsm"), (factor, rhs))
    trans = 0 if transpose else 1

    def solve_in_place(L: np.ndarray, XT: np.ndarray) -> None:  # XT <- XT op(L)^-1
        k = L.shape[0]
        if k <= _TRSM_BLOCK:
            trsm(1.0, np.asfortranarray(L), XT, side=1, lower=1, trans_a=trans, overwrite_b=1)
            return
        half = max(_TRSM_BLOCK, (k // 2) // _TRSM_BLOCK * _TRSM_BLOCK)
        first, second = slice(None, half), slice(half, None)
        if transpose:  # X^T L = R^T: the second block column first
            solve_in_place(L[second, second], XT[:, second])
            gemm(-1.0, XT[:, second], L[second, first], beta=1.0, c=XT[:, first], overwrite_c=1)
            solve_in_place(L[first, first], XT[:, first])
        else:  # X^T L^T = R^T
            solve_in_place(L[first, first], XT[:, first])
            gemm(
                -1.0,
                XT[:, first],
                L[second, first],
                beta=1.0,
                c=XT[:, second],
                overwrite_c=1,
                trans_b=1,
            )
            solve_in_place(L[second, second], XT[:, second])

    solve_in_place(factor, X.T)
    return X


def _trsm(
    factor: np.ndarray, rhs: np.ndarray, transpose: bool, out: np.ndarray | None = None
) -> np.ndarray:
    """``L^-1 rhs`` or ``L^-T rhs`` for a 2-D rhs by BLAS ``trsm``, without layout copies.

    ``scipy.linalg.solve_triangular`` goes through LAPACK ``trtrs`` and converts a
    C-ordered right-hand side to Fortran order; calling ``trsm`` on the transposed
    problem (``X^T L^T = rhs^T``) reads both arrays in place and is 2-3x faster.
    """
    (trsm,) = blas_funcs(("trsm",), (factor, rhs))
    if (
        rhs.flags.c_contiguous
        and factor.shape[0] >= _RECURSIVE_MIN_ROWS
        and rhs.shape[1] >= _RECURSIVE_MIN_COLUMNS
        and factor.dtype == rhs.dtype
    ):
        return _recursive_triangular_solve(factor, rhs, transpose, out)
    if rhs.flags.c_contiguous:
        # rhs.T is Fortran-ordered; factor.T (Fortran view) holds L^T, upper triangular.
        # X^T op(L^T) = rhs^T with op = identity for L^-1, transpose for L^-T.
        out = trsm(1.0, factor.T, rhs.T, side=1, lower=0, trans_a=1 if transpose else 0)
        return out.T
    return trsm(1.0, factor, rhs, side=0, lower=1, trans_a=1 if transpose else 0)


def _column_solve(factor: np.ndarray, rhs: np.ndarray, transpose: bool) -> np.ndarray:
    """``L^-1 rhs`` or ``L^-T rhs`` for rhs (k,) or (k, 1): the BLAS call that
    ``scipy.linalg.solve_triangular`` makes (LAPACK ``trtrs``, which OpenBLAS runs for
    one right-hand side as a zero-pivot check and one ``trsv``), without scipy's per-call
    wrappers and without the GIL (:mod:`greedygp._blas`); bitwise the same result. Mixed
    dtypes go to scipy."""
    if factor.dtype != rhs.dtype or factor.dtype not in (np.float64, np.float32):
        return solve_triangular(factor, rhs, lower=True, trans=1 if transpose else 0,
                                check_finite=False)
    diagonal = np.diagonal(factor)
    if not diagonal.all():  # what trtrs reports, and scipy raises
        first = int(np.flatnonzero(diagonal == 0)[0])
        raise LinAlgError(f"singular matrix: resolution failed at diagonal {first}")
    (trsv,) = blas_funcs(("trsv",), (factor, rhs))
    if factor.flags.f_contiguous:
        x = trsv(factor, rhs.reshape(-1), lower=1, trans=1 if transpose else 0)
    else:  # as scipy: the transposed (upper, Fortran-ordered) view, with trans flipped
        x = trsv(factor.T, rhs.reshape(-1), lower=0, trans=0 if transpose else 1)
    return x.reshape(rhs.shape)


def solve_lower(factor: np.ndarray, rhs: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Solve ``L x = rhs`` for lower-triangular ``L`` (shape (k, k)); rhs (k,) or (k, r).

    ``out`` (k, r), C-ordered and of ``rhs``'s dtype, is a buffer the result *may* be
    written to (large solves reuse it instead of a new array); use the return value.
    """
    if factor.shape[0] == 0:
        return np.zeros_like(rhs)
    if rhs.ndim == 2 and rhs.shape[1] > 1:
        return _trsm(factor, rhs, transpose=False, out=out)
    return _column_solve(factor, rhs, transpose=False)


def solve_upper_from_lower(factor: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve ``L^T x = rhs`` for lower-triangular ``L`` (shape (k, k)); rhs (k,) or (k, r)."""
    if factor.shape[0] == 0:
        return np.zeros_like(rhs)
    if rhs.ndim == 2 and rhs.shape[1] > 1:
        return _trsm(factor, rhs, transpose=True)
    return _column_solve(factor, rhs, transpose=True)


def lower_inverse(factor: np.ndarray) -> np.ndarray:
    """``L^-1`` for lower-triangular ``L`` (k, k), by LAPACK ``trtri`` (``k^3 / 3`` flops).

    Only for where the inverse itself is the quantity needed (the m x m weight
    matrices of a likelihood gradient); to apply ``L^-1`` to vectors or blocks use
    :func:`solve_lower`. ``solve_lower(L, eye)`` gives the same matrix for ``k^3``.
    The strict upper triangle of the result is zero.
    """
    if factor.shape[0] == 0:
        return np.zeros_like(factor)
    (trtri,) = get_lapack_funcs(("trtri",), (factor,))
    inverse, info = trtri(factor, lower=1)
    if info != 0:
        raise LinAlgError(f"triangular factor is singular (trtri info {info})")
    return np.tril(inverse)


def gram_of_lower_inverse(inverse: np.ndarray) -> np.ndarray:
    """``L^-T L^-1`` (the inverse of ``L L^T``) from ``L^-1`` (k, k), by ``lauum`` (``k^3 / 3``)."""
    if inverse.shape[0] == 0:
        return np.zeros_like(inverse)
    (lauum,) = get_lapack_funcs(("lauum",), (inverse,))
    product, info = lauum(inverse, lower=1)
    if info != 0:
        raise LinAlgError(f"lauum failed (info {info})")
    lower = np.tril(product)
    return lower + np.tril(lower, -1).T


def pivoted_block_cholesky(S: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Cholesky factor of a candidate block, dropping candidates that are duplicates.

    DESIGN §2 step 1: ``L_JJ = chol(S)`` for the conditional covariance
    ``S = K_JJ - L_JI L_JI^T`` of a block, built one candidate at a time in the given
    order; a candidate whose pivot (its conditional variance given the active set and
    the candidates kept before it) is not above ``threshold`` is left out.

    Parameters
    ----------
    S : ndarray of shape (B, B)
        Symmetric conditional covariance of the candidates, highest priority first.
    threshold : float
        Smallest pivot accepted (``tol * sf2``).

    Returns
    -------
    kept : ndarray of int, shape (B',)
        Positions in ``S`` of the candidates kept, in order.
    L_JJ : ndarray of shape (B', B')
        Lower factor with ``L_JJ L_JJ^T = S[kept][:, kept]``.
    """
    B = S.shape[0]
    keep: list[int] = []
    L_JJ = np.zeros((B, B))
    for t in range(B):
        k = len(keep)
        row = solve_lower(L_JJ[:k, :k], S[keep, t]) if k else np.zeros(0)
        pivot = S[t, t] - row @ row
        if pivot > threshold:
            L_JJ[k, :k] = row
            L_JJ[k, k] = math.sqrt(pivot)
            keep.append(t)
    kept = np.asarray(keep, dtype=np.intp)
    return kept, L_JJ[: kept.size, : kept.size]
