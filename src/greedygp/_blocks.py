"""The per-column steps of a block insertion (DESIGN §2), shared by every DTC state.

Every n-sized quantity of the DTC fit (``V``, ``c``, ``p``, ``u2``) is a set of
columns, one per training row, and each step of a block insertion is either a map
over those columns or a sum over them. These pure functions take any contiguous set
of columns (all ``n`` rows in :class:`greedygp.dtc.DTCState`, one worker's row shard
in :class:`greedygp.distributed.ShardActor`), so both states run one implementation;
the m x m and B x B algebra between the steps (``P``, ``L_MJJ``, ``b_J``, ``Q``) runs
on whoever holds the factors.

Precision: ``V`` is stored in the working dtype (float64, or float32 with
``dtype="float32"``); every product with it runs in that dtype and every sum over
columns is returned or accumulated in float64, as :class:`greedygp.dtc.DTCState`
documents.
"""

from __future__ import annotations

import numpy as np

from ._linalg import solve_lower, solve_upper_from_lower

__all__ = [
    "COLUMN_CHUNK",
    "gram",
    "insertion_products",
    "new_v_rows",
    "nll_pass1_sums",
    "nll_pass2_sums",
    "posterior_u2",
    "row_shards",
    "sb_column_sums",
    "shard_chunks",
    "sb_scores",
    "update_mean",
]

#: columns per chunk where a step would otherwise hold an [m, n] temporary
COLUMN_CHUNK = 8192

#: rows per shard at least, and shards at most, of a sum split by :func:`row_shards`
SHARD_MIN_ROWS = 2048
MAX_SHARDS = 8


