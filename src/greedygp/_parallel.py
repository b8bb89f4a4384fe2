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

Cores that no output fit holds (``n_jobs`` above the number of outputs, or the
workers left idle once the last outputs run) go to a :class:`CoreBudget`. The
M-steps' NLL + gradient (DTC, the shared multi-output model, FITC) borrows from it
to run its row shards (:func:`map_shards`) on more than one thread; the shards are
fixed by the row count alone (:func:`greedygp._blocks.row_shards`) and summed in
their order (:func:`sum_in_order`), so the threads a fit borrows do not change its
results either.

Each output's random stream is derived from the estimator's seed and the
output's index alone, so the results do not depend on ``n_jobs``.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cache
from typing import TypeVar

import numpy as np
from threadpoolctl import ThreadpoolController, threadpool_limits

from ._warnings import set_parent_thread

__all__ = [
    "POOL_MIN_WORK",
    "CoreBudget",
    "ThreadPlan",
    "busy",
    "job_count",
    "map_outputs",
    "map_shards",
    "output_generators",
    "sum_in_order",
    "worker_count",
]

T = TypeVar("T")
R = TypeVar("R")


#: Smallest ``rows * m**2`` of a matrix-matrix phase that the default plan gives the whole
#: BLAS pool. Below it one thread was as fast or faster: on the 2-core machine of
#: docs/benchmarks.md ("Threads and n_jobs", session 8, quiet), two OpenBLAS threads ran an
#: NLL + gradient, a B = 32 selection and a rebuild at 0.86x / 0.41x / 0.53x the speed of
#: one thread at n = 6,000, m = 300 (5e8), at 1.03x / 0.74x / 1.01x at n = 20,000,
#: m = 1000 (2e10), and at 1.21x / 1.09x / 1.21x at n = 100,000, m = 1000 (1e11).
POOL_MIN_WORK = 5e10


class CoreBudget:
    """Cores of an ``n_jobs`` fit that no output fit holds, lent to row shards.

    A fit's row-sharded phase (:func:`map_shards`) borrows what it can use without
    waiting and gives it back when done. :func:`map_outputs` starts the budget with the
    cores beyond the number of outputs and adds a worker's core once no output is left
    for it, so the last outputs of a 7-output fit on 2 cores run on both.

    Parameters
    ----------
    idle : int
        Cores free at the start.
    """

    def __init__(self, idle: int = 0) -> None:
        if idle < 0:
            raise ValueError(f"idle must be >= 0, got {idle}")
        self._idle = int(idle)
        self._lock = threading.Lock()

    @property
    def idle(self) -> int:
        """Cores free now."""
        with self._lock:
            return self._idle

    def borrow(self, wanted: int) -> int:
        """Take up to ``wanted`` free cores at once (never waits); returns how many."""
        with self._lock:
            taken = max(0, min(int(wanted), self._idle))
            self._idle -= taken
            return taken

    def give(self, count: int) -> None:
        """Return ``count`` cores (borrowed ones, or a worker's own once it is done)."""
        with self._lock:
            self._idle += int(count)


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
    budget : CoreBudget or None
        Idle cores the row shards of a phase may borrow (:func:`map_shards`); ``None``:
        the shards run one after another on the calling thread.
    shard_blas : int or None
        BLAS threads while shards run on borrowed cores (``None``: leave the pool). Set
        only where this fit is the process's one worker, since the pool is process-wide.
    """

    blas2: int | None
    blas3: int | None
    min_pool_work: float = 0.0
    budget: CoreBudget | None = None
    shard_blas: int | None = None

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


def job_count(n_jobs: int | None) -> int:
    """Cores ``n_jobs`` asks for: ``None`` -> 1, ``-1`` -> all cores, ``-2`` -> all but one.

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
    return int(n_jobs) if n_jobs > 0 else max(1, cores + 1 + int(n_jobs))


