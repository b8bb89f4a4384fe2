"""The DTC fit row-sharded on a Dask cluster (issue 14; DESIGN §2 and §4).

Every n-sized quantity of the fit (``X``, ``y``, ``V``, ``c``, ``p``, ``u2``) is a set
of columns, one per training row, and every n-sized operation is a per-column map, a
sum over rows or an argmax over rows. :class:`ShardActor` holds one contiguous row
shard of them on one Dask worker for the whole fit (a Dask actor, pinned to its
worker); :class:`ClusterDTCState` keeps the m-sized factors (``L``, ``L_M``, ``b``,
the active set and its inputs) on the client and runs the per-block protocol:

1. **select**: each shard scores its candidates by the criterion and returns its
   local top ``k`` (scores, global indices, their ``V`` columns [m, k] and inputs
   [k, d]); the client merges them (a distributed top-``k``/argmax) and picks the
   block as :class:`greedygp.criteria.Selector` does;
2. **extend** (DESIGN §2 steps 1-2): the client factors the block's conditional
   covariance (``L_JJ``), broadcasts the chosen rows ``Z_J`` [B, d], ``L_JI`` [B, m]
   and ``L_JJ``; each shard appends its columns of ``V_J`` and returns
   ``V_I V_J^T`` [m, B], ``V_J V_J^T`` [B, B] and ``V_J y`` [B], summed on the client;
3. **update** (steps 3-8): the client computes ``P``, ``L_MJJ``, ``b_J``, ``Q`` and
   broadcasts ``Q`` [m, B], ``L_MJJ`` and ``b_J``; each shard updates ``c`` (and ``u2``).

Messages per block are ``O(m B + B d)`` numbers, independent of ``n``. The M-step's
NLL and gradient (:func:`greedygp.dtc.negative_log_likelihood`) are sums over row
chunks, so each shard returns its pass-1 sums (``V V^T`` [m, m], ``V y`` [m]) and
pass-2 sums (:class:`greedygp.dtc.RankOneContraction`'s ``E 1`` [m], ``E Z``
[m, d], ``(1^T E) Z^2`` [d], ``alpha^T alpha``); the m x m algebra runs on the client.

With the same hyperparameters, criterion and block size, :func:`fit_dtc_distributed`
gives the active set of :func:`greedygp.em.fit_dtc` and the same predictions up to
the rounding of the per-shard sums (tests/test_distributed.py checks 1e-10).

Faults: a lost worker takes its shard with it; every call to a shard that fails
raises :class:`ShardLostError` (never a model from partial state). With
``checkpoint=`` the small state (hyperparameters, active set, NLL trace) is written
after every completed M-step, and a new call with the same path resumes from there.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._linalg import (
    jittered_cholesky,
    pivoted_block_cholesky,
    solve_lower,
    solve_upper_from_lower,
    tolerances,
)
from ._optimize import LOG_2PI, guarded, hyperparameter_bounds, minimize_lbfgsb
from .criteria import Selector, choose_diverse_block, cs_score, ig_score, me_score
from .dtc import RankOneContraction
from .em import REBUILD_BLOCK, Progress
from .kernels import Hyperparameters
from .model_file import OutputPredictor

__all__ = [
    "ClusterDTCState",
    "DistributedFitResult",
    "ShardActor",
    "ShardLostError",
    "fit_dtc_distributed",
]

#: criteria whose score is a per-row function of ``c``, ``p``, ``u2`` (shardable as is)
DISTRIBUTED_CRITERIA = ("me", "ig", "cs", "variance")
_CHUNK = 8192


class ShardLostError(RuntimeError):
    """A worker holding a row shard failed or was lost; the fit cannot go on."""


def _scores(criterion: str, r: np.ndarray, p: np.ndarray, u2: np.ndarray, sn2: float):
    """The criterion of :meth:`greedygp.criteria.Selector.scores` from per-row values (k,)."""
    if criterion == "me":
        return me_score(r)
    if criterion == "ig":
        return ig_score(r, p, u2, sn2)
    if criterion == "cs":
        return cs_score(r, p, p + sn2 * u2, sn2)
    return p  # variance


class ShardActor:
    """One contiguous row shard of the fit's n-sized state, kept on one worker.

    Parameters
    ----------
    offset : int
        Global index of the shard's first row.
    X_parts : sequence of ndarray of shape (n_k, d)
        The shard's input rows (concatenated in order).
    y_parts : sequence of ndarray of shape (n_k,)
        The shard's targets.
    capacity : int
        Largest active-set size; ``V`` is ``[capacity, n_s]``.
    """

    def __init__(
        self,
        offset: int,
        X_parts: Sequence[np.ndarray],
        y_parts: Sequence[np.ndarray],
        capacity: int,
    ):
        self.offset = int(offset)
        self.X = np.ascontiguousarray(np.concatenate(list(X_parts)), dtype=np.float64)
        self.y = np.ascontiguousarray(np.concatenate(list(y_parts)).ravel(), dtype=np.float64)
        if self.X.ndim != 2 or self.X.shape[0] != self.y.shape[0]:
            raise ValueError(
                f"shard at row {offset}: X has shape {self.X.shape} but y has {self.y.shape}"
            )
        n_s = self.X.shape[0]
        self.V = np.empty((capacity, n_s))
        self.c = np.zeros(n_s)
        self.p = np.empty(n_s)
        self.u2 = np.zeros(n_s)
        self.available = np.ones(n_s, dtype=bool)
        self.m = 0
        self._nll_cache: list[np.ndarray] | None = None
        self._busy = 0.0

    # ------------------------------------------------------------ bookkeeping
    def busy_seconds(self) -> float:
        """Seconds this shard has spent computing in :meth:`top`, :meth:`extend`, :meth:`update`."""
        return self._busy

    def stats(self) -> tuple[int, int, float]:
        """``(offset, n_s, y_s^T y_s)``."""
        return self.offset, self.X.shape[0], float(self.y @ self.y)

    def peak_memory(self) -> int:
        """Peak resident memory of this worker process in bytes (``ru_maxrss``)."""
        import resource

        return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024

    def _local(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions in ``index`` that this shard holds, and their local rows."""
        index = np.asarray(index, dtype=np.intp)
        local = index - self.offset
        mine = np.flatnonzero((local >= 0) & (local < self.X.shape[0]))
        return mine, local[mine]

    def reset(self, theta: np.ndarray) -> None:
        """Empty the active set under ``theta`` (:meth:`DTCState.reset`)."""
        self.kernel = Hyperparameters.from_vector(np.asarray(theta)).kernel()
        self.Z = self.kernel.scale(self.X)
        self.m = 0
        self.c[:] = 0.0
        self.p[:] = self.kernel.diag(self.X)
        self.u2[:] = 0.0
        self.available[:] = True

    def columns(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(positions, V[:m, rows] [m, k'], X[rows] [k', d])`` for the rows of ``index`` here."""
        mine, rows = self._local(index)
        return mine, self.V[: self.m, rows].copy(), self.X[rows].copy()

    def top(
        self, criterion: str, k: int, noise_var: float, threshold: float
    ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        start = time.perf_counter()
        try:
            return self._top(criterion, k, noise_var, threshold)
        finally:
            self._busy += time.perf_counter() - start

    def _top(
        self, criterion: str, k: int, noise_var: float, threshold: float
    ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """This shard's ``k`` best candidates (``available & p > threshold``).

        Returns
        -------
        n_remaining : int
        score : ndarray of shape (k',), best first (ties: lower index first)
        index : ndarray of int, shape (k',), global row indices
        V_cols : ndarray of shape (m, k')
        X_rows : ndarray of shape (k', d)
        """
        remaining = np.flatnonzero(self.available & (self.p > threshold))
        r = self.y[remaining] - self.c[remaining]
        p = np.maximum(self.p[remaining], 0.0)
        score = _scores(criterion, r, p, self.u2[remaining], noise_var)
        if remaining.size > k:
            part = np.argpartition(-score, k - 1)[:k]
            # keep every row tied with the k-th score, so the merge breaks ties by index
            cut = score[part].min()
            part = np.flatnonzero(score >= cut)
        else:
            part = np.arange(remaining.size)
        order = part[np.lexsort((remaining[part], -score[part]))][:k]
        rows = remaining[order]
        return (
            int(remaining.size),
            score[order],
            rows + self.offset,
            self.V[: self.m, rows].copy(),
            self.X[rows].copy(),
        )

    # -------------------------------------------------------------- insertion
    def extend(self, *args: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Timed :meth:`_extend`."""
        start = time.perf_counter()
        try:
            return self._extend(*args)
        finally:
            self._busy += time.perf_counter() - start

    def _extend(
        self,
        accepted: np.ndarray,
        dropped: np.ndarray,
        Z_J: np.ndarray,
        L_JI: np.ndarray,
        L_JJ: np.ndarray,
        products: bool,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """DESIGN §2 step 2 on this shard's columns, appending ``V_J``.

        Parameters
        ----------
        accepted : ndarray of int, shape (B,)
            Global indices of the block (already pivot-checked by the client).
        dropped : ndarray of int
            Global indices to mark unavailable (numerical duplicates).
        Z_J : ndarray of shape (B, d)
            Scaled inputs of the block.
        L_JI : ndarray of shape (B, m)
        L_JJ : ndarray of shape (B, B)
        products : bool
            Return the reductions of steps 3-5.

        Returns
        -------
        V_I V_J^T [m, B], V_J V_J^T [B, B], V_J y [B]  (this shard's sums), or None.
        """
        m, B = self.m, accepted.size
        V_I = self.V[:m]
        V_J = self.kernel.evaluate_scaled(Z_J, self.Z)
        if m:
            V_J -= L_JI @ V_I
        V_J = solve_lower(L_JJ, V_J)
        self.V[m : m + B] = V_J
        self.p -= np.einsum("ij,ij->j", V_J, V_J)
        _, rows = self._local(accepted)
        self.p[rows] = 0.0
        self.available[rows] = False
        _, gone = self._local(dropped)
        self.available[gone] = False
        self.m = m + B
        if not products:
            return None
        V_J = self.V[m : m + B]
        return V_I @ V_J.T, V_J @ V_J.T, V_J @ self.y

    def mark_unavailable(self, index: np.ndarray) -> None:
        """Numerical duplicates dropped by the client's pivoting."""
        _, rows = self._local(index)
        self.available[rows] = False

    def update(self, *args: Any) -> None:
        """Timed :meth:`_update`."""
        start = time.perf_counter()
        try:
            self._update(*args)
        finally:
            self._busy += time.perf_counter() - start

    def _update(
        self, m: int, Q: np.ndarray, L_MJJ: np.ndarray, b_J: np.ndarray, track_u2: bool
    ) -> None:
        """DESIGN §2 steps 6-7: ``c += U_J^T b_J`` (and ``u2``), ``V_J = V[m:m+B]``."""
        V_I = self.V[:m]
        V_J = self.V[m : m + b_J.size]
        if track_u2:
            U_J = V_J.copy()
            if m:
                U_J -= Q.T @ V_I
            U_J = solve_lower(L_MJJ, U_J)
            self.c += U_J.T @ b_J
            self.u2 += np.einsum("ij,ij->j", U_J, U_J)
        else:
            g = solve_upper_from_lower(L_MJJ, b_J)
            self.c += V_J.T @ g
            if m:
                self.c -= V_I.T @ (Q @ g)

    def gram(self) -> tuple[np.ndarray, np.ndarray]:
        """``(V V^T [m, m], V y [m])`` over this shard's rows (the rebuild's SYRK)."""
        m = self.m
        M = np.zeros((m, m))
        Vy = np.zeros(m)
        for start in range(0, self.X.shape[0], _CHUNK):
            cols = slice(start, start + _CHUNK)
            V_c = self.V[:m, cols]
            M += V_c @ V_c.T
            Vy += V_c @ self.y[cols]
        return M, Vy

    def set_mean(self, w: np.ndarray) -> None:
        """``c = V^T w`` with ``w = L_M^-T b`` [m]."""
        self.c[:] = self.V[: w.size].T @ w

    def compute_u2(self, L_M: np.ndarray) -> None:
        """``u2 = ||L_M^-1 V[:, j]||^2`` from scratch (``L_M`` [m, m])."""
        m = L_M.shape[0]
        for start in range(0, self.X.shape[0], _CHUNK):
            cols = slice(start, start + _CHUNK)
            U = solve_lower(L_M, np.ascontiguousarray(self.V[:m, cols]))
            self.u2[cols] = np.einsum("ij,ij->j", U, U)

    # ---------------------------------------------------------------- M-step
    def nll_pass1(
        self, theta: np.ndarray, Z_I: np.ndarray, L: np.ndarray, cache_bytes: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Pass 1 of :func:`greedygp.dtc.negative_log_likelihood`: ``(V V^T, V y)`` here."""
        kernel = Hyperparameters.from_vector(np.asarray(theta)).kernel()
        m = Z_I.shape[0]
        n_s = self.X.shape[0]
        keep = 8 * m * n_s <= cache_bytes
        self._nll_cache = [] if keep else None
        VVt = np.zeros((m, m))
        Vy = np.zeros(m)
        for start in range(0, n_s, _CHUNK):
            rows = slice(start, start + _CHUNK)
            K_c = kernel.evaluate_scaled(Z_I, kernel.scale(self.X[rows]))
            V_c = solve_lower(L, K_c)
            VVt += V_c @ V_c.T
            Vy += V_c @ self.y[rows]
            if self._nll_cache is not None:
                self._nll_cache.append(K_c)
        return VVt, Vy

    def nll_pass2(
        self, theta: np.ndarray, Z_I: np.ndarray, A_inv: np.ndarray, a: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Pass 2: this shard's :class:`RankOneContraction` sums and ``alpha^T alpha``."""
        hyp = Hyperparameters.from_vector(np.asarray(theta))
        kernel = hyp.kernel()
        sn2 = hyp.noise_var
        m, d = Z_I.shape
        sums = RankOneContraction(m, d)
        alpha_sq = 0.0
        cache = self._nll_cache
        for index, start in enumerate(range(0, self.X.shape[0], _CHUNK)):
            rows = slice(start, start + _CHUNK)
            Z_c = kernel.scale(self.X[rows])
            K_c = cache[index] if cache is not None else kernel.evaluate_scaled(Z_I, Z_c)
            aK = a @ K_c
            alpha_c = (self.y[rows] - aK) / sn2
            alpha_sq += float(alpha_c @ alpha_c)
            E0 = A_inv @ K_c
            E0 *= K_c
            sums.add(E0, K_c, a, alpha_c, aK, Z_c)
        self._nll_cache = None
        return sums.row, sums.EZ, sums.col_z2, alpha_sq


def _result(future: Any, what: str) -> Any:
    try:
        return future.result()
    except (ValueError, np.linalg.LinAlgError):
        raise
    except Exception as error:  # a lost worker surfaces as comm / cancelled errors
        raise ShardLostError(
            f"a Dask worker holding a row shard failed during {what} "
            f"({type(error).__name__}: {error}); its rows are gone, so the fit stops here "
            "rather than return a model built from partial state. Restart the cluster and "
            "call again with the same checkpoint= path to resume from the last completed "
            "EM step."
        ) from error


class ClusterDTCState:
    """The DTC posterior of :class:`greedygp.dtc.DTCState`, its n-sized part on shards.

    Parameters
    ----------
    shards : list of dask actor handles to :class:`ShardActor`, in row order
    n : int
    yty : float
        ``y^T y`` over all rows.
    hyperparameters : Hyperparameters
    capacity : int
    track_u2 : bool
    """

    def __init__(
        self,
        shards: list,
        n: int,
        yty: float,
        hyperparameters: Hyperparameters,
        capacity: int,
        *,
        track_u2: bool,
    ):
        self.shards = shards
        self.n = int(n)
        self.yty = float(yty)
        self.capacity = int(min(capacity, n))
        self.track_u2 = bool(track_u2)
        self.tol = tolerances(np.float64)
        self.bytes_moved = 0
        self.reset(hyperparameters)

    # --------------------------------------------------------------- helpers
    def _all(self, method: str, *args: Any) -> list:
        """Call ``method(*args)`` on every shard concurrently; results in shard order."""
        futures = [getattr(shard, method)(*args) for shard in self.shards]
        self.bytes_moved += sum(_nbytes(a) for a in args) * len(self.shards)
        out = [_result(f, method) for f in futures]
        self.bytes_moved += sum(_nbytes(o) for o in out)
        return out

    def reset(self, hyperparameters: Hyperparameters) -> None:
        """Empty the active set and switch to ``hyperparameters``."""
        self.hyperparameters = hyperparameters
        self.kernel = hyperparameters.kernel()
        self.noise_var = hyperparameters.noise_var
        self.signal_var = self.kernel.signal_var
        cap = self.capacity
        self.m = 0
        self.L = np.zeros((cap, cap))
        self.L_M = np.zeros((cap, cap))
        self.b = np.zeros(cap)
        self.active = np.empty(cap, dtype=np.intp)
        self.X_active = np.empty((cap, 0))
        self.u2_current = True
        self._all("reset", hyperparameters.to_vector())

    @property
    def active_set(self) -> np.ndarray:
        """``I`` [m], in insertion order."""
        return self.active[: self.m]

    @property
    def variance_threshold(self) -> float:
        return self.tol.variance * self.signal_var

    def gather_columns(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``V[:m, index]`` [m, k] and ``X[index]`` [k, d] from the shards holding them."""
        index = np.asarray(index, dtype=np.intp)
        V_cols = np.empty((self.m, index.size))
        X_rows: np.ndarray | None = None
        for positions, V_part, X_part in self._all("columns", index):
            if X_rows is None:
                X_rows = np.empty((index.size, X_part.shape[1]))
            V_cols[:, positions] = V_part
            X_rows[positions] = X_part
        assert X_rows is not None
        return V_cols, X_rows

    # ------------------------------------------------------------- selection
    def top(self, criterion: str, k: int) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        """Merged top ``k`` over shards: ``(n_remaining, index [k'], V cols, X rows)``."""
        if criterion in ("ig", "cs") and not self.u2_current:
            self._all("compute_u2", np.tril(self.L_M[: self.m, : self.m]))
            self.u2_current = True
        parts = self._all("top", criterion, int(k), self.noise_var, self.variance_threshold)
        remaining = sum(part[0] for part in parts)
        score = np.concatenate([part[1] for part in parts])
        index = np.concatenate([part[2] for part in parts])
        V_cols = np.concatenate([part[3] for part in parts], axis=1)
        X_rows = np.concatenate([part[4] for part in parts], axis=0)
        order = np.lexsort((index, -score))[:k]
        return remaining, index[order], V_cols[:, order], X_rows[order]

    def select(self, selector: Selector, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`Selector.select` on the shards: the block, its ``V`` columns and inputs."""
        if count < 1:
            return np.zeros(0, dtype=np.intp), np.zeros((self.m, 0)), np.zeros((0, 0))
        k = 1 if count == 1 else max(1, selector.pool_factor * count)
        remaining, ranked, V_cols, X_rows = self.top(selector.criterion, k)
        if remaining == 0:
            return ranked[:0], V_cols[:, :0], X_rows[:0]
        count = min(count, remaining)
        if count == 1:
            return ranked[:1], V_cols[:, :1], X_rows[:1]
        pool = min(remaining, selector.pool_factor * count)
        ranked, V_cols, X_rows = ranked[:pool], V_cols[:, :pool], X_rows[:pool]
        view = _CandidateView(self.kernel, V_cols, X_rows, ranked)
        block = choose_diverse_block(view, ranked, count, selector.min_novelty)  # type: ignore[arg-type]
        where = view.positions(block)
        return block, V_cols[:, where], X_rows[where]

    # ------------------------------------------------------------- insertion
    def _pivot(self, V_cols: np.ndarray, X_rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """DESIGN §2 step 1 (:meth:`DTCState._pivoted_block`): kept positions and ``L_JJ``."""
        Z_J = self.kernel.scale(X_rows)
        S = self.kernel.evaluate_scaled(Z_J, Z_J) - V_cols.T @ V_cols
        return pivoted_block_cholesky(S, self.variance_threshold)

    def _append(
        self,
        candidates: np.ndarray,
        V_cols: np.ndarray,
        X_rows: np.ndarray,
        products: bool,
    ):
        """Steps 1-2 on all shards; appends ``L``, ``I``, the active inputs."""
        kept, L_JJ = self._pivot(V_cols, X_rows)
        dropped = np.delete(candidates, kept)
        J = candidates[kept]
        if J.size == 0:
            if dropped.size:
                self._all("mark_unavailable", dropped)
            return J, None
        m, B = self.m, J.size
        L_JI = V_cols[:, kept].T.copy()
        Z_J = self.kernel.scale(X_rows[kept])
        parts = self._all("extend", J, dropped, Z_J, L_JI, L_JJ, products)
        end = m + B
        self.L[m:end, :m] = L_JI
        self.L[m:end, m:end] = L_JJ
        self.active[m:end] = J
        if self.X_active.shape[1] != X_rows.shape[1]:
            self.X_active = np.empty((self.capacity, X_rows.shape[1]))
        self.X_active[m:end] = X_rows[kept]
        if not products:
            return J, None
        VIVJ = sum(part[0] for part in parts)
        VJVJ = sum(part[1] for part in parts)
        VJy = sum(part[2] for part in parts)
        return J, (VIVJ, VJVJ, VJy)

    def insert(self, candidates: np.ndarray, V_cols: np.ndarray, X_rows: np.ndarray) -> np.ndarray:
        """:meth:`DTCState.insert` (DESIGN §2 steps 1-8) for a block chosen by :meth:`select`."""
        room = self.capacity - self.m
        candidates, V_cols, X_rows = candidates[:room], V_cols[:, :room], X_rows[:room]
        if candidates.size == 0:
            return candidates
        m = self.m
        J, sums = self._append(candidates, V_cols, X_rows, products=True)
        if sums is None:
            return J
        VIVJ, VJVJ, VJy = sums
        B = J.size
        L_M = self.L_M[:m, :m]
        P = solve_lower(L_M, VIVJ) if m else np.zeros((0, B))
        L_MJJ, _ = jittered_cholesky(self.noise_var * np.eye(B) + VJVJ - P.T @ P)
        b_J = solve_lower(L_MJJ, VJy - P.T @ self.b[:m])
        Q = solve_upper_from_lower(L_M, P) if m else P
        track = self.track_u2 and self.u2_current
        self._all("update", m, Q, L_MJJ, b_J, track)
        if not track:
            self.u2_current = False
        end = m + B
        self.L_M[m:end, :m] = P.T
        self.L_M[m:end, m:end] = L_MJJ
        self.b[m:end] = b_J
        self.m = end
        return J

    def rebuild(self, hyperparameters: Hyperparameters, block_size: int = REBUILD_BLOCK) -> None:
        """:meth:`DTCState.rebuild`: the same active points under ``hyperparameters``."""
        active = self.active_set.copy()
        self.reset(hyperparameters)
        self._rebuild_from(active, block_size)

    def _rebuild_from(self, active: np.ndarray, block_size: int) -> None:
        for start in range(0, active.size, block_size):
            if self.m >= self.capacity:
                break
            block = active[start : start + block_size][: self.capacity - self.m]
            V_cols, X_rows = self.gather_columns(block)
            J, _ = self._append(block, V_cols, X_rows, products=False)
            self.m += J.size
        m = self.m
        if m == 0:
            return
        parts = self._all("gram")
        M = sum(part[0] for part in parts)
        Vy = sum(part[1] for part in parts)
        M[np.diag_indices(m)] += self.noise_var
        L_M, _ = jittered_cholesky(M)
        self.L_M[:m, :m] = np.tril(L_M)
        self.b[:m] = solve_lower(L_M, Vy)
        self._all("set_mean", solve_upper_from_lower(L_M, self.b[:m]))
        self.u2_current = False

    # --------------------------------------------------------------- outputs
    def negative_log_likelihood(self) -> float:
        """:meth:`DTCState.negative_log_likelihood` (eq. 11, corrected sign)."""
        n, m = self.n, self.m
        b = self.b[:m]
        return float(
            0.5 * (n - m) * math.log(self.noise_var)
            + np.sum(np.log(np.diag(self.L_M[:m, :m])))
            + (self.yty - b @ b) / (2.0 * self.noise_var)
            + 0.5 * n * LOG_2PI
        )

    def predictor(self) -> OutputPredictor:
        """Everything prediction needs (standardised units), as :meth:`DTCState.predictor`."""
        if self.m == 0:
            raise ValueError("the active set is empty")
        m = self.m
        L = np.tril(self.L[:m, :m])
        L_M = np.tril(self.L_M[:m, :m])
        alpha = solve_upper_from_lower(L, solve_upper_from_lower(L_M, self.b[:m]))
        return OutputPredictor(
            hyperparameters=self.hyperparameters,
            active_inputs=self.X_active[:m].copy(),
            alpha=alpha,
            chol_active=L.copy(),
            chol_m=L_M.copy(),
        )

    def distributed_nll(self, theta: np.ndarray, cache_bytes: int = 2 << 30):
        """:func:`greedygp.dtc.negative_log_likelihood` for the current active set, sharded."""
        hyp = Hyperparameters.from_vector(theta)
        kernel = hyp.kernel()
        sn2 = hyp.noise_var
        n, m = self.n, self.m
        if m == 0:
            raise ValueError("the active set is empty")
        X_I = self.X_active[:m]
        d = X_I.shape[1]
        Z_I = kernel.scale(X_I)
        K_I = kernel.evaluate_scaled(Z_I, Z_I)
        L, _ = jittered_cholesky(K_I)
        parts = self._all("nll_pass1", theta, Z_I, L, int(cache_bytes))
        M = sum(part[0] for part in parts)
        Vy = sum(part[1] for part in parts)
        M[np.diag_indices(m)] += sn2
        L_M, _ = jittered_cholesky(M)
        b = solve_lower(L_M, Vy)
        nll = (
            0.5 * (n - m) * math.log(sn2)
            + np.sum(np.log(np.diag(L_M)))
            + (self.yty - b @ b) / (2.0 * sn2)
            + 0.5 * n * LOG_2PI
        )
        eye = np.eye(m)
        L_inv = solve_lower(L, eye)
        R = solve_lower(L_M, L_inv)
        A_inv = R.T @ R
        a = solve_upper_from_lower(L, solve_upper_from_lower(L_M, b))
        sums = RankOneContraction(m, d)
        alpha_sq = 0.0
        for row, EZ, col_z2, part_alpha in self._all("nll_pass2", theta, Z_I, A_inv, a):
            sums.row += row
            sums.EZ += EZ
            sums.col_z2 += col_z2
            alpha_sq += part_alpha
        grad = np.zeros(d + 2)
        grad[: d + 1] = sums.hyper_gradient(Z_I)
        W_mm = L_inv.T @ L_inv - sn2 * A_inv - np.outer(a, a)
        grad[: d + 1] -= 0.5 * kernel.contract_hyper_gradient(W_mm * K_I, X_I, X_I)
        trace_m_inv = float(np.sum(solve_lower(L_M, eye) ** 2))
        grad[d + 1] = 0.5 * sn2 * ((n - m) / sn2 + trace_m_inv - alpha_sq)
        return float(nll), grad


class _CandidateView:
    """What :func:`choose_diverse_block` reads of a state, for a gathered pool."""

    def __init__(self, kernel, V_cols: np.ndarray, X_rows: np.ndarray, index: np.ndarray):
        self.kernel = kernel
        self.V_cols = V_cols
        self.Z = kernel.scale(X_rows)
        self.where = {int(j): t for t, j in enumerate(index)}

    def positions(self, index: np.ndarray) -> np.ndarray:
        return np.array([self.where[int(j)] for j in index], dtype=np.intp)

    def conditional_block(self, candidates: np.ndarray) -> np.ndarray:
        t = self.positions(candidates)
        V = self.V_cols[:, t]
        return self.kernel.evaluate_scaled(self.Z[t], self.Z[t]) - V.T @ V


def _nbytes(value: Any) -> int:
    if isinstance(value, np.ndarray):
        return int(value.nbytes)
    if isinstance(value, (tuple, list)):
        return sum(_nbytes(v) for v in value)
    return 8


@dataclass
class DistributedFitResult:
    """Outcome of :func:`fit_dtc_distributed` (mirrors :class:`greedygp.em.FitResult`).

    Attributes
    ----------
    state : ClusterDTCState
    hyperparameters : Hyperparameters
    nll_trace : list of float
    n_m_step_accepted : int
    resumed_from : int or None
        The completed M-step a checkpoint resumed from, if any.
    """

    state: ClusterDTCState
    hyperparameters: Hyperparameters
    nll_trace: list[float] = field(default_factory=list)
    n_m_step_accepted: int = 0
    resumed_from: int | None = None


def _row_parts(client: Any, X: Any, y: Any, n_shards: int):
    """Row shards of ``X`` [n, d] and ``y`` [n] as ``(offset, X parts, y parts)``.

    Dask arrays stay on the cluster (their chunk futures are handed to the actors);
    NumPy arrays are scattered once, one contiguous shard per worker.
    """
    try:
        import dask.array as da
    except ImportError as error:  # pragma: no cover - the extra is missing
        raise ImportError("the Dask backend needs `pip install greedygp[dask]`") from error
    if isinstance(X, da.Array) or isinstance(y, da.Array):
        X = (
            X
            if isinstance(X, da.Array)
            else da.from_array(np.asarray(X), chunks=(X.shape[0] // n_shards or 1, -1))
        )
        y = y if isinstance(y, da.Array) else da.from_array(np.asarray(y), chunks=(X.chunks[0],))
        if X.ndim != 2 or y.ndim != 1 or X.shape[0] != y.shape[0]:
            raise ValueError(
                f"X must be (n, d) and y (n,) with the same n; got {X.shape}, {y.shape}"
            )
        if X.numblocks[1] != 1:
            X = X.rechunk({1: -1})
        if y.chunks[0] != X.chunks[0]:
            y = y.rechunk((X.chunks[0],))
        X_blocks = client.compute(list(X.to_delayed().ravel()))
        y_blocks = client.compute(list(y.to_delayed().ravel()))
        sizes = np.asarray(X.chunks[0])
        # contiguous groups of chunks, balanced by rows
        edges = np.searchsorted(np.cumsum(sizes), np.linspace(0, sizes.sum(), n_shards + 1)[1:-1])
        groups = np.split(np.arange(sizes.size), np.minimum(edges + 1, sizes.size))
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        return [
            (int(offsets[g[0]]), [X_blocks[i] for i in g], [y_blocks[i] for i in g])
            for g in groups
            if g.size
        ]
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64).ravel()
    if X.ndim != 2 or X.shape[0] != y.shape[0]:
        raise ValueError(f"X must be (n, d) and y (n,) with the same n; got {X.shape}, {y.shape}")
    bounds = np.linspace(0, X.shape[0], n_shards + 1).astype(int)
    return [
        (int(lo), [X[lo:hi]], [y[lo:hi]])
        for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)
        if hi > lo
    ]


def start_shards(client: Any, X: Any, y: Any, capacity: int) -> tuple[list, int, float]:
    """One :class:`ShardActor` per worker, holding a contiguous row shard.

    Returns
    -------
    shards : list of actor handles, in row order
    n : int
    yty : float
    """
    workers = sorted(client.scheduler_info()["workers"])
    if not workers:
        raise ValueError("the Dask client has no workers")
    parts = _row_parts(client, X, y, len(workers))
    futures = [
        client.submit(
            ShardActor, offset, Xp, yp, int(capacity), actor=True, workers=[w], pure=False
        )
        for (offset, Xp, yp), w in zip(parts, workers, strict=False)
    ]
    shards = [_result(f, "shard start-up") for f in futures]
    stats = [_result(s.stats(), "shard start-up") for s in shards]
    offsets = [st[0] for st in stats]
    if offsets != sorted(offsets):
        raise RuntimeError("row shards are out of order")
    return shards, int(sum(st[1] for st in stats)), float(sum(st[2] for st in stats))


def _save_checkpoint(path: str | os.PathLike, **state: Any) -> None:
    """Write the small EM state atomically (``.npz``: hyperparameters, active set, trace)."""
    path = os.fspath(path)
    tmp = path + ".tmp.npz"
    np.savez(tmp, **state)
    os.replace(tmp, path)


def _load_checkpoint(path: str | os.PathLike) -> dict | None:
    path = os.fspath(path)
    if not os.path.exists(path):
        return None
    with np.load(path) as data:
        return {key: data[key] for key in data.files}


def fit_dtc_distributed(
    client: Any,
    X: Any,
    y: Any,
    hyperparameters: Hyperparameters,
    *,
    n_active: int,
    selector: Selector,
    batch_size: int = 1,
    n_em_iter: int = 10,
    schedule: str = "incremental",
    m_step_iter: int = 10,
    callback: Callable[[Progress], None] | None = None,
    checkpoint: str | os.PathLike | None = None,
    block_timer: Callable[[str, float], None] | None = None,
) -> DistributedFitResult:
    """:func:`greedygp.em.fit_dtc` with the n-sized state sharded over Dask workers.

    Parameters
    ----------
    client : distributed.Client
    X : dask.array.Array or ndarray of shape (n, d)
        Standardised inputs, chunked by rows (all columns in one chunk).
    y : dask.array.Array or ndarray of shape (n,)
        Standardised targets, chunked like ``X``.
    hyperparameters : Hyperparameters
    n_active, batch_size, n_em_iter, schedule, m_step_iter, callback
        As for :func:`greedygp.em.fit_dtc`. The criterion must be one of
        ``DISTRIBUTED_CRITERIA`` (``random`` and ``sb`` draw from all ``n`` rows on
        the client, which this backend never holds).
    checkpoint : path or None
        ``.npz`` file for the small state, written after each completed M-step; if
        it exists, the fit resumes from it (same data and settings assumed: ``n``,
        ``n_active``, ``n_em_iter``, ``schedule`` are checked).
    block_timer : callable or None
        Called per block with ``(phase, seconds)`` for ``"select"`` and ``"insert"``
        (client wall time) and ``"busy"`` (the slowest shard's cumulative compute
        seconds so far); for benchmarks.

    Returns
    -------
    DistributedFitResult
    """
    if selector.criterion not in DISTRIBUTED_CRITERIA:
        raise ValueError(
            f"criterion {selector.criterion!r} is not available on a Dask cluster; use one of "
            f"{', '.join(DISTRIBUTED_CRITERIA)}"
        )
    if schedule not in ("incremental", "restart"):
        raise ValueError(f"unknown EM schedule {schedule!r}; use 'incremental' or 'restart'")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if n_em_iter < 0:
        raise ValueError(f"n_em_iter must be >= 0, got {n_em_iter}")
    shards, n, yty = start_shards(client, X, y, min(int(n_active), X.shape[0]))
    target = int(min(n_active, n))
    hyp = hyperparameters
    state = ClusterDTCState(
        shards, n, yty, hyp, target, track_u2=selector.criterion in ("ig", "cs")
    )
    result = DistributedFitResult(state=state, hyperparameters=hyp)
    done_m_steps = 0
    first_t = 1 if schedule == "incremental" else 0

    saved = _load_checkpoint(checkpoint) if checkpoint is not None else None
    if saved is not None and checkpoint is not None:
        expected = {"n": n, "n_active": target, "n_em_iter": n_em_iter}
        for key, value in expected.items():
            if int(saved[key]) != value:
                raise ValueError(
                    f"checkpoint {os.fspath(checkpoint)!r} was written for {key} = "
                    f"{int(saved[key])}, this fit has {value}"
                )
        if str(saved["schedule"]) != schedule:
            raise ValueError(f"checkpoint was written for schedule {str(saved['schedule'])!r}")
        hyp = Hyperparameters.from_vector(saved["theta"])
        done_m_steps = int(saved["done_m_steps"])
        result.nll_trace = [float(v) for v in saved["nll_trace"]]
        result.n_m_step_accepted = int(saved["n_m_step_accepted"])
        result.resumed_from = done_m_steps
        state.reset(hyp)
        if schedule == "incremental":
            state._rebuild_from(np.asarray(saved["active"], dtype=np.intp), REBUILD_BLOCK)
        first_t = done_m_steps + 1 if schedule == "incremental" else done_m_steps

    def emit(stage: str, m: int, nll: float | None = None) -> None:
        if callback is not None:
            callback(Progress(stage, m, target, done_m_steps, n_em_iter, nll))

    def grow(goal: int) -> None:
        goal = min(goal, state.capacity)
        while state.m < goal:
            start = time.perf_counter()
            block, V_cols, X_rows = state.select(selector, min(batch_size, goal - state.m))
            picked = time.perf_counter()
            if block.size == 0:
                return
            state.insert(block, V_cols, X_rows)
            if block_timer is not None:
                block_timer("select", picked - start)
                block_timer("insert", time.perf_counter() - picked)
                # the slowest shard's cumulative compute (one more round trip, benchmarks only)
                block_timer("busy", max(state._all("busy_seconds")))
            emit("select", state.m)

    def save() -> None:
        if checkpoint is not None:
            _save_checkpoint(
                checkpoint,
                theta=hyp.to_vector(),
                active=state.active_set.copy(),
                done_m_steps=done_m_steps,
                nll_trace=np.asarray(result.nll_trace),
                n_m_step_accepted=result.n_m_step_accepted,
                n=n,
                n_active=target,
                n_em_iter=n_em_iter,
                schedule=schedule,
            )

    def do_m_step() -> None:
        nonlocal hyp, done_m_steps
        new_hyp, accepted = distributed_m_step(state, hyp, max_iter=m_step_iter)
        done_m_steps += 1
        if accepted:
            state.rebuild(new_hyp)
            result.n_m_step_accepted += 1
            hyp = new_hyp
        result.nll_trace.append(state.negative_log_likelihood())
        save()
        emit("m_step", state.m, result.nll_trace[-1])

    if n_em_iter == 0:
        grow(target)
        result.nll_trace.append(state.negative_log_likelihood())
    elif schedule == "incremental":
        for t in range(first_t, n_em_iter + 1):
            grow(math.ceil(target * t / n_em_iter))
            if t == 1:
                result.nll_trace.append(state.negative_log_likelihood())
            do_m_step()
        if state.m < target:
            grow(target)
            result.nll_trace.append(state.negative_log_likelihood())
    else:
        for t in range(first_t, n_em_iter + 1):
            if t:
                state.reset(hyp)
            grow(target)
            if t == 0:
                result.nll_trace.append(state.negative_log_likelihood())
            if t < n_em_iter:
                do_m_step()
        result.nll_trace.append(state.negative_log_likelihood())
    result.hyperparameters = hyp
    emit("done", state.m, result.nll_trace[-1])
    return result


def distributed_m_step(
    state: ClusterDTCState, hyperparameters: Hyperparameters, *, max_iter: int
) -> tuple[Hyperparameters, bool]:
    """:func:`greedygp.em.m_step` with the NLL and gradient summed over shards."""
    theta0 = hyperparameters.to_vector()

    @guarded
    def objective(theta: np.ndarray) -> tuple[float, np.ndarray]:
        return state.distributed_nll(theta)

    nll_before, _ = objective(theta0)
    result, accepted = minimize_lbfgsb(
        objective,
        theta0,
        max_iter=max_iter,
        bounds=hyperparameter_bounds(theta0.size - 2),
        start_value=nll_before,
    )
    if accepted:
        return Hyperparameters.from_vector(result.x), True
    return hyperparameters, False
