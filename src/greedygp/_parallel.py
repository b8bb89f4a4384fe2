"""Outputs fitted in parallel, with the BLAS threads split so the cores are never oversubscribed.

Every estimator fits one independent model per output column. :func:`map_outputs`
runs those fits on ``n_jobs`` Python threads (scikit-learn's meaning of
``n_jobs``; BLAS releases the GIL, and threads share the training data and let
a user's callback be any callable). OpenBLAS has one process-wide thread count,
so while several outputs run at once it is set once, to ``cores // workers``,
and the fits leave it alone. A single worker instead chooses the threads per
phase (:class:`ThreadPlan`): matrix-vector work on one thread, matrix-matrix
products on the whole pool once they are large enough to gain from it
(:data:`POOL_MIN_WORK`), else on one thread too.

Each output's random stream is derived from the estimator's seed and the
output's index alone, so the results do not depend on ``n_jobs``.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cache
from typing import TypeVar

import numpy as np
from threadpoolctl import ThreadpoolController, threadpool_limits

__all__ = [
    "POOL_MIN_WORK",
    "ThreadPlan",
    "busy",
    "map_outputs",
    "output_generators",
    "worker_count",
]

T = TypeVar("T")


#: Smallest ``rows * m**2`` of a matrix-matrix phase that the default plan gives the whole
#: BLAS pool. Below it one thread was as fast or faster: on the 2-core machine of
#: docs/benchmarks.md ("Threads and n_jobs", session 8, quiet), two OpenBLAS threads ran an
#: NLL + gradient, a B = 32 selection and a rebuild at 0.86x / 0.41x / 0.53x the speed of
#: one thread at n = 6,000, m = 300 (5e8), at 1.03x / 0.74x / 1.01x at n = 20,000,
#: m = 1000 (2e10), and at 1.21x / 1.09x / 1.21x at n = 100,000, m = 1000 (1e11).
POOL_MIN_WORK = 5e10


@dataclass(frozen=True)
class ThreadPlan:
    """BLAS threads for the two kinds of work in a fit (``None``: leave the pool).

    Attributes
    ----------
    blas2 : int or None
        Threads for matrix-vector work (insertions in small blocks): on 2 cores,
        OpenBLAS's two threads made a B = 1 fit 4.6x slower than one (issue 11).
    blas3 : int or None
        Threads for matrix-matrix work (M-steps, rebuilds, large blocks) of at least
        ``min_pool_work``; smaller ones run on ``blas2``'s threads (:meth:`matrix_threads`).
    min_pool_work : float
        ``rows * m**2`` from which a matrix-matrix phase gets ``blas3`` (0: always).
    """

    blas2: int | None
    blas3: int | None
    min_pool_work: float = 0.0

    def matrix_threads(self, rows: int, m: int) -> int | None:
        """Threads for a matrix-matrix phase over ``rows`` rows and ``m`` active points.

        ``blas3`` if ``rows * m**2 >= min_pool_work``, else ``blas2``: below that size the
        pool's threads cost more than they gain.
        """
        if float(rows) * float(m) ** 2 >= self.min_pool_work:
            return self.blas3
        return self.blas2

    @contextmanager
    def limit(self, threads: int | None) -> Iterator[None]:
        """Limit the BLAS pool to ``threads`` inside the block (``None``: no change).

        Through one cached ``ThreadpoolController`` (0.04 ms per block against 1.3 ms
        for ``threadpool_limits``, which looks up the loaded libraries every time).
        """
        if threads is None:
            yield
            return
        with _controller().limit(limits=int(threads), user_api="blas"):
            yield


@cache
def _controller() -> ThreadpoolController:
    """The BLAS libraries loaded when the first phase asks (numpy's and scipy's)."""
    return ThreadpoolController()


def busy(cores: int | None = None) -> bool:
    """Whether other processes keep the cores busy: 1-minute load above ``cores + 0.5``.

    On a machine that other jobs oversubscribe, OpenBLAS's spinning threads make
    even matrix-matrix phases slower than one thread (measured in
    docs/benchmarks.md, "Threads on a busy machine"); the default plan then stays
    on one thread. A fit's own threads add
    at most ``cores`` to the load, so they alone never trigger it. Without a load
    average (not Unix) the machine counts as not busy.
    """
    cores = cores if cores is not None else (os.cpu_count() or 1)
    try:
        load = os.getloadavg()[0]
    except (OSError, AttributeError):
        return False
    return load > cores + 0.5


def worker_count(n_jobs: int | None, n_outputs: int) -> int:
    """Workers for ``n_outputs`` fits: ``None`` -> 1, ``-1`` -> all cores, ``-2`` -> all but one.

    Raises
    ------
    ValueError
        If ``n_jobs`` is 0 or not an integer.
    """
    if n_jobs is None:
        return 1
    if isinstance(n_jobs, (bool, np.bool_)) or not isinstance(n_jobs, (int, np.integer)):
        raise ValueError(f"n_jobs must be an integer or None, got {n_jobs!r}")
    if n_jobs == 0:
        raise ValueError("n_jobs must not be 0 (use 1, a larger count, or -1 for all cores)")
    cores = os.cpu_count() or 1
    workers = int(n_jobs) if n_jobs > 0 else max(1, cores + 1 + int(n_jobs))
    return max(1, min(workers, n_outputs))


def output_generators(seed: int, n_outputs: int) -> list[np.random.Generator]:
    """One independent generator per output, from ``seed`` and the output's index only."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(n_outputs)]


def map_outputs(
    fit_one: Callable[[int, ThreadPlan], T],
    n_outputs: int,
    *,
    n_jobs: int | None,
    blas_threads: int | None,
) -> list[T]:
    """``[fit_one(j, plan) for j in range(n_outputs)]``, on up to ``n_jobs`` threads.

    Parameters
    ----------
    fit_one : callable
        Fits output ``j`` under the given :class:`ThreadPlan`.
    n_outputs : int
    n_jobs : int or None
        See :func:`worker_count`.
    blas_threads : int or None
        Upper limit on BLAS threads in all. ``None``: the pool's current size, or
        one thread while the machine is :func:`busy`.

    Returns
    -------
    list
        The results in output order.
    """
    workers = worker_count(n_jobs, n_outputs)
    if blas_threads is None and busy():
        blas_threads = 1
    if workers == 1:
        if blas_threads == 1:  # one limit for the whole fit, not one per phase
            with threadpool_limits(limits=1, user_api="blas"):
                return [fit_one(j, ThreadPlan(None, None)) for j in range(n_outputs)]
        # the default gives the pool only to matrix-matrix phases large enough to gain
        # from it; an explicit blas_threads is the user's choice for all of them
        plan = ThreadPlan(blas2=1, blas3=blas_threads,
                          min_pool_work=POOL_MIN_WORK if blas_threads is None else 0.0)
        return [fit_one(j, plan) for j in range(n_outputs)]
    total = blas_threads if blas_threads is not None else (os.cpu_count() or 1)
    per_worker = max(1, int(total) // workers)
    untouched = ThreadPlan(None, None)  # the pool is process-wide: set once, below
    with threadpool_limits(limits=per_worker, user_api="blas"):
        with ThreadPoolExecutor(max_workers=workers) as pool:
            futures = [pool.submit(fit_one, j, untouched) for j in range(n_outputs)]
            return [f.result() for f in futures]