def worker_count(n_jobs: int | None, n_outputs: int) -> int:
    """Output fits that run at once: :func:`job_count`, at most ``n_outputs``.

    Raises
    ------
    ValueError
        If ``n_jobs`` is 0 or not an integer.
    """
    return max(1, min(job_count(n_jobs), n_outputs))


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

    The cores ``n_jobs`` asks for beyond the outputs running at a time, and each
    worker's core once no output is left for it, go to the plan's
    :class:`CoreBudget`, which the outputs still running borrow for their row shards.

    Parameters
    ----------
    fit_one : callable
        Fits output ``j`` under the given :class:`ThreadPlan`.
    n_outputs : int
    n_jobs : int or None
        See :func:`job_count`.
    blas_threads : int or None
        Upper limit on BLAS threads in all. ``None``: the pool's current size, or
        one thread while the machine is :func:`busy`.

    Returns
    -------
    list
        The results in output order.
    """
    jobs = job_count(n_jobs)
    workers = worker_count(n_jobs, n_outputs)
    budget = CoreBudget(jobs - workers) if jobs > 1 else None
    if blas_threads is None and busy():
        blas_threads = 1
    if workers == 1:
        if blas_threads == 1:  # one limit for the whole fit, not one per phase
            with threadpool_limits(limits=1, user_api="blas"):
                plan = ThreadPlan(None, None, budget=budget)
                return [fit_one(j, plan) for j in range(n_outputs)]
        # the default gives the pool only to matrix-matrix phases large enough to gain
        # from it; an explicit blas_threads is the user's choice for all of them
        plan = ThreadPlan(blas2=1, blas3=blas_threads,
                          min_pool_work=POOL_MIN_WORK if blas_threads is None else 0.0,
                          budget=budget, shard_blas=1)
        return [fit_one(j, plan) for j in range(n_outputs)]
    total = blas_threads if blas_threads is not None else (os.cpu_count() or 1)
    per_worker = max(1, int(total) // workers)
    # the pool is process-wide: set once, below; the fits and their shards leave it alone
    plan = ThreadPlan(None, None, budget=budget)
    results: list = [None] * n_outputs
    errors: dict[int, BaseException] = {}
    pending = iter(range(n_outputs))
    lock = threading.Lock()
    parent = threading.get_ident()

    def worker() -> None:
        # a warning from an output's fit is attributed to the caller of fit on this thread
        set_parent_thread(parent)
        while True:
            with lock:
                j = None if errors else next(pending, None)
            if j is None:
                assert budget is not None
                budget.give(1)  # nothing left to start: lend this core to the others
                return
            try:
                results[j] = fit_one(j, plan)
            except BaseException as error:  # re-raised below, for the first output
                with lock:
                    errors[j] = error

    with threadpool_limits(limits=per_worker, user_api="blas"):
        with ThreadPoolExecutor(max_workers=workers) as pool:
            try:
                for future in [pool.submit(worker) for _ in range(workers)]:
                    future.result()
            except BaseException as error:  # Ctrl-C: start no further output, then raise
                with lock:
                    errors[n_outputs] = error
                raise
    if errors:
        raise errors[min(errors)]
    return results


def map_shards(
    function: Callable[[T], R], shards: Iterable[T], plan: ThreadPlan | None
) -> Iterator[R]:
    """``function(s)`` for each shard, in order, on the calling thread and the cores it can borrow.

    A generator: a caller that adds each result into a running sum as it comes holds
    only the partial sums still in flight (one per thread), not one per shard. The cores
    come from ``plan.budget`` (:class:`CoreBudget`), without waiting, when the first
    result is asked for, and go back once the generator is exhausted or closed; while
    the shards run, the BLAS pool is ``plan.shard_blas`` threads. The results keep the
    order of ``shards``, so a caller that sums them in that order gets the same bits on
    any number of threads.

    Parameters
    ----------
    function : callable
        Applied to each shard; must be safe to run on several threads at once.
    shards : iterable
    plan : ThreadPlan or None

    Yields
    ------
    object
        ``function(s)`` for each shard, in order.
    """
    shards = list(shards)
    budget = plan.budget if plan is not None else None
    extra = budget.borrow(len(shards) - 1) if budget is not None and len(shards) > 1 else 0
    if extra == 0:
        for shard in shards:
            yield function(shard)
        return
    assert plan is not None and budget is not None
    try:
        with plan.limit(plan.shard_blas):
            with ThreadPoolExecutor(max_workers=1 + extra) as pool:
                yield from pool.map(function, shards)
    finally:
        budget.give(extra)


def sum_in_order(parts: Iterator[tuple], *, collect_last: bool = False) -> tuple[list, list]:
    """Entry-wise sums of the shards' result tuples, taken in shard order.

    The first shard's entries become the running sums, and every later shard's entries
    are added to them with ``+=`` (in place for arrays), so the sum has the same bits
    whether :func:`map_shards` ran the shards on one thread or on several.

    Parameters
    ----------
    parts : iterator of tuple
        One tuple per shard (:func:`map_shards`), all of the same length.
    collect_last : bool
        Keep each tuple's last entry apart (a per-shard cache) instead of summing it.

    Returns
    -------
    sums : list
        The summed entries.
    last : list
        Each shard's last entry in order when ``collect_last``, else empty.
    """
    try:
        first = next(parts)
        summed = len(first) - 1 if collect_last else len(first)
        sums = list(first[:summed])
        last = [first[-1]] if collect_last else []
        for part in parts:
            for index in range(summed):
                sums[index] += part[index]
            if collect_last:
                last.append(part[-1])
    finally:
        # a sum that stops early (an error here, or an interrupt) closes map_shards'
        # generator now, which gives the borrowed cores and the BLAS pool back; left
        # open, it would hold them for as long as the traceback keeps this frame
        close = getattr(parts, "close", None)
        if close is not None:
            close()
    return sums, last