def row_shards(n: int) -> list[slice]:
    """Contiguous row ranges of nearly equal size whose partial sums make a pass's total.

    ``min(MAX_SHARDS, n // SHARD_MIN_ROWS)`` shards (one below ``2 * SHARD_MIN_ROWS``
    rows), fixed by ``n`` alone: a sum over the shards, taken in their order, has the
    same bits whether the shards ran on one thread or on several
    (:func:`greedygp._parallel.map_shards`).

    Parameters
    ----------
    n : int
        Rows.

    Returns
    -------
    list of slice
    """
    count = max(1, min(MAX_SHARDS, n // SHARD_MIN_ROWS))
    edges = [(i * n) // count for i in range(count + 1)]
    return [slice(edges[i], edges[i + 1]) for i in range(count)]


def shard_chunks(shard: slice, chunk: int) -> list[slice]:
    """The row chunks of ``chunk`` rows (the last shorter) that one row shard is swept in."""
    return [slice(start, min(start + chunk, shard.stop))
            for start in range(shard.start, shard.stop, chunk)]


def new_v_rows(
    kernel,
    Z_J: np.ndarray,
    Z_columns: np.ndarray,
    L_JI: np.ndarray,
    L_JJ: np.ndarray,
    V_I: np.ndarray,
    p: np.ndarray,
) -> np.ndarray:
    """Step 2: ``V_J = L_JJ^-1 (K_{J,.} - L_JI V_I)`` on these columns; ``p -= ||V_J||^2``.

    Parameters
    ----------
    kernel : StationaryARD
    Z_J : ndarray of shape (B, d)
        Scaled inputs ``x_J / ell`` of the block, in the working dtype.
    Z_columns : ndarray of shape (n_c, d)
        Scaled inputs of the columns, in the working dtype.
    L_JI : ndarray of shape (B, m)
        ``V_I[:, J]^T`` (float64).
    L_JJ : ndarray of shape (B, B)
        Step 1's factor (float64).
    V_I : ndarray of shape (m, n_c)
        The columns' current ``V`` rows, in the working dtype.
    p : ndarray of shape (n_c,)
        Prior conditional variances (float64), updated in place.

    Returns
    -------
    V_J : ndarray of shape (B, n_c)
        In ``V_I``'s dtype.
    """
    work = V_I.dtype
    V_J = kernel.evaluate_scaled(Z_J, Z_columns)
    if V_I.shape[0]:
        V_J -= L_JI.astype(work) @ V_I
    V_J = solve_lower(L_JJ.astype(work), V_J)
    p -= np.einsum("ij,ij->j", V_J, V_J, dtype=np.float64)
    return V_J


def insertion_products(
    V_I: np.ndarray, V_J: np.ndarray, y: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sums over columns that steps 3-5 need, in float64.

    Parameters
    ----------
    V_I : ndarray of shape (m, n_c)
    V_J : ndarray of shape (B, n_c)
    y : ndarray of shape (n_c,)
        Targets in ``V``'s dtype.

    Returns
    -------
    VIVJ : ndarray of shape (m, B)
        ``V_I V_J^T``.
    VJVJ : ndarray of shape (B, B)
        ``V_J V_J^T``.
    VJy : ndarray of shape (B,)
        ``V_J y``.
    """
    VIVJ = (V_I @ V_J.T).astype(np.float64, copy=False)
    VJVJ = (V_J @ V_J.T).astype(np.float64, copy=False)
    VJy = (V_J @ y).astype(np.float64, copy=False)
    return VIVJ, VJVJ, VJy


def update_mean(
    V_I: np.ndarray,
    V_J: np.ndarray,
    Q: np.ndarray,
    L_MJJ: np.ndarray,
    b_J: np.ndarray,
    c: np.ndarray,
    u2: np.ndarray | None,
) -> None:
    """Steps 6-7: ``U_J = L_MJJ^-1 (V_J - Q^T V_I)``, ``c += U_J^T b_J`` (and ``u2``), in place.

    With ``u2`` (the ``ig`` and ``cs`` criteria read it) ``U_J`` is formed, a
    ``[B, m] x [m, n_c]`` product; without it ``c`` is updated by two matrix-vector
    products, ``U_J^T b_J = V_J^T g - V_I^T (Q g)`` with ``g = L_MJJ^-T b_J``.

    Parameters
    ----------
    V_I : ndarray of shape (m, n_c)
    V_J : ndarray of shape (B, n_c)
    Q : ndarray of shape (m, B)
        ``L_M^-T P`` (float64).
    L_MJJ : ndarray of shape (B, B)
    b_J : ndarray of shape (B,)
    c : ndarray of shape (n_c,)
        Posterior mean at the columns (float64), updated in place.
    u2 : ndarray of shape (n_c,) or None
        ``||L_M^-1 V[:, j]||^2`` (float64), updated in place; ``None``: not tracked.
    """
    work = V_J.dtype
    m = V_I.shape[0]
    if u2 is not None:
        U_J = V_J.copy()
        if m:
            U_J -= Q.T.astype(work) @ V_I
        U_J = solve_lower(L_MJJ.astype(work), U_J)
        c += U_J.T @ b_J.astype(work)
        u2 += np.einsum("ij,ij->j", U_J, U_J, dtype=np.float64)
    else:
        g = solve_upper_from_lower(L_MJJ, b_J)
        c += V_J.T @ g.astype(work)
        if m:
            c -= V_I.T @ (Q @ g).astype(work)


def gram(V: np.ndarray, y: np.ndarray, chunk: int = COLUMN_CHUNK) -> tuple[np.ndarray, np.ndarray]:
    """``(V V^T [m, m], V y [m])`` in float64, by chunks of columns (the rebuild's SYRK).

    Parameters
    ----------
    V : ndarray of shape (m, n_c)
    y : ndarray of shape (n_c,)
        In ``V``'s dtype.
    chunk : int
    """
    m, n_c = V.shape
    M = np.zeros((m, m))
    Vy = np.zeros(m)
    for start in range(0, n_c, chunk):
        cols = slice(start, min(start + chunk, n_c))
        V_c = V[:, cols]
        M += V_c @ V_c.T  # numpy dispatches A @ A.T to SYRK
        Vy += (V_c @ y[cols]).astype(np.float64, copy=False)
    return M, Vy


def posterior_u2(
    V: np.ndarray, L_M: np.ndarray, out: np.ndarray, chunk: int = COLUMN_CHUNK
) -> None:
    """``out[j] = ||L_M^-1 V[:, j]||^2`` from scratch (``n_c m^2`` flops), in place.

    Parameters
    ----------
    V : ndarray of shape (m, n_c)
    L_M : ndarray of shape (m, m)
        Lower factor of ``M`` (float64; cast to ``V``'s dtype for the solve).
    out : ndarray of shape (n_c,)
    chunk : int
    """
    m, n_c = V.shape
    L_work = L_M.astype(V.dtype)
    for start in range(0, n_c, chunk):
        cols = slice(start, min(start + chunk, n_c))
        U = solve_lower(L_work, np.ascontiguousarray(V[:, cols]))
        out[cols] = np.einsum("ij,ij->j", U, U, dtype=np.float64)


def sb_column_sums(
    kernel,
    Z_candidates: np.ndarray,
    V_candidates: np.ndarray,
    p_candidates: np.ndarray,
    variance_threshold: float,
    Z_columns: np.ndarray,
    V_I: np.ndarray,
    y: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Smola–Bartlett sums over these columns for candidates taken one at a time.

    For candidate ``i`` the ``B = 1`` insertion's new ``V`` row on the columns is
    ``v = (K(x_i, .) - V[:, i]^T V_I) / sqrt(p_i)``; its sums over columns are what
    :func:`sb_scores` needs.

    Parameters
    ----------
    kernel : StationaryARD
    Z_candidates : ndarray of shape (r, d)
        Scaled inputs of the candidates (float64).
    V_candidates : ndarray of shape (m, r)
        ``V[:, candidates]`` (float64).
    p_candidates : ndarray of shape (r,)
    variance_threshold : float
        Lower clip of ``p_i`` (``tol * sf2``).
    Z_columns : ndarray of shape (n_c, d)
        Scaled inputs of the columns (float64).
    V_I : ndarray of shape (m, n_c)
        In the working dtype (the products with it run in that dtype).
    y : ndarray of shape (n_c,)
        Float64 targets.

    Returns
    -------
    Vv : ndarray of shape (m, r)
        ``V_I v^T``.
    vv : ndarray of shape (r,)
        ``v^T v`` per candidate.
    vy : ndarray of shape (r,)
        ``v^T y`` per candidate.
    """
    m = V_I.shape[0]
    work = V_I.dtype
    v = kernel.evaluate_scaled(Z_candidates, Z_columns)
    if m:
        v -= V_candidates.T.astype(work) @ V_I
    v /= np.sqrt(np.maximum(p_candidates, variance_threshold))[:, None]
    if m:
        Vv = (V_I @ v.T.astype(work)).astype(np.float64, copy=False)
    else:
        Vv = np.zeros((0, Z_candidates.shape[0]))
    return Vv, np.einsum("ij,ij->i", v, v), v @ y


def sb_scores(
    Vv: np.ndarray,
    vv: np.ndarray,
    vy: np.ndarray,
    L_M: np.ndarray,
    b: np.ndarray,
    noise_var: float,
) -> np.ndarray:
    """Smola–Bartlett score ``1/2 b_new^2`` (eq. 9) from :func:`sb_column_sums` over all rows.

    ``q = L_M^-1 (V v^T)`` [m, r], ``l^2 = sn2 + v^T v - q^T q`` and
    ``b_new = (v^T y - q^T b) / l``. ``l^2 >= sn2`` exactly (``v^T v - q^T q`` is
    ``sn2 v^T (sn2 I + V^T V)^-1 v``), so a rounded ``l^2`` below ``sn2`` is raised to
    it, and ``score <= (v^T y - q^T b)^2 / (2 sn2)`` always holds.

    Parameters
    ----------
    Vv : ndarray of shape (m, r)
    vv, vy : ndarray of shape (r,)
    L_M : ndarray of shape (m, m)
    b : ndarray of shape (m,)
    noise_var : float

    Returns
    -------
    score : ndarray of shape (r,)
    """
    q = solve_lower(L_M, Vv) if L_M.shape[0] else np.zeros((0, vv.size))
    # l^2 - sn2 = v^T v - q^T q = sn2 v^T (sn2 I + V^T V)^-1 v >= 0 exactly: the Schur
    # complement of M in the grown M is at least sn2. Where the subtraction cancels
    # (v^T v >> sn2) rounding can put it below 0, so l^2 is floored at its exact bound
    # sn2 rather than at a fixed fraction of it (which let b_new grow without limit)
    l2 = noise_var + np.maximum(vv - np.einsum("ij,ij->j", q, q), 0.0)
    b_new = (vy - q.T @ b) / np.sqrt(l2)
    return 0.5 * b_new**2


# ------------------------------------------------------------ DTC likelihood passes
def nll_pass1_sums(
    kernel,
    Z_I: np.ndarray,
    L: np.ndarray,
    X: np.ndarray,
    y: np.ndarray,
    work: np.dtype,
    *,
    chunk: int = COLUMN_CHUNK,
    keep: bool = False,
) -> tuple[np.ndarray, np.ndarray, list | None]:
    """Pass 1 of :func:`greedygp.dtc.negative_log_likelihood` over these rows.

    Per chunk ``c``: ``K_c = K_{I,c}``, ``V_c = L^-1 K_c``, ``M += V_c V_c^T``,
    ``V y += V_c y_c`` (``2 m^2 c`` flops).

    Parameters
    ----------
    kernel : StationaryARD
    Z_I : ndarray of shape (m, d)
        Scaled active inputs (float64).
    L : ndarray of shape (m, m)
        ``chol(K_I)`` (float64).
    X : ndarray of shape (n_c, d)
        The rows' inputs (float64, unscaled).
    y : ndarray of shape (n_c,)
        Float64 targets.
    work : numpy.dtype
        Working dtype of the n-sized products.
    chunk : int
    keep : bool
        Return ``(K_c, K'_c)`` per chunk for pass 2.

    Returns
    -------
    VVt : ndarray of shape (m, m)
    Vy : ndarray of shape (m,)
    cache : list of (K_c, K'_c) or None
    """
    m = Z_I.shape[0]
    n_c = X.shape[0]
    L_work, Z_I_work = L.astype(work), Z_I.astype(work)
    y_work = y.astype(work, copy=False)
    VVt = np.zeros((m, m))
    Vy = np.zeros(m)
    cache: list | None = [] if keep else None
    # one buffer for every chunk's V_c (a new [m, chunk] array per chunk costs its page faults)
    v_buffer = np.empty(m * min(chunk, n_c), dtype=work)
    for start in range(0, n_c, chunk):
        rows = slice(start, min(start + chunk, n_c))
        Z_c = kernel.scale(np.asarray(X[rows], dtype=np.float64)).astype(work, copy=False)
        if cache is not None:
            K_c, K_c_prime = kernel.evaluate_scaled_with_derivative(Z_I_work, Z_c)
            cache.append((K_c, K_c_prime))
        else:
            K_c = kernel.evaluate_scaled(Z_I_work, Z_c)
        V_c = solve_lower(L_work, K_c, out=v_buffer[: K_c.size].reshape(K_c.shape))
        VVt += V_c @ V_c.T  # numpy dispatches A @ A.T to SYRK
        Vy += (V_c @ y_work[rows]).astype(np.float64, copy=False)
        del V_c, K_c
    return VVt, Vy, cache


def nll_pass2_sums(
    kernel,
    Z_I: np.ndarray,
    A_inv: np.ndarray,
    a: np.ndarray,
    noise_var: float,
    X: np.ndarray,
    y: np.ndarray,
    work: np.dtype,
    *,
    chunk: int = COLUMN_CHUNK,
    cache: list | None = None,
):
    """Pass 2 of :func:`greedygp.dtc.negative_log_likelihood` over these rows.

    Per chunk: ``alpha_c = (y_c - K_c^T a) / sn2`` and the contraction of
    ``W_c = A^-1 K_c - a alpha_c^T`` (one GEMM, ``2 m^2 c``) with the kernel's
    derivatives (:meth:`greedygp.dtc.RankOneContraction.add_weights`).

    Parameters
    ----------
    kernel : StationaryARD
    Z_I : ndarray of shape (m, d)
    A_inv : ndarray of shape (m, m)
        ``(sn2 K_I + K_{I,.} K_{.,I})^-1`` (float64).
    a : ndarray of shape (m,)
    noise_var : float
    X : ndarray of shape (n_c, d)
    y : ndarray of shape (n_c,)
    work : numpy.dtype
    chunk : int
    cache : list or None
        Pass 1's kernel chunks (emptied here).

    Returns
    -------
    sums : RankOneContraction
    alpha_sq : float
        ``alpha^T alpha`` over these rows.
    """
    from .dtc import RankOneContraction, _weights_minus_rank_one

    m, d = Z_I.shape
    n_c = X.shape[0]
    Z_I_work = Z_I.astype(work)
    A_inv_work, a_work = A_inv.astype(work), a.astype(work)
    sums = RankOneContraction(m, d)
    alpha_sq = 0.0
    w_buffer = np.empty(m * min(chunk, n_c), dtype=work)  # every chunk's W_c, then E'_c
    for index, start in enumerate(range(0, n_c, chunk)):
        rows = slice(start, min(start + chunk, n_c))
        Z_c = kernel.scale(np.asarray(X[rows], dtype=np.float64)).astype(work, copy=False)
        entry = cache[index] if cache is not None else None
        if entry is not None:
            K_c, K_c_prime = entry
            cache[index] = None  # type: ignore[index]
        else:
            K_c, K_c_prime = kernel.evaluate_scaled_with_derivative(Z_I_work, Z_c)
        aK = (a_work @ K_c).astype(np.float64, copy=False)  # (K_{.,I} a)_c
        alpha_c = (y[rows] - aK) / noise_var
        alpha_sq += float(alpha_c @ alpha_c)
        W_c = _weights_minus_rank_one(
            A_inv_work, K_c, a_work, alpha_c.astype(work), w_buffer[: K_c.size].reshape(K_c.shape)
        )
        sums.add_weights(W_c, K_c, K_c_prime, Z_c)
        del W_c, K_c, K_c_prime
    return sums, alpha_sq
