"""Greedy selection criteria for the active set (paper Sec. III-B, DESIGN §3).

Each criterion scores the remaining points from quantities the DTC state already
holds (``c``, ``p``, ``s``), except Smola–Bartlett, which evaluates a full model
update for ``r`` random candidates. The highest score is inserted next.

============  =============================================================  =====
name          score for remaining point ``i``                                cost
============  =============================================================  =====
``me``        ``|y_i - c_i|`` (eq. 10, the paper's maximum error)            O(1)
``random``    uniform, without replacement                                   O(1)
``ig``        ``KL(Q_new || Q)`` (Seeger et al. 2003), see :func:`ig_score`  O(1)
``cs``        ``p_i ((y_i - c_i) / (sn2 + s_i))^2`` (Csató & Opper 2002)     O(1)
``sb``        ``1/2 b_new^2`` (eq. 9), on ``r`` random candidates            O(nm)
``variance``  ``p_i`` (greedy pivoted Cholesky; label-free)                  O(1)
============  =============================================================  =====

Blocks (``batch_size = B > 1``): taking the top-``B`` scores at once loses much of
the greedy advantage, because large errors cluster (neighbours of one badly-fit
point all have large residuals). :func:`choose_diverse_block` therefore walks down
the top candidates in score order and accepts a candidate only while its
conditional variance given the active set *and the points already accepted into
the block* keeps at least ``min_novelty`` of its conditional variance given the
active set alone — i.e. it skips candidates that the block already explains.
"""

from __future__ import annotations

import numpy as np

from ._blocks import sb_column_sums, sb_scores
from ._linalg import solve_lower
from .dtc import DTCState

__all__ = [
    "CRITERIA",
    "Selector",
    "choose_diverse_block",
    "cs_score",
    "ig_score",
    "me_score",
    "sb_score",
]

CRITERIA = ("me", "random", "ig", "cs", "sb", "variance")


def me_score(residual: np.ndarray) -> np.ndarray:
    """Maximum-error score ``|y_i - c_i|`` (eq. 10); residual shape (k,) -> (k,)."""
    return np.abs(residual)


def cs_score(residual: np.ndarray, p: np.ndarray, s: np.ndarray, noise_var: float) -> np.ndarray:
    """Csató–Opper score ``p_i ((y_i - c_i) / (sn2 + s_i))^2``, all arrays shape (k,)."""
    return p * (residual / (noise_var + s)) ** 2


def ig_score(residual: np.ndarray, p: np.ndarray, u2: np.ndarray, noise_var: float) -> np.ndarray:
    """Information-gain score ``KL(Q_new || Q)`` in closed form.

    Under the current posterior ``Q`` the point's latent value splits into
    ``g = E[f_i | f_I]`` with ``g ~ N(c_i, sigma^2)``, ``sigma^2 = s_i - p_i = sn2 u2_i``,
    and an independent ``e = f_i - g ~ N(0, p_i)``. ``Q_new`` replaces the projected
    likelihood factor ``N(y_i | g, sn2)`` by the exact ``N(y_i | g + e, sn2)``, i.e.
    multiplies ``Q`` by ``exp(-e^2/(2 sn2) + e (y_i - g)/sn2)``. Everything else is
    unchanged, so the KL reduces to that of two Gaussians over ``(g, e)``:

    * precisions ``Lambda_Q = diag(1/sigma^2, 1/p)``,
      ``Lambda_new = Lambda_Q + [[0, 1/sn2], [1/sn2, 1/sn2]]``;
    * with ``rho = p_i / sn2``, ``tau = sigma^2 / sn2 = u2_i`` (< 1) and
      ``g = 1 + rho (1 - tau) = det(Lambda_new) / det(Lambda_Q)``:
      ``tr(Lambda_Q Lambda_new^-1) = (2 + rho) / g``; the mean shift
      ``delta = Lambda_new^-1 [0, r/sn2]`` (``r = y_i - c_i``) has
      ``delta^T Lambda_Q delta = (r^2 / sn2) rho (1 + tau rho) / g^2``;

    ``KL = 1/2 [(2 + rho)/g + (r^2/sn2) rho (1 + tau rho)/g^2 - 2 + log g]``.

    It is 0 for an active point (``p_i = 0``). All arrays shape (k,).
    """
    rho = np.maximum(p, 0.0) / noise_var
    tau = np.clip(u2, 0.0, 1.0)
    g = 1.0 + rho * (1.0 - tau)
    return 0.5 * (
        (2.0 + rho) / g
        + (residual**2 / noise_var) * rho * (1.0 + tau * rho) / g**2
        - 2.0
        + np.log(g)
    )


