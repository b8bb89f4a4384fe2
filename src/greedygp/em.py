"""Hyperparameter learning by generalized EM (paper Sec. III-C, DESIGN §4).

E-step: the active set ``I`` for the current hyperparameters, grown greedily by the
chosen criterion. M-step: a few bounded L-BFGS-B steps in log space on the DTC
negative log marginal likelihood (corrected eq. 11) with ``I`` fixed; a step that
does not lower the NLL is not taken, so the NLL trace never rises within an
M-step. After each M-step the state is rebuilt for the new hyperparameters (same
active points, inserted in large blocks).

Two schedules:

* ``"incremental"`` (the paper): the ``n_em_iter`` M-steps are interleaved with the
  growth of ``I``, one after each ``n_active / n_em_iter`` insertions;
* ``"restart"``: every EM iteration re-selects ``I`` from scratch for the current
  hyperparameters, then takes an M-step; a final E-step selects ``I`` for the
  final hyperparameters.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._linalg import working_dtype
from ._optimize import (
    Evaluation,
    EvaluationLog,
    OptimizerRecord,
    argument_digest,
    guarded,
    hyperparameter_bounds,
    logged_evaluation,
    minimize_lbfgsb,
)
from ._parallel import ThreadPlan
from ._warnings import warn_at_caller
from .criteria import Selector
from .dtc import DTCState, negative_log_likelihood
from .kernels import Hyperparameters

__all__ = ["FitResult", "Progress", "fit_dtc", "grow", "m_step", "minimize_nll"]

REBUILD_BLOCK = 256
#: insertions of at least this many points per block count as BLAS-3 work
BLAS3_BATCH = 16


@dataclass(frozen=True)
class Progress:
    """One progress report, passed to the user's callback (by every estimator).

    Attributes
    ----------
    stage : {"select", "m_step", "optimize", "done"}
        ``"optimize"``: a step of FITC's or the exact GP's optimiser, where
        ``em_iteration`` counts the steps so far and ``n_em_iter`` is their cap
        (FITC's evaluations can pass their cap by a few, as SciPy checks it between
        iterations only: ``n_em_iter`` then follows ``em_iteration``, so it is never
        below it).
    n_active : int
        Current active-set size (FITC: pseudo-inputs; exact GP: subset rows).
    n_active_target : int
        Final active-set size being aimed at.
    em_iteration : int
        M-steps completed so far.
    n_em_iter : int
    nll : float or None
        NLL after the latest M-step or optimiser step (``None`` during selection).
    output : int
        Which output is being fitted (set by the estimator).
    n_outputs : int
    """

    stage: str
    n_active: int
    n_active_target: int
    em_iteration: int
    n_em_iter: int
    nll: float | None = None
    output: int = 0
    n_outputs: int = 1


@dataclass
class FitResult:
    """Outcome of :func:`fit_dtc`.

    Attributes
    ----------
    state : DTCState
        Final state (active set and hyperparameters consistent).
    hyperparameters : Hyperparameters
    nll_trace : list of float
        NLL after the initial E-step and after every M-step (final state last).
    n_m_step_accepted : int
        M-steps whose result lowered the NLL.
    optimizer : OptimizerRecord
        How the M-steps' L-BFGS-B runs ended (``n_accepted``: the M-steps taken).
    """

    state: DTCState
    hyperparameters: Hyperparameters
    nll_trace: list[float] = field(default_factory=list)
    n_m_step_accepted: int = 0
    optimizer: OptimizerRecord = field(default_factory=OptimizerRecord)


def grow(
    state: DTCState,
    selector: Selector,
    target: int,
    batch_size: int,
    report: Callable[[int], None] | None = None,
) -> None:
    """Insert points chosen by ``selector`` until ``state.m == target`` or none is left."""
    target = min(target, state.capacity)
    while state.m < target:
        block = selector.select(state, min(batch_size, target - state.m))
        if block.size == 0:
            return
        state.insert(block)
        if report is not None:
            report(state.m)


def rebuild(
    state: DTCState, hyperparameters: Hyperparameters, active: np.ndarray | None = None
) -> DTCState:
    """The same active points (same order) under ``hyperparameters``, in place.

    ``active`` (int array of shape (m',)), if given, is rebuilt instead of the
    current points (the revert of a rejected M-step restores the set from before it).

    ``V`` is rebuilt in blocks of ``REBUILD_BLOCK`` and ``L_M`` from one SYRK
    (:meth:`DTCState.rebuild`), so the rebuild runs at BLAS-3 speed whatever the
    batch size; points that the new hyperparameters make numerical duplicates are
    dropped.
    """
    state.rebuild(hyperparameters, REBUILD_BLOCK, active)
    return state


def minimize_nll(
    nll: Callable[[np.ndarray, np.dtype], tuple[float, np.ndarray]],
    theta0: np.ndarray,
    precision: np.dtype,
    *,
    max_iter: int,
    evaluation_log: EvaluationLog | None = None,
    context: bytes = b"",
) -> tuple[Any, bool, float]:
    """The M-step's optimisation, shared by :func:`m_step` and the sharded M-step.

    Bounded L-BFGS-B (:func:`greedygp._optimize.minimize_lbfgsb`) on the guarded
    ``nll(theta, precision) -> (value, gradient)`` from ``theta0``. The optimiser's first
    evaluation is at ``theta0``, which the acceptance test has just evaluated, so the
    latest point is remembered and not computed twice. A float32 NLL that fails at
    ``theta0`` (M = sn2 I + V V^T not positive definite in single precision) makes the
    whole step run in float64, with a ``RuntimeWarning``.

    With ``evaluation_log``, every evaluation is answered from the log while its
    digest (of ``theta``, the precision and ``context``: what else ``nll`` depends
    on, e.g. the active set) matches, and computed and appended otherwise
    (:func:`greedygp._optimize.logged_evaluation`).

    Returns
    -------
    result : scipy.optimize.OptimizeResult
    accepted : bool
        Whether ``result.x`` lowered the NLL below ``nll_before``.
    nll_before : float
        The NLL at ``theta0``.
    """
    latest: dict[bytes, tuple[float, np.ndarray]] = {}

    @guarded
    def evaluate(theta: np.ndarray) -> tuple[float, np.ndarray]:
        def compute() -> Evaluation:
            value, grad = nll(theta, precision)
            return Evaluation(float(value), np.array(grad, dtype=np.float64))

        digest = argument_digest(theta, precision.name.encode() + context)
        done = logged_evaluation(evaluation_log, digest, compute)
        return done.value, done.gradient

    def objective(theta: np.ndarray) -> tuple[float, np.ndarray]:
        key = np.asarray(theta, dtype=np.float64).tobytes()
        if key not in latest:
            latest.clear()
            value, grad = evaluate(theta)
            latest[key] = (value, grad.copy())
        value, grad = latest[key]
        return value, grad.copy()

    nll_before, _ = objective(theta0)
    if precision != np.float64 and not math.isfinite(nll_before):
        warn_at_caller(  # at the user's call (of fit or m_step), not at this layer
            "the float32 NLL failed at the current hyperparameters (M not positive "
            "definite in single precision); this M-step runs in float64",
            RuntimeWarning,
        )
        precision = np.dtype(np.float64)
        latest.clear()
        nll_before, _ = objective(theta0)
    result, accepted = minimize_lbfgsb(
        objective,
        theta0,
        max_iter=max_iter,
        bounds=hyperparameter_bounds(theta0.size - 2),
        start_value=nll_before,
    )
    return result, accepted, nll_before


def m_step(
    X: np.ndarray,
    y: np.ndarray,
    active: np.ndarray,
    hyperparameters: Hyperparameters,
    *,
    max_iter: int,
    chunk_size: int,
    rows: np.ndarray | None = None,
    dtype: np.dtype | str | None = None,
    evaluation_log: EvaluationLog | None = None,
    thread_plan: ThreadPlan | None = None,
    record: OptimizerRecord | None = None,
) -> tuple[Hyperparameters, float, float, bool]:
    """Bounded L-BFGS-B on the DTC NLL with ``I`` fixed (eq. 13).

    Parameters
    ----------
    X : ndarray of shape (n, d)
    y : ndarray of shape (n,)
    active : ndarray of int, shape (m,)
    hyperparameters : Hyperparameters
        Starting point.
    max_iter : int
        L-BFGS-B iterations.
    chunk_size : int
    rows : ndarray of int or None
        Optional subset of training rows on which the NLL is evaluated (must
        contain ``active``); ``None`` uses all rows, as the paper does.
    dtype : {"float64", "float32"} or None
        Precision of the NLL's n-sized products (:func:`negative_log_likelihood`).
    evaluation_log : EvaluationLog or None
        Answers the evaluations it holds (:func:`minimize_nll`); the digests cover
        ``active`` and ``rows``.
    thread_plan : ThreadPlan or None
        Idle cores the NLL's row shards may borrow (the result does not depend on it).
    record : OptimizerRecord or None
        Counts this run (its status, message, failed evaluations and acceptance).

    Returns
    -------
    hyperparameters : Hyperparameters
        The new point, or the old one if no step lowered the NLL.
    nll_before, nll_after : float
    accepted : bool
    """
    if rows is not None:
        position = np.full(X.shape[0], -1)
        position[rows] = np.arange(rows.size)
        X, y, active = X[rows], y[rows], position[active]
    theta0 = hyperparameters.to_vector()
    precision = working_dtype(dtype)

    def nll(theta: np.ndarray, precision: np.dtype) -> tuple[float, np.ndarray]:
        return negative_log_likelihood(
            theta,
            X,
            y,
            active,
            chunk_size=chunk_size,
            dtype=precision,
            kernel_name=hyperparameters.kernel_name,
            thread_plan=thread_plan,
        )

    context = np.asarray(active, dtype=np.int64).tobytes()
    if rows is not None:
        context += b"rows" + np.asarray(rows, dtype=np.int64).tobytes()
    result, accepted, nll_before = minimize_nll(
        nll,
        theta0,
        precision,
        max_iter=max_iter,
        evaluation_log=evaluation_log,
        context=hashlib.sha256(context).digest(),
    )
    if record is not None:
        record.add(result, accepted)
    if accepted:
        return hyperparameters.with_vector(result.x), nll_before, float(result.fun), True
    return hyperparameters, nll_before, nll_before, False


def fit_dtc(
    X: np.ndarray,
    y: np.ndarray,
    hyperparameters: Hyperparameters,
    *,
    n_active: int,
    selector: Selector,
    batch_size: int = 1,
    n_em_iter: int = 10,
    schedule: str = "incremental",
    m_step_iter: int = 10,
    m_step_max_samples: int | None = None,
    chunk_size: int = 8192,
    rng: np.random.Generator | None = None,
    callback: Callable[[Progress], None] | None = None,
    dtype: np.dtype | str | None = None,
    thread_plan: ThreadPlan | None = None,
    evaluation_log: EvaluationLog | None = None,
) -> FitResult:
    """Greedy DTC with generalized-EM hyperparameter learning.

    Parameters
    ----------
    X : ndarray of shape (n, d)
        Standardised inputs.
    y : ndarray of shape (n,)
        Standardised targets.
    hyperparameters : Hyperparameters
        Initial values.
    n_active : int
        Final active-set size ``m`` (capped at ``n``; points that are numerical
        duplicates are never inserted, so the final size may be smaller).
    selector : Selector
    batch_size : int
        Points inserted per block (1 = the paper).
    n_em_iter : int
        Number of M-steps; 0 keeps the initial hyperparameters.
    schedule : {"incremental", "restart"}
    m_step_iter : int
        L-BFGS-B iterations per M-step.
    m_step_max_samples : int or None
        If set and ``n`` is larger, each M-step evaluates the NLL on the active
        points plus a fresh random subset of the others, this many rows in all
        (the active points alone once they are more). A step that lowers the NLL
        on that subset but raises it on all ``n`` rows is undone, so the NLL on all
        rows never rises in an M-step.
    chunk_size : int
        Rows per block in the streamed NLL and gradient.
    rng : numpy.random.Generator or None
    callback : callable or None
        Called with a :class:`Progress` after each block and each M-step.
    dtype : {"float64", "float32"} or None
        Precision of the M-step's n-sized products (:func:`m_step`). Selection and
        rebuild always run in float64.
    thread_plan : ThreadPlan or None
        BLAS threads per phase; ``None`` leaves the thread pool as it is.
    evaluation_log : EvaluationLog or None
        Holds every M-step evaluation (:func:`m_step`). A fit given the log of an
        interrupted fit with the same arguments answers the logged evaluations from
        it and equals the uninterrupted fit bitwise; selection and rebuilds are
        re-run.

    Returns
    -------
    FitResult
    """
    _check_fit_arguments(schedule, batch_size, n_em_iter)
    run = _EMRun(
        X,
        y,
        hyperparameters,
        n_active=n_active,
        selector=selector,
        batch_size=batch_size,
        n_em_iter=n_em_iter,
        m_step_iter=m_step_iter,
        m_step_max_samples=m_step_max_samples,
        chunk_size=chunk_size,
        rng=rng,
        callback=callback,
        dtype=dtype,
        thread_plan=thread_plan,
        evaluation_log=evaluation_log,
    )
    state = run.result.state
    if n_em_iter == 0:
        run.grow_phase(state, run.target)
        run.record_nll(state)
    elif schedule == "incremental":
        state = run.incremental_schedule(state)
    else:
        state = run.restart_schedule(state)
    return run.finish(state)


def _check_fit_arguments(schedule: str, batch_size: int, n_em_iter: int) -> None:
    """The ``ValueError``s of :func:`fit_dtc` for a bad schedule, block size or M-step count."""
    if schedule not in ("incremental", "restart"):
        raise ValueError(f"unknown EM schedule {schedule!r}; use 'incremental' or 'restart'")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if n_em_iter < 0:
        raise ValueError(f"n_em_iter must be >= 0, got {n_em_iter}")


class _EMRun:
    """One :func:`fit_dtc` call: its set-up, the E- and M-steps and the progress reports.

    Holds what the steps share: the current hyperparameters, the M-steps done, the
    :class:`FitResult` being filled and the BLAS threads of each phase.
    """

    def __init__(
        self,
        X: np.ndarray,
        y: np.ndarray,
        hyperparameters: Hyperparameters,
        *,
        n_active: int,
        selector: Selector,
        batch_size: int,
        n_em_iter: int,
        m_step_iter: int,
        m_step_max_samples: int | None,
        chunk_size: int,
        rng: np.random.Generator | None,
        callback: Callable[[Progress], None] | None,
        dtype: np.dtype | str | None,
        thread_plan: ThreadPlan | None,
        evaluation_log: EvaluationLog | None = None,
    ) -> None:
        self.X = X
        self.y = y
        self.selector = selector
        self.batch_size = batch_size
        self.n_em_iter = n_em_iter
        self.m_step_iter = m_step_iter
        self.m_step_max_samples = m_step_max_samples
        self.chunk_size = chunk_size
        self.rng = rng if rng is not None else np.random.default_rng()
        self.callback = callback
        self.dtype = dtype
        self.evaluation_log = evaluation_log
        self.n = X.shape[0]
        self.target = int(min(n_active, self.n))
        self.hyp = hyperparameters
        self.done_m_steps = 0
        self.plan = thread_plan if thread_plan is not None else ThreadPlan(None, None)
        track_u2 = selector.criterion in ("ig", "cs")  # the only readers of u2
        # selection and rebuild stay float64: their Schur complements (DESIGN §2 step 4)
        # cancel down to ~sn2, which float32 sums over n rows cannot resolve
        state0 = DTCState(X, y, self.hyp, self.target, track_u2=track_u2)
        self.result = FitResult(state=state0, hyperparameters=self.hyp)
        # B = 1 insertions are matrix-vector work, where BLAS threads only add overhead
        self.select_threads = (self.plan.matrix_threads(self.n, self.target)
                               if batch_size >= BLAS3_BATCH else self.plan.blas2)

    # --- the two schedules -------------------------------------------------------------

    def incremental_schedule(self, state: DTCState) -> DTCState:
        """The paper's: an M-step after each ``target / n_em_iter`` insertions."""
        for t in range(1, self.n_em_iter + 1):
            self.grow_phase(state, math.ceil(self.target * t / self.n_em_iter))
            if t == 1:
                self.record_nll(state)
            state = self.m_step_phase(state)
        if state.m < self.target:  # the rebuild dropped points that became duplicates
            self.grow_phase(state, self.target)
            self.record_nll(state)
        return state

    def restart_schedule(self, state: DTCState) -> DTCState:
        """Every EM iteration re-selects ``I`` from scratch; a final E-step at the end."""
        for t in range(self.n_em_iter + 1):
            if t:
                state.reset(self.hyp)
            self.grow_phase(state, self.target)
            if t == 0:
                self.record_nll(state)
            if t < self.n_em_iter:
                state = self.m_step_phase(state)
        self.record_nll(state)
        return state

    # --- the steps ---------------------------------------------------------------------

    def grow_phase(self, state: DTCState, goal: int) -> None:
        """E-step part: grow ``I`` to ``goal`` points under the selection's BLAS threads."""
        with self.plan.limit(self.select_threads):
            grow(state, self.selector, goal, self.batch_size, self.report)

    def m_step_phase(self, state: DTCState) -> DTCState:
        """One M-step on the current ``I``, kept only if the NLL on all rows does not rise."""
        active = state.active_set.copy()
        rows = self.subset_rows(active)
        nll_all_rows = state.negative_log_likelihood()
        plan = self.plan
        m_step_threads = plan.matrix_threads(self.n if rows is None else rows.size, active.size)
        rebuild_threads = plan.matrix_threads(self.n, active.size)
        with plan.limit(m_step_threads):
            new_hyp, _, _, accepted = m_step(
                self.X,
                self.y,
                active,
                self.hyp,
                max_iter=self.m_step_iter,
                chunk_size=self.chunk_size,
                rows=rows,
                dtype=self.dtype,
                evaluation_log=self.evaluation_log,
                thread_plan=plan,
                record=self.result.optimizer,
            )
        self.done_m_steps += 1
        if accepted:
            with plan.limit(rebuild_threads):
                state = rebuild(state, new_hyp)
            if rows is not None and state.negative_log_likelihood() > nll_all_rows:
                # Lower on the row subset but higher on all n rows: not a generalized-EM
                # step (Sec. III-C). Once m nears m_step_max_samples the subset is mostly
                # the criterion's own active points, and such steps drove IG's
                # hyperparameters away at m = 2000 (docs/results.md, "IG/CS at m = 2000").
                # The revert rebuilds the set from before the step: the rejected
                # hyperparameters' rebuild may have dropped points as duplicates.
                accepted = False
                self.result.optimizer.n_accepted -= 1  # counted by m_step, not taken
                with plan.limit(rebuild_threads):
                    state = rebuild(state, self.hyp, active)
        if accepted:
            self.result.n_m_step_accepted += 1
            self.hyp = new_hyp
        self.record_nll(state)
        self.emit("m_step", state.m, self.result.nll_trace[-1])
        return state

    def subset_rows(self, active: np.ndarray) -> np.ndarray | None:
        """The M-step's rows: ``active`` plus a fresh random subset, or ``None`` for all."""
        n = self.n
        if self.m_step_max_samples is None or n <= self.m_step_max_samples:
            return None
        others = np.setdiff1d(np.arange(n), active, assume_unique=False)
        extra = max(self.m_step_max_samples - active.size, 0)
        picked = self.rng.choice(others, size=min(extra, others.size), replace=False)
        return np.sort(np.concatenate([active, picked]))

    def record_nll(self, state: DTCState) -> None:
        """Append the NLL of ``state`` (all ``n`` rows) to the trace."""
        self.result.nll_trace.append(state.negative_log_likelihood())

    def finish(self, state: DTCState) -> FitResult:
        """The result for the final state and hyperparameters, after the last report."""
        result = self.result
        result.state = state
        result.hyperparameters = self.hyp
        self.emit("done", state.m, result.nll_trace[-1])
        return result

    # --- progress ----------------------------------------------------------------------

    def emit(self, stage: str, m: int, nll: float | None = None) -> None:
        if self.callback is not None:
            self.callback(Progress(stage, m, self.target, self.done_m_steps, self.n_em_iter, nll))

    def report(self, m: int) -> None:
        self.emit("select", m)
