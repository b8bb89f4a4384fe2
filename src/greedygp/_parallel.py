"""Outputs fitted in parallel, with the BLAS threads split so the cores are never oversubscribed.

Every estimator fits one independent model per output column. :func:`map_outputs`
runs those fits on ``n_jobs`` Python threads (scikit-learn's meaning of
``n_jobs``; BLAS releases the GIL, and threads share the training data and let
a user's callback be any callable). OpenBLAS has one process-wide thread count,
so while several outputs run at once it is set once, to ``cores // workers``,
and the fits leave it alone. A single worker instead chooses the threads per
phase (:class:`ThreadPlan`): matrix-vector work on one thread, matrix-matrix
products on the whole pool.

Each output's random stream is derived from the estimator's seed and the
output's index alone, so the results do not depend on ``n_jobs``.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from threadpoolctl import threadpool_limits

__all__ = ["ThreadPlan", "busy", "map_outputs", "output_generators", "worker_count"]

T = TypeVar("T")


@dataclass(frozen=True)
class ThreadPlan:
    """BLAS threads for the two kinds of work in a fit (``None``: leave the pool).

    Attributes
    ----------
    blas2 : int or None
        Threads for matrix-vector work (insertions in small blocks): on 2 cores,
        OpenBLAS's two threads made a B = 1 fit 4.6x slower than one (issue 11).
    blas3 : int or None
        Threads for matrix-matrix work (M-steps, rebuilds, large blocks).
    """

    blas2: int | None
    blas3: int | None

    @contextmanager
    def limit(self, threads: int | None) -> Iterator[None]:
        """Limit the BLAS pool to ``threads`` inside the block (``None``: no change)."""
        if threads is None:
            yield
            return
        with threadpool_limits(limits=int(threads), user_api="blas"):
            yield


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
        plan = ThreadPlan(blas2=1, blas3=blas_threads)
        return [fit_one(j, plan) for j in range(n_outputs)]
    total = blas_threads if blas_threads is not None else (os.cpu_count() or 1)
    per_worker = max(1, int(total) // workers)
    untouched = ThreadPlan(None, None)  # the pool is process-wide: set once, below
    with threadpool_limits(limits=per_worker, user_api="blas"):
        with ThreadPoolExecutor(max_workers=workers) as pool:
            futures = [pool.submit(fit_one, j, untouched) for j in range(n_outputs)]
            return [f.result() for f in futures]