def sb_score(state: DTCState, candidates: np.ndarray, group_size: int = 64) -> np.ndarray:
    """Smola–Bartlett score ``1/2 b_new^2`` (eq. 9) for each candidate on its own.

    For candidate ``i`` the insertion of DESIGN §2 with ``B = 1`` gives
    ``v = (K(x_i, X) - V[:, i]^T V) / sqrt(p_i)`` [n], ``q = L_M^-1 (V v)`` [m],
    ``l^2 = sn2 + v^T v - q^T q`` and ``b_new = (v^T y - q^T b) / l``. Candidates
    are processed in groups, so each group is two GEMMs of ``[group, m] x [m, n]``.

    Parameters
    ----------
    state : DTCState
    candidates : ndarray of int, shape (r,)
    group_size : int
        Candidates per group (memory ``group_size * n``).

    Returns
    -------
    score : ndarray of shape (r,)
    """
    m = state.m
    V_I = state.V[:m]
    L_M = state.L_M[:m, :m]
    b = state.b[:m]
    out = np.empty(candidates.size)
    for start in range(0, candidates.size, group_size):
        group = candidates[start : start + group_size]
        # the sums over columns (greedygp._blocks, shared with the Dask shards)
        Vv, vv, vy = sb_column_sums(
            state.kernel,
            state.Z[group],
            V_I[:, group].astype(np.float64),
            state.p[group],
            state.variance_threshold,
            state.Z,
            V_I,
            state.y,
        )
        out[start : start + group.size] = sb_scores(Vv, vv, vy, L_M, b, state.noise_var)
    return out


def _nan_last(score: np.ndarray) -> np.ndarray:
    """``score`` with every NaN replaced by ``-inf`` (a copy only when there is one).

    ``np.argmax`` returns the first NaN it meets, so a NaN score (a state broken by
    non-finite targets, say) would be inserted first by a one-point selection, while
    :func:`top_ranked`'s partition and sort put NaN last and a block never took it.
    Both paths now rank a NaN below every finite score: it is chosen only when no
    candidate has a number.
    """
    nan = np.isnan(score)
    if not nan.any():
        return score
    return np.where(nan, -np.inf, score)


def top_ranked(score: np.ndarray, labels: np.ndarray, count: int) -> np.ndarray:
    """Positions of the ``count`` largest scores, best first; ties: lower label first.

    ``np.argpartition`` alone picks an arbitrary subset of the scores tied at the
    cut (which one depends on the array's layout), so the rows tied there (e.g. the
    variance criterion's first block: every ``p`` is ``sf2``) are chosen by their
    label (the row index), as ``np.argmax`` does for one point and the Dask fit's
    merge of per-shard top lists does; O(n) plus a sort of the pool and its ties.
    """
    if score.size > count:
        part = np.argpartition(-score, count - 1)[:count]
        part = np.union1d(part, np.flatnonzero(score == score[part].min()))
    else:
        part = np.arange(score.size)
    return part[np.lexsort((labels[part], -score[part]))][:count]


