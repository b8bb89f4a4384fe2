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

import io
import json
import math
import os
import sys
import time
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ._blocks import (
    gram,
    insertion_products,
    new_v_rows,
    nll_pass1_sums,
    nll_pass2_sums,
    posterior_u2,
    sb_column_sums,
    sb_scores,
    update_mean,
)
from ._linalg import (
    gram_of_lower_inverse,
    jittered_cholesky,
    lower_inverse,
    pivoted_block_cholesky,
    solve_lower,
    solve_upper_from_lower,
    tolerances,
    working_dtype,
)
from ._optimize import LOG_2PI, OptimizerRecord
from .checkpoint import CheckpointError
from .criteria import (
    CRITERIA,
    Selector,
    _nan_last,
    choose_diverse_block,
    cs_score,
    ig_score,
    me_score,
    top_ranked,
)
from .dtc import RankOneContraction, _float32_or_float64
from .em import REBUILD_BLOCK, Progress, minimize_nll
from .kernels import Hyperparameters
from .model_file import write_atomically
from .predictor import OutputPredictor

__all__ = [
    "ClusterDTCState",
    "DistributedFitResult",
    "ShardActor",
    "ShardLostError",
    "fit_dtc_distributed",
]

#: criteria that draw random candidates (positions drawn on the client, rows on the shards)
SAMPLED_CRITERIA = ("random", "sb")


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

    The column steps of an insertion are those of :class:`greedygp.dtc.DTCState`
    (:mod:`greedygp._blocks`, one implementation for both), applied to this
    shard's columns; the m-sized factors live on the client.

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
    dtype : {"float64", "float32"}
        Working dtype of ``V`` and of the products with it (:func:`working_dtype`);
        ``X``, ``y``, ``c``, ``p``, ``u2`` and every sum returned stay float64.
    """

    def __init__(
        self,
        offset: int,
        X_parts: Sequence[np.ndarray],
        y_parts: Sequence[np.ndarray],
        capacity: int,
        dtype: str = "float64",
    ):
        self.offset = int(offset)
        self.dtype = working_dtype(dtype)
        self.X = np.ascontiguousarray(np.concatenate(list(X_parts)), dtype=np.float64)
        self.y = np.ascontiguousarray(np.concatenate(list(y_parts)).ravel(), dtype=np.float64)
        if self.X.ndim != 2 or self.X.shape[0] != self.y.shape[0]:
            raise ValueError(
                f"shard at row {offset}: X has shape {self.X.shape} but y has {self.y.shape}"
            )
        finite = np.isfinite(self.X).all(axis=1) & np.isfinite(self.y)
        if not finite.all():  # checked here, where the rows are, in one pass
            bad = np.flatnonzero(~finite)
            raise ValueError(
                f"X or y holds NaN or infinity in {bad.size} row(s) of the shard at row "
                f"{offset}, the first at row {offset + int(bad[0])}"
            )
        n_s = self.X.shape[0]
        self.y_work = self.y.astype(self.dtype)
        self.V = np.empty((capacity, n_s), dtype=self.dtype)
        self.c = np.zeros(n_s)
        self.p = np.empty(n_s)
        self.u2 = np.zeros(n_s)
        self.available = np.ones(n_s, dtype=bool)
        self.m = 0
        self._nll_cache: list[np.ndarray] | None = None
        self._busy = 0.0
        self._cpu = 0.0

    # ------------------------------------------------------------ bookkeeping
    def busy_seconds(self) -> tuple[float, float]:
        """``(wall, cpu)`` seconds spent in the timed calls (select, sb sums, extend, update).

        The CPU seconds are the worker process's (one thread per worker assumed).
        """
        return self._busy, self._cpu

    def stats(self) -> tuple[int, int, float]:
        """``(offset, n_s, y_s^T y_s)``."""
        return self.offset, self.X.shape[0], float(self.y @ self.y)

    def peak_memory(self) -> int:
        """Peak resident memory of this worker process in bytes (``ru_maxrss``)."""
        import resource

        return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024

    def _timed(self, method: Callable[..., Any], *args: Any) -> Any:
        wall, cpu = time.perf_counter(), time.process_time()
        try:
            return method(*args)
        finally:
            self._busy += time.perf_counter() - wall
            self._cpu += time.process_time() - cpu

    def _local(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions in ``index`` that this shard holds, and their local rows."""
        index = np.asarray(index, dtype=np.intp)
        local = index - self.offset
        mine = np.flatnonzero((local >= 0) & (local < self.X.shape[0]))
        return mine, local[mine]

    def _columns_out(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``V[:m, rows]`` in float64 [m, k] and ``X[rows]`` [k, d], copied for sending."""
        return self.V[: self.m, rows].astype(np.float64), self.X[rows].copy()

    def reset(self, hyperparameters: Hyperparameters) -> None:
        """Empty the active set under ``hyperparameters`` (:meth:`DTCState.reset`)."""
        self.kernel = hyperparameters.kernel()
        self.Z = self.kernel.scale(self.X)
        self.Z_work = self.Z if self.dtype == np.float64 else self.Z.astype(self.dtype)
        self.m = 0
        self.c[:] = 0.0
        self.p[:] = self.kernel.diag(self.X)
        self.u2[:] = 0.0
        self.available[:] = True

    def columns(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(positions, V[:m, rows] [m, k'], X[rows] [k', d])`` for the rows of ``index`` here."""
        mine, rows = self._local(index)
        return (mine, *self._columns_out(rows))

    # ------------------------------------------------------------- selection
    def _remaining(self, threshold: float) -> np.ndarray:
        """Local rows that may still be inserted (:meth:`DTCState.candidate_mask`)."""
        return np.flatnonzero(self.available & (self.p > threshold))

    def top(
        self, criterion: str, k: int, noise_var: float, threshold: float
    ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """This shard's ``k`` best candidates by a per-row criterion.

        Returns
        -------
        n_remaining : int
        score : ndarray of shape (k',), best first (ties: lower index first)
        index : ndarray of int, shape (k',), global row indices
        V_cols : ndarray of shape (m, k')
        X_rows : ndarray of shape (k', d)
        """
        return self._timed(self._top, criterion, k, noise_var, threshold)

    def _top(self, criterion: str, k: int, noise_var: float, threshold: float):
        remaining = self._remaining(threshold)
        r = self.y[remaining] - self.c[remaining]
        p = np.maximum(self.p[remaining], 0.0)
        # NaN last, as Selector.select ranks it: a NaN k-th score made the cut NaN and
        # ``score >= cut`` empty, so the shard sent no candidate at all
        score = _nan_last(_scores(criterion, r, p, self.u2[remaining], noise_var))
        if remaining.size > k:
            part = np.argpartition(-score, k - 1)[:k]
            # keep every row tied with the k-th score, so the merge breaks ties by index
            cut = score[part].min()
            part = np.flatnonzero(score >= cut)
        else:
            part = np.arange(remaining.size)
        order = part[np.lexsort((remaining[part], -score[part]))][:k]
        rows = remaining[order]
        return (int(remaining.size), score[order], rows + self.offset, *self._columns_out(rows))

    def candidate_count(self, threshold: float) -> int:
        """How many rows here may still be inserted."""
        return int(self._remaining(threshold).size)

    def pick(
        self, ranks: np.ndarray, threshold: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The rows at positions ``ranks`` of this shard's remaining rows (in row order).

        Returns
        -------
        index : ndarray of int, shape (k,), global row indices
        V_cols : ndarray of shape (m, k)
        X_rows : ndarray of shape (k, d)
        p : ndarray of shape (k,)
        """
        rows = self._remaining(threshold)[np.asarray(ranks, dtype=np.intp)]
        return (rows + self.offset, *self._columns_out(rows), self.p[rows].copy())

    def sb_sums(
        self,
        Z_candidates: np.ndarray,
        V_candidates: np.ndarray,
        p_candidates: np.ndarray,
        threshold: float,
        group_size: int = 64,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:func:`greedygp._blocks.sb_column_sums` over this shard, candidates in groups."""
        return self._timed(
            self._sb_sums, Z_candidates, V_candidates, p_candidates, threshold, group_size
        )

    def _sb_sums(self, Z_c, V_c, p_c, threshold, group_size):
        r = Z_c.shape[0]
        Vv, vv, vy = np.zeros((self.m, r)), np.zeros(r), np.zeros(r)
        for start in range(0, r, group_size):
            g = slice(start, start + group_size)
            Vv[:, g], vv[g], vy[g] = sb_column_sums(
                self.kernel, Z_c[g], V_c[:, g], p_c[g], threshold, self.Z, self.V[: self.m], self.y
            )
        return Vv, vv, vy

    # -------------------------------------------------------------- insertion
    def extend(
        self,
        accepted: np.ndarray,
        dropped: np.ndarray,
        Z_J: np.ndarray,
        L_JI: np.ndarray,
        L_JJ: np.ndarray,
        products: bool,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """DESIGN §2 step 2 on this shard's columns (:func:`greedygp._blocks.new_v_rows`).

        Parameters
        ----------
        accepted : ndarray of int, shape (B,)
            Global indices of the block (already pivot-checked by the client).
        dropped : ndarray of int
            Global indices to mark unavailable (numerical duplicates).
        Z_J : ndarray of shape (B, d)
            Scaled inputs of the block (float64).
        L_JI : ndarray of shape (B, m)
        L_JJ : ndarray of shape (B, B)
        products : bool
            Return the sums of steps 3-5.

        Returns
        -------
        V_I V_J^T [m, B], V_J V_J^T [B, B], V_J y [B]  (this shard's sums), or None.
        """
        return self._timed(self._extend, accepted, dropped, Z_J, L_JI, L_JJ, products)

    def _extend(self, accepted, dropped, Z_J, L_JI, L_JJ, products):
        m, B = self.m, accepted.size
        V_I = self.V[:m]
        Z_J = Z_J if self.dtype == np.float64 else Z_J.astype(self.dtype)
        self.V[m : m + B] = new_v_rows(self.kernel, Z_J, self.Z_work, L_JI, L_JJ, V_I, self.p)
        _, rows = self._local(accepted)
        self.p[rows] = 0.0
        self.available[rows] = False
        _, gone = self._local(dropped)
        self.available[gone] = False
        self.m = m + B
        if not products:
            return None
        return insertion_products(V_I, self.V[m : m + B], self.y_work)

    def mark_unavailable(self, index: np.ndarray) -> None:
        """Numerical duplicates dropped by the client's pivoting."""
        _, rows = self._local(index)
        self.available[rows] = False

    def update(
        self, m: int, Q: np.ndarray, L_MJJ: np.ndarray, b_J: np.ndarray, track_u2: bool
    ) -> None:
        """DESIGN §2 steps 6-7 (:func:`greedygp._blocks.update_mean`), ``V_J = V[m:m+B]``."""
        self._timed(
            update_mean,
            self.V[:m],
            self.V[m : m + b_J.size],
            Q,
            L_MJJ,
            b_J,
            self.c,
            self.u2 if track_u2 else None,
        )

    def gram(self) -> tuple[np.ndarray, np.ndarray]:
        """``(V V^T [m, m], V y [m])`` over this shard's rows (the rebuild's SYRK)."""
        return gram(self.V[: self.m], self.y_work)

    def set_mean(self, w: np.ndarray) -> None:
        """``c = V^T w`` with ``w = L_M^-T b`` [m]."""
        self.c[:] = self.V[: w.size].T @ w.astype(self.dtype)

    def compute_u2(self, L_M: np.ndarray) -> None:
        """``u2 = ||L_M^-1 V[:, j]||^2`` from scratch (``L_M`` [m, m])."""
        posterior_u2(self.V[: L_M.shape[0]], L_M, self.u2)

    # ---------------------------------------------------------------- M-step
    def nll_pass1(
        self,
        hyperparameters: Hyperparameters,
        Z_I: np.ndarray,
        L: np.ndarray,
        cache_bytes: int,
        dtype: str,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Pass 1 of the NLL here (:func:`greedygp._blocks.nll_pass1_sums`): ``(V V^T, V y)``."""
        work = working_dtype(dtype)
        kernel = hyperparameters.kernel()
        m = Z_I.shape[0]
        copies = 1 if kernel.derivative_is_kernel else 2
        keep = work.itemsize * m * self.X.shape[0] * copies <= cache_bytes
        VVt, Vy, self._nll_cache = nll_pass1_sums(kernel, Z_I, L, self.X, self.y, work, keep=keep)
        return VVt, Vy

    def nll_pass2(
        self,
        hyperparameters: Hyperparameters,
        Z_I: np.ndarray,
        A_inv: np.ndarray,
        a: np.ndarray,
        dtype: str,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float | None, float]:
        """Pass 2 here (:func:`greedygp._blocks.nll_pass2_sums`): the contraction's sums.

        Returns
        -------
        row [m], EZ [m, d], col_z2 [d], value_sum (None for SE), alpha^T alpha
        """
        sums, alpha_sq = nll_pass2_sums(
            hyperparameters.kernel(),
            Z_I,
            A_inv,
            a,
            hyperparameters.noise_var,
            self.X,
            self.y,
            working_dtype(dtype),
            cache=self._nll_cache,
        )
        self._nll_cache = None
        return sums.row, sums.EZ, sums.col_z2, sums.value_sum, alpha_sq


def _lost(what: str, error: Exception) -> ShardLostError:
    return ShardLostError(
        f"a Dask worker holding a row shard failed during {what} "
        f"({type(error).__name__}: {error}); its rows are gone, so the fit stops here "
        "rather than return a model built from partial state. Restart the cluster and "
        "call again with the same checkpoint= path to resume from the last completed "
        "EM step."
    )


def _result(future: Any, what: str) -> Any:
    try:
        return future.result()
    except (ValueError, np.linalg.LinAlgError):
        raise
    except Exception as error:  # a lost worker surfaces as comm / cancelled errors
        raise _lost(what, error) from error


def _call(shard: Any, method: str, *args: Any) -> Any:
    """``shard.method(*args)``'s future; an actor whose worker is gone raises on the call."""
    try:
        return getattr(shard, method)(*args)
    except Exception as error:  # RuntimeError("Worker holding Actor was lost ...")
        raise _lost(method, error) from error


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
    dtype : {"float64", "float32"} or None
        The shards' working dtype; the duplicate threshold is keyed by it, as in
        :class:`greedygp.dtc.DTCState`.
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
        dtype: np.dtype | str | None = None,
    ):
        self.shards = shards
        self.n = int(n)
        self.yty = float(yty)
        self.capacity = int(min(capacity, n))
        self.track_u2 = bool(track_u2)
        self.dtype = working_dtype(dtype)
        self.tol = tolerances(self.dtype)
        self.bytes_moved = 0
        self.reset(hyperparameters)

    # --------------------------------------------------------------- helpers
    def _all(self, method: str, *args: Any) -> list:
        """Call ``method(*args)`` on every shard concurrently; results in shard order."""
        futures = [_call(shard, method, *args) for shard in self.shards]
        self.bytes_moved += sum(_nbytes(a) for a in args) * len(self.shards)
        out = [_result(f, method) for f in futures]
        self.bytes_moved += sum(_nbytes(o) for o in out)
        return out

    def _each(self, method: str, per_shard: Sequence[tuple]) -> list:
        """Call ``method(*per_shard[s])`` on shard ``s``, concurrently; results in shard order."""
        futures = [
            _call(shard, method, *args)
            for shard, args in zip(self.shards, per_shard, strict=True)
        ]
        self.bytes_moved += sum(_nbytes(a) for args in per_shard for a in args)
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
        self._all("reset", hyperparameters)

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
        if selector.criterion in SAMPLED_CRITERIA:
            return self._select_sampled(selector, count)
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

    def _select_sampled(
        self, selector: Selector, count: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``random`` and ``sb``: the draws of :meth:`Selector.select`, made shard-wise.

        :meth:`Selector.select` draws ``rng.choice(remaining, size)`` from the
        remaining rows in row order. That equals ``remaining[rng.choice(n_r, size)]``
        (NumPy draws positions, then indexes), so the client draws the same
        positions from the total count ``n_r`` and the same stream, and the shards,
        contiguous and in row order, turn each position into their row: the same
        candidates as the single-process fit, for the same seed.
        """
        threshold = self.variance_threshold
        counts = np.asarray(self._all("candidate_count", threshold), dtype=np.intp)
        total = int(counts.sum())
        empty = np.zeros(0, dtype=np.intp), np.zeros((self.m, 0)), np.zeros((0, 0))
        if total == 0:
            return empty
        count = min(count, total)
        size = (
            count if selector.criterion == "random" else min(total, selector.n_candidates * count)
        )
        positions = selector.rng.choice(total, size=size, replace=False)
        index, V_cols, X_rows, p = self._pick(positions, counts)
        if selector.criterion == "random":
            return index, V_cols, X_rows
        score = _nan_last(self._sb_scores(V_cols, X_rows, p))  # np.argmax takes a NaN first
        if count == 1:
            best = [int(np.argmax(score))]
            return index[best], V_cols[:, best], X_rows[best]
        pool = min(size, selector.pool_factor * count)
        order = top_ranked(score, index, pool)  # as Selector.select ranks its pool
        view = _CandidateView(self.kernel, V_cols[:, order], X_rows[order], index[order])
        block = choose_diverse_block(view, index[order], count, selector.min_novelty)  # type: ignore[arg-type]
        where = view.positions(block)
        return block, view.V_cols[:, where], X_rows[order][where]

    def _pick(
        self, positions: np.ndarray, counts: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Rows at ``positions`` of all remaining rows: global index, ``V`` cols, ``X``, ``p``."""
        starts = np.concatenate([[0], np.cumsum(counts)])
        shard_of = np.searchsorted(starts, positions, side="right") - 1
        parts = self._each(
            "pick",
            [
                (positions[shard_of == s] - starts[s], self.variance_threshold)
                for s in range(len(self.shards))
            ],
        )
        k = positions.size
        index = np.empty(k, dtype=np.intp)
        V_cols = np.empty((self.m, k))
        X_rows: np.ndarray | None = None
        p = np.empty(k)
        for s, (idx, V_part, X_part, p_part) in enumerate(parts):
            mine = np.flatnonzero(shard_of == s)
            if X_rows is None:
                X_rows = np.empty((k, X_part.shape[1]))
            index[mine], V_cols[:, mine], X_rows[mine], p[mine] = idx, V_part, X_part, p_part
        assert X_rows is not None
        return index, V_cols, X_rows, p

    def _sb_scores(self, V_cols: np.ndarray, X_rows: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Smola–Bartlett scores (:func:`greedygp._blocks.sb_scores`) of the candidates."""
        m = self.m
        parts = self._all("sb_sums", self.kernel.scale(X_rows), V_cols, p, self.variance_threshold)
        Vv = sum(part[0] for part in parts)
        vv = sum(part[1] for part in parts)
        vy = sum(part[2] for part in parts)
        return sb_scores(Vv, vv, vy, np.tril(self.L_M[:m, :m]), self.b[:m], self.noise_var)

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

    def distributed_nll(
        self,
        theta: np.ndarray,
        cache_bytes: int = 2 << 30,
        dtype: np.dtype | str | None = None,
    ) -> tuple[float, np.ndarray]:
        """:func:`greedygp.dtc.negative_log_likelihood` for the current active set, sharded.

        Parameters
        ----------
        theta : ndarray of shape (d + 2,)
            Log hyperparameters of the state's kernel.
        cache_bytes : int
            Per shard: keep ``K_{I,s}`` between the passes if it fits.
        dtype : {"float64", "float32"} or None
            Precision of the n-sized products, as in
            :func:`greedygp.dtc.negative_log_likelihood` (the m x m algebra and the
            sums stay float64).

        Returns
        -------
        nll : float
        grad : ndarray of shape (d + 2,)
        """
        work = working_dtype(dtype)
        hyp = self.hyperparameters.with_vector(theta)
        kernel = hyp.kernel()
        sn2 = hyp.noise_var
        n, m = self.n, self.m
        if m == 0:
            raise ValueError("the active set is empty")
        X_I = self.X_active[:m]
        d = X_I.shape[1]
        Z_I = kernel.scale(X_I)
        K_I, K_I_prime = kernel.evaluate_scaled_with_derivative(Z_I, Z_I)
        L, _ = jittered_cholesky(K_I)
        if work != np.float64:  # float32 only where it can hold the active set
            work = _float32_or_float64(L, kernel.signal_var, work)
        parts = self._all("nll_pass1", hyp, Z_I, L, int(cache_bytes), work.name)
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
        # A^-1 = L^-T M^-1 L^-1 = R^T R with R = L_M^-1 L^-1; a = L^-T L_M^-T b
        L_inv = lower_inverse(L)
        R = solve_lower(L_M, L_inv)
        A_inv = R.T @ R
        a = solve_upper_from_lower(L, solve_upper_from_lower(L_M, b))
        sums = RankOneContraction(m, d)
        alpha_sq = 0.0
        for row, EZ, col_z2, value_sum, part_alpha in self._all(
            "nll_pass2", hyp, Z_I, A_inv, a, work.name
        ):
            sums.row += row
            sums.EZ += EZ
            sums.col_z2 += col_z2
            if value_sum is not None:
                sums.value_sum = (sums.value_sum or 0.0) + value_sum
            alpha_sq += part_alpha
        grad = np.zeros(d + 2)
        grad[: d + 1] = sums.hyper_gradient(Z_I)
        # K_I term: W_mm = K_I^-1 - sn2 A^-1 - a a^T
        W_mm = gram_of_lower_inverse(L_inv) - sn2 * A_inv - np.outer(a, a)
        E_mm, E_mm_prime = kernel.weighted(W_mm, K_I, K_I_prime)
        grad[: d + 1] -= 0.5 * kernel.contract_hyper_gradient(E_mm, X_I, X_I, E_mm_prime)
        trace_m_inv = float(np.sum(lower_inverse(L_M) ** 2))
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
    optimizer : OptimizerRecord
        How the M-steps' L-BFGS-B runs ended, over the whole fit: a resumed fit
        continues the record its checkpoint saved, so it equals the uninterrupted
        fit's. ``n_runs`` and ``n_accepted`` always cover every M-step (every
        checkpoint has ``done_m_steps`` and ``n_m_step_accepted``); ``status``,
        ``message`` and ``n_failed`` do not cover the first
        ``optimizer_unknown_runs`` of them.
    optimizer_unknown_runs : int
        The first M-steps whose status, message and failed evaluations are not
        known: those run before a resume from a checkpoint written before they were
        saved there (0 otherwise). Then ``optimizer.status`` is the highest of the
        other runs' (-1 if none) and ``optimizer.n_failed`` a lower bound.
    """

    state: ClusterDTCState
    hyperparameters: Hyperparameters
    nll_trace: list[float] = field(default_factory=list)
    n_m_step_accepted: int = 0
    resumed_from: int | None = None
    optimizer: OptimizerRecord = field(default_factory=OptimizerRecord)
    optimizer_unknown_runs: int = 0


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
        _known_row_chunks(X=X, y=y)
        if np.ndim(X) != 2 or np.ndim(y) != 1 or np.shape(X)[0] != np.shape(y)[0]:
            raise ValueError(
                f"X must be (n, d) and y (n,) with the same n; got {np.shape(X)}, {np.shape(y)}"
            )
        X = (
            X
            if isinstance(X, da.Array)
            else da.from_array(np.asarray(X), chunks=(X.shape[0] // n_shards or 1, -1))
        )
        y = y if isinstance(y, da.Array) else da.from_array(np.asarray(y), chunks=(X.chunks[0],))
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
    y = np.asarray(y, dtype=np.float64)
    if X.ndim != 2 or y.ndim != 1 or X.shape[0] != y.shape[0]:
        raise ValueError(f"X must be (n, d) and y (n,) with the same n; got {X.shape}, {y.shape}")
    bounds = np.linspace(0, X.shape[0], n_shards + 1).astype(int)
    return [
        (int(lo), [X[lo:hi]], [y[lo:hi]])
        for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)
        if hi > lo
    ]


def client_workers(client: Any) -> list[str]:
    """The addresses of the client's workers, sorted; refuses a closed client or no workers.

    Checked before anything is computed: with no worker, a Dask computation waits
    for one forever.
    """
    if getattr(client, "status", "running") in ("closing", "closed"):
        raise ValueError(
            "the Dask client is closed: start a new one (e.g. `from distributed import "
            "Client; client = Client()`)"
        )
    workers = sorted(client.scheduler_info().get("workers", {}))
    if not workers:
        raise ValueError(
            "the Dask client has no workers (the fit would wait for one forever): start "
            "some, or call client.wait_for_workers(n) first"
        )
    return workers


def start_shards(
    client: Any, X: Any, y: Any, capacity: int, dtype: np.dtype | str | None = None
) -> tuple[list, int, float]:
    """One :class:`ShardActor` per worker, holding a contiguous row shard.

    Returns
    -------
    shards : list of actor handles, in row order
    n : int
    yty : float
    """
    if not callable(getattr(client, "scheduler_info", None)):
        raise TypeError(
            f"client must be a dask.distributed Client, got {type(client).__name__} "
            "(e.g. `from distributed import Client; client = Client()`)"
        )
    workers = client_workers(client)
    parts = _row_parts(client, X, y, len(workers))
    futures = [
        client.submit(
            ShardActor,
            offset,
            Xp,
            yp,
            int(capacity),
            working_dtype(dtype).name,
            actor=True,
            workers=[w],
            pure=False,
        )
        for (offset, Xp, yp), w in zip(parts, workers, strict=False)
    ]
    shards = [_result(f, "shard start-up") for f in futures]
    stats = [_result(_call(s, "stats"), "shard start-up") for s in shards]
    offsets = [st[0] for st in stats]
    if offsets != sorted(offsets):
        raise RuntimeError("row shards are out of order")
    return shards, int(sum(st[1] for st in stats)), float(sum(st[2] for st in stats))


#: what a checkpoint of :func:`fit_dtc_distributed` holds besides its settings
_CHECKPOINT_STATE = (
    "theta", "active", "done_m_steps", "nll_trace", "n_m_step_accepted", "rng_state", "in_growth"
)
#: the optimiser's record of the M-steps done, in checkpoints written since it was
#: kept (optional: an older checkpoint resumes with those runs' outcome unknown,
#: :attr:`DistributedFitResult.optimizer_unknown_runs`); its run and acceptance counts
#: are ``done_m_steps`` and ``n_m_step_accepted``
_CHECKPOINT_OPTIMIZER = (
    "optimizer_status", "optimizer_message", "optimizer_n_failed", "optimizer_unknown_runs"
)


def _computed(array: Any) -> np.ndarray:
    """``array`` as NumPy: a dask array is computed, anything else converted."""
    return np.asarray(array.compute() if hasattr(array, "compute") else array)


def _save_checkpoint(path: str | os.PathLike, **state: Any) -> None:
    """Write the small EM state atomically (``.npz``: hyperparameters, active set, trace).

    The file is complete or untouched, also after a power loss and with two writers
    (:func:`greedygp.model_file.write_atomically`).
    """
    buffer = io.BytesIO()
    np.savez(buffer, **state)
    write_atomically(path, buffer.getvalue())


def _load_checkpoint(path: str | os.PathLike) -> dict | None:
    """The state :func:`_save_checkpoint` wrote at ``path``; None if there is no file.

    Raises
    ------
    CheckpointError
        If ``path`` is a directory, or the file is not a readable checkpoint of
        :func:`fit_dtc_distributed` (the message names it and what to do).
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        raise CheckpointError(
            f"checkpoint {path!r} is a directory; fit_dtc_distributed keeps its checkpoint "
            "in one .npz file (a directory is the estimators' checkpoint=): pass a file path"
        )
    if not os.path.exists(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            saved = {key: data[key] for key in data.files}
    except (OSError, EOFError, ValueError, TypeError, AttributeError, zipfile.BadZipFile) as exc:
        # TypeError, AttributeError: a plain .npy file (an array, not an archive)
        raise CheckpointError(
            f"checkpoint {path!r} is unreadable ({type(exc).__name__}: {exc}); remove it to "
            "start the fit afresh"
        ) from exc
    missing = [key for key in _CHECKPOINT_STATE if key not in saved]
    if missing:
        raise CheckpointError(
            f"checkpoint {path!r} is not one of fit_dtc_distributed (it has no "
            f"{', '.join(missing)}); remove it or use another path"
        )
    return saved


def _saved_optimizer_record(
    saved: dict, done_m_steps: int, n_accepted: int
) -> tuple[OptimizerRecord, int]:
    """The optimiser's record of a checkpoint's ``done_m_steps`` M-steps, and its unknown runs.

    A checkpoint written before the record was saved gives the counts it has (runs,
    accepted) with no status and no failed evaluation, and all its M-steps unknown.
    """
    if not all(key in saved for key in _CHECKPOINT_OPTIMIZER):
        return OptimizerRecord(n_runs=done_m_steps, n_accepted=n_accepted), done_m_steps
    record = OptimizerRecord(
        status=int(saved["optimizer_status"]),
        message=str(saved["optimizer_message"]),
        n_runs=done_m_steps,
        n_accepted=n_accepted,
        n_failed=int(saved["optimizer_n_failed"]),
    )
    return record, int(saved["optimizer_unknown_runs"])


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
    dtype: np.dtype | str | None = None,
    checkpoint: str | os.PathLike | None = None,
    checkpoint_blocks: int | None = None,
    block_timer: Callable[[str, Any], None] | None = None,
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
        As for :func:`greedygp.em.fit_dtc`. Every criterion of
        :data:`greedygp.criteria.CRITERIA` is available: the per-row ones score on
        the shards; ``random`` and ``sb`` draw the positions of their candidates on
        the client from ``selector.rng`` exactly as :meth:`Selector.select` does,
        and the shards map them to rows (the same candidates for the same seed).
    dtype : {"float64", "float32"} or None
        Working dtype of the sharded ``V`` and of every n-sized product (selection,
        rebuild and the M-step's NLL), with the m x m factors, ``c``, ``p``, ``u2``
        and all sums over rows in float64 (:class:`greedygp.dtc.DTCState`'s
        ``dtype``); float32 halves the n-sized memory. An M-step whose float32 NLL
        fails at its start runs in float64, with a warning (as :func:`greedygp.em.m_step`).
    checkpoint : path or None
        ``.npz`` file for the small state (hyperparameters, active set, NLL trace,
        the selector's random state), written after each completed M-step and,
        with ``checkpoint_blocks``, during growth; if it exists, the fit resumes
        from it (same data and settings: ``n``, ``n_active``, ``n_em_iter``,
        ``schedule``, the criterion and the batch size are checked, and, in files
        written since this check, ``dtype``, ``m_step_iter``, the kernel, the starting
        hyperparameters and the first, middle and last rows of ``X`` and ``y``)
        by rebuilding the saved active set. The optimiser's record of the M-steps
        done is saved too, so a resumed fit's ``optimizer`` covers the whole fit; a
        checkpoint written before it was saved still resumes, its M-steps counted in
        ``optimizer.n_runs`` and ``n_accepted`` but their status and failed
        evaluations unknown (``optimizer_unknown_runs``). A directory, or a file
        that is not a readable checkpoint, raises
        :class:`greedygp.checkpoint.CheckpointError`.
    checkpoint_blocks : int or None
        Also write the checkpoint every this many inserted blocks.
    block_timer : callable or None
        Called per block with ``(phase, value)``: ``"select"`` and ``"insert"``
        (client wall seconds), ``"busy"`` (per shard, ``(wall, cpu)`` seconds spent
        computing so far; one more round trip) and ``"m"``; for benchmarks.

    Returns
    -------
    DistributedFitResult
    """
    if selector.criterion not in CRITERIA:
        raise ValueError(
            f"unknown criterion {selector.criterion!r}; choose one of {', '.join(CRITERIA)}"
        )
    if schedule not in ("incremental", "restart"):
        raise ValueError(f"unknown EM schedule {schedule!r}; use 'incremental' or 'restart'")
    for name, count, low, optional in (
        ("n_active", n_active, 1, False),
        ("batch_size", batch_size, 1, False),
        ("n_em_iter", n_em_iter, 0, False),
        ("m_step_iter", m_step_iter, 1, False),
        ("checkpoint_blocks", checkpoint_blocks, 1, True),
    ):
        if optional and count is None:
            continue
        if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < low:
            either = " or None" if optional else ""
            raise ValueError(f"{name} must be an integer >= {low}{either}, got {count!r}")
    if not hasattr(X, "shape"):  # a list: as NumPy does (dask arrays have a shape)
        X = np.asarray(X, dtype=np.float64)
    if not hasattr(y, "shape"):
        y = np.asarray(y, dtype=np.float64)
    d = X.shape[1] if len(getattr(X, "shape", ())) == 2 else None
    if d is not None and hyperparameters.lengthscale.size != d:
        raise ValueError(
            f"hyperparameters have {hyperparameters.lengthscale.size} length scales, but X "
            f"has {d} columns"
        )
    work = working_dtype(dtype)
    shards, n, yty = start_shards(client, X, y, min(int(n_active), X.shape[0]), work)
    target = int(min(n_active, n))
    hyp = hyperparameters
    state = ClusterDTCState(
        shards, n, yty, hyp, target, track_u2=selector.criterion in ("ig", "cs"), dtype=work
    )
    result = DistributedFitResult(state=state, hyperparameters=hyp)
    done_m_steps = 0
    first_t = 1 if schedule == "incremental" else 0
    resumed_in_growth = False
    settings = {
        "n": n,
        "n_active": target,
        "n_em_iter": n_em_iter,
        "batch_size": batch_size,
        "schedule": schedule,
        "criterion": selector.criterion,
    }

    # checked too, but only where the file has them (files before these were saved
    # resume as before): the dtype, the M-step's iterations, the kernel, the starting
    # hyperparameters and three rows of the data (first, middle, last), which catch
    # other data of the same size without a pass over it
    probe = np.unique([0, n // 2, n - 1])
    settings_since_v2 = {
        "dtype": work.name,
        "m_step_iter": int(m_step_iter),
        "kernel": hyperparameters.kernel_name,
        "theta0": hyperparameters.to_vector(),
        "data_probe": np.concatenate(
            [np.asarray(_computed(X[probe]), dtype=np.float64).ravel(),
             np.asarray(_computed(y[probe]), dtype=np.float64).ravel()]
        ),
    }

    saved = _load_checkpoint(checkpoint) if checkpoint is not None else None
    if saved is not None and checkpoint is not None:
        for key, value in settings.items():
            found = saved[key].item() if key in saved else None
            if found != value:
                raise ValueError(
                    f"checkpoint {os.fspath(checkpoint)!r} was written for {key} = "
                    f"{found!r}, this fit has {value!r}"
                )
        for key, value in settings_since_v2.items():
            if key in saved and not np.array_equal(saved[key], np.asarray(value)):
                what = ("other data (rows 0, n/2 and n-1 differ)" if key == "data_probe"
                        else f"{key} = {saved[key]!r}, this fit has {value!r}")
                raise ValueError(
                    f"checkpoint {os.fspath(checkpoint)!r} was written for {what}; "
                    "resume with the same data and settings, or use another path"
                )
        hyp = hyperparameters.with_vector(saved["theta"])
        done_m_steps = int(saved["done_m_steps"])
        result.nll_trace = [float(v) for v in saved["nll_trace"]]
        result.n_m_step_accepted = int(saved["n_m_step_accepted"])
        result.resumed_from = done_m_steps
        result.optimizer, result.optimizer_unknown_runs = _saved_optimizer_record(
            saved, done_m_steps, result.n_m_step_accepted
        )
        selector.rng.bit_generator.state = json.loads(str(saved["rng_state"]))
        resumed_in_growth = bool(saved["in_growth"])
        state.reset(hyp)
        if schedule == "incremental" or resumed_in_growth:
            state._rebuild_from(np.asarray(saved["active"], dtype=np.intp), REBUILD_BLOCK)
        first_t = done_m_steps + 1 if schedule == "incremental" else done_m_steps

    def emit(stage: str, m: int, nll: float | None = None) -> None:
        if callback is not None:
            callback(Progress(stage, m, target, done_m_steps, n_em_iter, nll))

    def save(in_growth: bool) -> None:
        if checkpoint is not None:
            _save_checkpoint(
                checkpoint,
                theta=hyp.to_vector(),
                active=state.active_set.copy(),
                done_m_steps=done_m_steps,
                nll_trace=np.asarray(result.nll_trace),
                n_m_step_accepted=result.n_m_step_accepted,
                optimizer_status=result.optimizer.status,
                optimizer_message=result.optimizer.message,
                optimizer_n_failed=result.optimizer.n_failed,
                optimizer_unknown_runs=result.optimizer_unknown_runs,
                rng_state=json.dumps(selector.rng.bit_generator.state),
                in_growth=in_growth,
                **settings,
                **settings_since_v2,
            )

    def grow(goal: int) -> None:
        goal = min(goal, state.capacity)
        blocks = 0
        while state.m < goal:
            start = time.perf_counter()
            block, V_cols, X_rows = state.select(selector, min(batch_size, goal - state.m))
            picked = time.perf_counter()
            if block.size == 0:
                return
            state.insert(block, V_cols, X_rows)
            blocks += 1
            if block_timer is not None:
                block_timer("select", picked - start)
                block_timer("insert", time.perf_counter() - picked)
                block_timer("busy", state._all("busy_seconds"))
                block_timer("m", state.m)
            if checkpoint_blocks is not None and blocks % checkpoint_blocks == 0:
                save(in_growth=True)
            emit("select", state.m)

    def do_m_step() -> None:
        nonlocal hyp, done_m_steps
        new_hyp, accepted = distributed_m_step(
            state, hyp, max_iter=m_step_iter, dtype=work, record=result.optimizer
        )
        done_m_steps += 1
        if accepted:
            state.rebuild(new_hyp)
            result.n_m_step_accepted += 1
            hyp = new_hyp
        result.nll_trace.append(state.negative_log_likelihood())
        save(in_growth=False)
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
            if t and not resumed_in_growth:
                state.reset(hyp)
            resumed_in_growth = False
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
    state: ClusterDTCState,
    hyperparameters: Hyperparameters,
    *,
    max_iter: int,
    dtype: np.dtype | str | None = None,
    record: OptimizerRecord | None = None,
) -> tuple[Hyperparameters, bool]:
    """:func:`greedygp.em.m_step` with the NLL and gradient summed over shards.

    ``record`` counts the run (:class:`greedygp._optimize.OptimizerRecord`).
    """
    theta0 = hyperparameters.to_vector()

    def nll(theta: np.ndarray, precision: np.dtype) -> tuple[float, np.ndarray]:
        return state.distributed_nll(theta, dtype=precision)

    result, accepted, _ = minimize_nll(nll, theta0, working_dtype(dtype), max_iter=max_iter)
    if record is not None:
        record.add(result, accepted)
    if accepted:
        return hyperparameters.with_vector(result.x), True
    return hyperparameters, False


# ------------------------------------------------------------------ estimator door
def is_dask_collection(*values: Any) -> bool:
    """Whether any of ``values`` is a Dask collection (without importing Dask if unused)."""
    if "dask" not in sys.modules:
        return False
    import dask

    return any(dask.is_dask_collection(value) for value in values)


def _default_client() -> Any:
    try:
        from distributed import default_client
    except ImportError as error:  # pragma: no cover - the extra is missing
        raise ImportError(
            "fitting on dask arrays needs dask.distributed: pip install 'greedygp[dask]'"
        ) from error
    try:
        return default_client()
    except ValueError as error:
        raise ValueError(
            "X and y are dask arrays, so the fit runs on a dask.distributed cluster, but no "
            "Client is running: create one first (e.g. `from distributed import Client; "
            "client = Client()`), or pass NumPy arrays for the in-memory fit"
        ) from error


def _known_row_chunks(**arrays: Any) -> None:
    """Refuse dask arrays whose row chunk sizes are unknown (NaN), naming the array."""
    import dask.array as da

    for name, A in arrays.items():
        if isinstance(A, da.Array) and A.ndim and any(math.isnan(c) for c in A.chunks[0]):
            raise ValueError(
                f"{name} has unknown chunk sizes (e.g. after boolean indexing); call "
                f"{name}.compute_chunk_sizes() first"
            )


def _row_chunked(X: Any, y: Any) -> tuple[Any, Any]:
    """``X`` [n, d] and ``y`` [n] or [n, k] as float64 dask arrays, all columns in one chunk."""
    import dask.array as da

    X = X if isinstance(X, da.Array) else da.asarray(np.asarray(X, dtype=np.float64))
    _known_row_chunks(X=X, y=y)
    if not isinstance(y, da.Array):
        if np.shape(y)[:1] != X.shape[:1]:
            raise ValueError(f"X has {X.shape[0]} rows but y has shape {np.shape(y)}")
        y = da.from_array(
            np.asarray(y, dtype=np.float64), chunks=(X.chunks[0],) + (-1,) * (np.ndim(y) - 1)
        )
    if X.ndim != 2:
        raise ValueError(f"X must be 2-D (n_samples, n_features), got shape {X.shape}")
    if y.ndim not in (1, 2):
        raise ValueError(f"y must be 1-D or 2-D, got shape {y.shape}")
    if X.shape[0] != y.shape[0]:
        raise ValueError(f"X has {X.shape[0]} rows but y has {y.shape[0]}")
    if X.shape[0] < 1 or X.shape[1] < 1:
        raise ValueError(f"X must have at least one row and one column, got shape {X.shape}")
    for name, value in (("X", X), ("y", y)):
        if not np.issubdtype(value.dtype, np.number) or np.issubdtype(
            value.dtype, np.complexfloating
        ):
            raise ValueError(f"{name} must be real numbers, got dtype {value.dtype}")
    X = X.astype(np.float64).rechunk({1: -1})
    y = y.astype(np.float64)
    y = y.rechunk((X.chunks[0],) + ((y.shape[1],),) if y.ndim == 2 else (X.chunks[0],))
    return X, y


def standardize_on_cluster(
    A: Any, *, what: str, scale_range: tuple[float, float] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`greedygp.base.standardize_columns` with its reductions run on the cluster.

    Two passes of dask reductions over the row chunks (finiteness and the column
    magnitudes ``c``; then the mean and standard deviation of ``A / c``), the same
    rules for constant columns and for the scale range; only the k-vectors reach
    the client.

    Parameters
    ----------
    A : dask.array.Array of shape (n, k)
    what : str
        Name of the table in error messages.
    scale_range : (float, float) or None

    Returns
    -------
    mean, scale : ndarray of shape (k,)
    """
    import dask

    from .base import _checked_column_divisor, _column_mean_and_scale

    finite, magnitude = dask.compute(np.isfinite(A).all(axis=0), abs(A).max(axis=0))
    divisor = _checked_column_divisor(finite, magnitude, what)
    unit = A / divisor
    unit_mean, unit_std = dask.compute(unit.mean(axis=0), unit.std(axis=0))
    return _column_mean_and_scale(unit_mean, unit_std, magnitude, divisor, what, scale_range)


def fit_estimator_on_cluster(model: Any, X: Any, y: Any) -> Any:
    """:meth:`SparseGPRegressor.fit` for dask arrays chunked by rows, on the default client.

    The estimator's in-memory fit, step by step, with every n-sized operation on
    the cluster: validation and standardisation by dask reductions
    (:func:`standardize_on_cluster`), then per output :func:`fit_dtc_distributed`
    with the same initial hyperparameters, selector and random stream per output
    as the in-memory path, so the fitted model is the same (fp64: active sets,
    hyperparameters and predictions to rounding). The training rows never reach
    the client, so ``log_marginal_likelihood(theta)`` at another ``theta`` and the
    seeding of ``partial_fit``'s row buffer with the fit's rows are not available.

    Parameters
    ----------
    model : SparseGPRegressor
        Parameters already checked.
    X : dask.array.Array of shape (n, d)
    y : dask.array.Array or ndarray of shape (n,) or (n, k)

    Returns
    -------
    model
    """
    from . import _gpr
    from ._parallel import output_generators
    from .base import TARGET_SCALE_RANGE, random_seed

    if getattr(model, "multi_output", "independent") != "independent":
        raise ValueError(
            "multi_output='shared' is not available for dask arrays yet; use "
            "multi_output='independent' (one model per output, as in the paper)"
        )
    if getattr(model, "prior_mean", None) is not None:
        raise ValueError(
            "prior_mean is not supported for dask arrays: subtract it from y on the cluster "
            "(y - prior_mean(X) by map_blocks) and add it back to the predictions"
        )
    if model._param("optimize_max_samples") is not None:
        raise ValueError(
            "optimize_max_samples is not supported for dask arrays: the sharded M-step sums "
            "over every row (set optimize_max_samples=None)"
        )
    client = _default_client()
    client_workers(client)  # before the standardisation's reductions run on the cluster
    X, y = _row_chunked(X, y)
    Y = y.reshape(y.shape[0], -1) if y.ndim == 1 else y
    n, d = X.shape
    k = Y.shape[1]
    model._prior_mean_required = False
    model._y_2d = y.ndim == 2
    model.n_features_in_ = d
    for name in ("feature_names_in_", "target_names_"):
        if hasattr(model, name):
            delattr(model, name)
    model.x_mean_, model.x_scale_ = standardize_on_cluster(X, what="X")
    columns = [
        standardize_on_cluster(Y[:, [j]], what="y", scale_range=TARGET_SCALE_RANGE)
        for j in range(k)
    ]
    model._y_mean = np.concatenate([mean for mean, _ in columns])
    model._y_scale = np.concatenate([scale for _, scale in columns])
    Z = (X - model.x_mean_) / model.x_scale_
    Y_std = (Y - model._y_mean) / model._y_scale

    seed = random_seed(model.random_state)
    model._start_fitted_attributes(n, k, train_data=None)  # the rows stay on the cluster
    generators = output_generators(seed, k)
    bar = _gpr.FitProgressBar("pt") if model.verbose else None
    try:
        for j in range(k):

            def callback(progress: Progress, j: int = j) -> None:
                progress = replace(progress, output=j, n_outputs=k)
                if progress.stage == "m_step":
                    model.n_iter_[j] += 1
                if bar is not None:
                    bar.show_progress(progress)
                if model.callback is not None:
                    model.callback(progress)

            selector = Selector(
                model.criterion,
                n_candidates=model.n_candidates,
                min_novelty=model.min_novelty,
                rng=generators[j],
            )
            start = time.perf_counter()
            result = fit_dtc_distributed(
                client,
                Z,
                Y_std[:, j],
                model._initial_hyperparameters(j, k, default_noise=0.5),
                n_active=model.n_active,
                selector=selector,
                batch_size=model.batch_size,
                n_em_iter=model.n_em_iter,
                schedule=model.em_schedule,
                m_step_iter=model.m_step_iter,
                callback=callback,
                dtype=model.dtype,
            )
            model._store_output_fit(j, result, time.perf_counter() - start)
    finally:
        if bar is not None:
            bar.close()
    # stacklevel 5: fit_estimator_on_cluster < _fit < fit < _fit_context < caller
    model._finish_fitted_attributes(n, stacklevel=5)
    return model


def predict_on_blocks(
    model: Any,
    X: Any,
    *,
    return_std: bool = False,
    return_cov: bool = False,
    include_noise: bool = False,
) -> Any:
    """``model.predict`` mapped over the row chunks of a dask array (lazy).

    Each chunk is predicted by the fitted model's own ``predict`` (the model, less
    its training rows, travels once as one graph key), so the results equal the
    in-memory prediction row for row.

    Parameters
    ----------
    model : fitted estimator with :class:`greedygp.base.GPPredictorMixin`
    X : dask.array.Array of shape (n_test, d)
    return_std : bool
        As for ``predict``.
    return_cov : bool
        Refused: the joint covariance is ``n_test^2`` and has no row-chunk layout.
    include_noise : bool
        As for ``predict``.

    Returns
    -------
    mean : dask.array.Array of shape (n_test,) or (n_test, k)
    std : dask.array.Array of the same shape, if ``return_std``
    """
    import copy

    import dask

    if return_cov:
        raise ValueError(
            "return_cov=True is not available for dask arrays (the joint covariance is "
            "n_test x n_test); use return_std=True, or compute X first"
        )
    if X.ndim != 2:
        raise ValueError(f"X must be 2-D (n_samples, n_features), got shape {X.shape}")
    if X.shape[1] != model.n_features_in_:  # now, not when the result is computed
        raise ValueError(
            f"X has {X.shape[1]} features, but {type(model).__name__} is expecting "
            f"{model.n_features_in_} features as input."
        )
    X = X.astype(np.float64).rechunk({1: -1})
    light = copy.copy(model)
    light._train_data = None
    light._online_buffer = None
    handle = dask.delayed(light, traverse=False)
    k = len(model.predictors_)
    y_2d = bool(model._y_2d)
    out_chunks: tuple = (X.chunks[0],) + (((k,),) if y_2d else ())
    if not return_std:
        return X.map_blocks(
            _predict_block,
            handle,
            False,
            include_noise,
            dtype=np.float64,
            chunks=out_chunks,
            drop_axis=() if y_2d else 1,
            meta=np.empty((0,) * len(out_chunks)),
        )
    both = X.map_blocks(
        _predict_block,
        handle,
        True,
        include_noise,
        dtype=np.float64,
        chunks=out_chunks + ((2,),),
        new_axis=2 if y_2d else None,
        meta=np.empty((0,) * (len(out_chunks) + 1)),
    )
    return both[..., 0], both[..., 1]


def _predict_block(X: np.ndarray, model: Any, return_std: bool, include_noise: bool):
    if X.shape[0] == 0:  # an empty row chunk (e.g. of a boolean-indexed array)
        shape = (0, len(model.predictors_)) if model._y_2d else (0,)
        return np.empty(shape + ((2,) if return_std else ()))
    out = model.predict(X, return_std=return_std, include_noise=include_noise)
    if return_std:
        mean, std = out
        return np.stack([mean, std], axis=-1)
    return out