def choose_diverse_block(
    state: DTCState, ranked: np.ndarray, count: int, min_novelty: float
) -> np.ndarray:
    """Walk down ``ranked`` candidates and keep those the block does not yet explain.

    Candidate ``t`` is kept when its conditional variance given ``I`` and the
    already-kept candidates is at least ``min_novelty`` times its conditional
    variance given ``I`` alone (``p_t``), i.e. ``1 - R^2 >= min_novelty`` for its
    squared multiple correlation with the block. Uses the prior conditional
    covariance ``S = K_JJ - V[:, J]^T V[:, J]`` of the candidate pool.

    Parameters
    ----------
    state : DTCState
    ranked : ndarray of int, shape (pool,)
        Candidates, best first.
    count : int
        Block size ``B`` wanted.
    min_novelty : float
        In ``[0, 1]``; 0 keeps the plain top-``B``.

    Returns
    -------
    block : ndarray of int, shape (<= count,)
        Best first; the first candidate is always kept.
    """
    if count >= ranked.size or min_novelty <= 0.0:
        return ranked[:count]
    S = state.conditional_block(ranked)
    diag = np.diag(S).copy()
    kept: list[int] = []
    factor = np.zeros((count, count))
    for t in range(ranked.size):
        k = len(kept)
        row = solve_lower(factor[:k, :k], S[kept, t]) if k else np.zeros(0)
        residual_var = diag[t] - row @ row
        if k == 0 or residual_var >= min_novelty * diag[t]:
            factor[k, :k] = row
            factor[k, k] = np.sqrt(max(residual_var, 0.0)) or 1.0
            kept.append(t)
            if len(kept) == count:
                break
    return ranked[kept]


class Selector:
    """Chooses the next points to insert by a named criterion.

    Parameters
    ----------
    criterion : {"me", "random", "ig", "cs", "sb", "variance"}
    n_candidates : int
        ``r`` for ``sb``: random candidates scored per inserted point.
    pool_factor : int
        For blocks, the ``pool_factor * B`` best-scoring points form the pool from
        which :func:`choose_diverse_block` picks ``B``.
    min_novelty : float
        See :func:`choose_diverse_block`.
    rng : numpy.random.Generator
    """

    def __init__(
        self,
        criterion: str,
        *,
        n_candidates: int = 59,
        pool_factor: int = 4,
        min_novelty: float = 0.5,
        rng: np.random.Generator | None = None,
    ):
        if criterion not in CRITERIA:
            raise ValueError(
                f"unknown criterion {criterion!r}; choose one of {', '.join(CRITERIA)}"
            )
        if n_candidates < 1:
            raise ValueError(f"n_candidates must be >= 1, got {n_candidates}")
        self.criterion = criterion
        self.n_candidates = int(n_candidates)
        self.pool_factor = int(pool_factor)
        self.min_novelty = float(min_novelty)
        self.rng = rng if rng is not None else np.random.default_rng()

    def scores(self, state: DTCState, candidates: np.ndarray) -> np.ndarray:
        """The criterion's score for each candidate index [k] -> [k]."""
        r = state.y[candidates] - state.c[candidates]
        p = np.maximum(state.p[candidates], 0.0)
        if self.criterion == "me":
            return me_score(r)
        if self.criterion == "ig":
            return ig_score(r, p, state.u2[candidates], state.noise_var)
        if self.criterion == "cs":
            s = p + state.noise_var * state.u2[candidates]
            return cs_score(r, p, s, state.noise_var)
        if self.criterion == "variance":
            return p
        if self.criterion == "sb":
            return sb_score(state, candidates)
        return self.rng.random(candidates.size)  # random

    def select(self, state: DTCState, count: int) -> np.ndarray:
        """Up to ``count`` points to insert next, best first (empty when none is left)."""
        remaining = np.flatnonzero(state.candidate_mask())
        if remaining.size == 0 or count < 1:
            return remaining[:0]
        count = min(count, remaining.size)
        if self.criterion == "random":
            return self.rng.choice(remaining, size=count, replace=False)
        if self.criterion == "sb":
            size = min(remaining.size, self.n_candidates * count)
            remaining = self.rng.choice(remaining, size=size, replace=False)
        score = _nan_last(self.scores(state, remaining))
        if count == 1:
            return remaining[[int(np.argmax(score))]]
        pool = min(remaining.size, self.pool_factor * count)
        ranked = remaining[top_ranked(score, remaining, pool)]
        return choose_diverse_block(state, ranked, count, self.min_novelty)
