"""The one hyperparameter-optimiser path shared by every model.

Every estimator fits its hyperparameters the same way: bounded L-BFGS-B on a
negative log marginal likelihood in log space (the DTC NLL of eq. 13, the FITC
NLL, the exact GP's NLL), on standardised inputs and targets. This module holds
what they share: the constant ``log 2π`` of the Gaussian normaliser, the
log-space bounds, the guard that turns a failed trial point into a value the
line search backs off from, the single acceptance rule, and the evaluation log
that lets an interrupted fit resume where it stopped.

Evaluation log. The fits are deterministic, so a fit restarted from its
beginning retraces the same path; what costs time is the NLL + gradient
evaluations. :func:`logged_evaluation` answers an evaluation from an
:class:`EvaluationLog` (the ``k``-th evaluation of the fit, keyed by the SHA-256
digest of its argument vector and of what else it depends on) while the digests
match, and evaluates for real, appending, from the first mismatch or the log's
end on. The layers below the estimator see only this abstract log (the
in-memory :class:`MemoryEvaluationLog` here); the file-backed one,
:class:`greedygp.checkpoint.FileEvaluationLog`, is made by the estimators.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np
from scipy.optimize import OptimizeResult, minimize

__all__ = [
    "Evaluation",
    "EvaluationLog",
    "LOG_2PI",
    "LOG_LENGTHSCALE_BOUNDS",
    "LOG_NOISE_VAR_BOUNDS",
    "LOG_SIGNAL_VAR_BOUNDS",
    "MemoryEvaluationLog",
    "OptimizerRecord",
    "STATUS_ABNORMAL",
    "STATUS_CAP",
    "argument_digest",
    "guarded",
    "hyperparameter_bounds",
    "logged_evaluation",
    "minimize_lbfgsb",
]

#: ``log(2π)``, the per-row constant of a Gaussian log density
LOG_2PI = math.log(2.0 * math.pi)

#: bounds on ``log ell_j`` for standardised inputs (unit variance per column)
LOG_LENGTHSCALE_BOUNDS = (math.log(1e-3), math.log(1e4))
#: bounds on ``log sf2`` for a standardised target (variance 1)
LOG_SIGNAL_VAR_BOUNDS = (math.log(1e-4), math.log(1e3))
#: Bounds on ``log sn2`` for a standardised target. The target has variance 1, so
#: any ``sn2`` above about 1 already explains every row as noise and the upper
#: bound is only a backstop: 100 is used rather than 10 because the bounds shape
#: L-BFGS-B's projected steps, and with 10 the float32 DTC fit of
#: ``tests/test_dtype.py`` is led to lengthscales at their lower bound.
LOG_NOISE_VAR_BOUNDS = (math.log(1e-7), math.log(1e2))

Objective = Callable[[np.ndarray], tuple[float, np.ndarray]]


def hyperparameter_bounds(n_features: int) -> list[tuple[float, float]]:
    """L-BFGS-B bounds for ``theta = [log ell_1..d, log sf2, log sn2]``.

    Parameters
    ----------
    n_features : int
        Input dimension ``d``.

    Returns
    -------
    list of (float, float), length d + 2
        ``(low, high)`` per entry of ``theta``, in the order of
        :meth:`greedygp.kernels.Hyperparameters.to_vector`.
    """
    if int(n_features) != n_features or n_features < 1:
        raise ValueError(f"n_features must be a positive integer, got {n_features!r}")
    return [LOG_LENGTHSCALE_BOUNDS] * int(n_features) + [
        LOG_SIGNAL_VAR_BOUNDS,
        LOG_NOISE_VAR_BOUNDS,
    ]


def guarded(objective: Objective) -> Objective:
    """Wrap an objective so that a degenerate trial point reads as ``(inf, 0)``.

    A ``LinAlgError`` (a Gram matrix not positive definite at this point) or a
    non-finite value or gradient becomes ``(inf, zeros)`` instead of an error;
    :func:`minimize_lbfgsb` shows L-BFGS-B such a point as a finite penalty, so
    that its line search backs off (SciPy's stops on an ``inf``).

    Parameters
    ----------
    objective : callable
        ``theta`` (ndarray of shape (p,)) -> ``(value, gradient)`` with
        ``gradient`` of shape (p,).

    Returns
    -------
    callable
        The same signature; ``value`` is a float.
    """

    def safe(theta: np.ndarray) -> tuple[float, np.ndarray]:
        try:
            value, grad = objective(theta)
        except np.linalg.LinAlgError:
            return math.inf, np.zeros_like(theta)
        value = float(value)
        if not (math.isfinite(value) and np.all(np.isfinite(grad))):
            return math.inf, np.zeros_like(theta)
        return value, grad

    return safe


def minimize_lbfgsb(
    objective: Objective,
    theta0: np.ndarray,
    *,
    max_iter: int,
    bounds: Sequence[tuple[float | None, float | None]],
    max_fun: int | None = None,
    start_value: float | None = None,
    callback: Callable[[np.ndarray], None] | None = None,
) -> tuple[OptimizeResult, bool]:
    """Bounded L-BFGS-B on the guarded ``objective``, with one acceptance rule.

    The result is the evaluated point with the lowest finite value, and it is
    accepted only when that value is strictly below the value at ``theta0``;
    callers keep their starting point otherwise.

    Failed evaluations. :func:`guarded` reads a degenerate point as ``(inf, 0)``,
    which SciPy's L-BFGS-B does not handle: its line search usually stops at once and
    reports convergence (a single failed trial at the third of 40 FITC evaluations
    ended the fit at its start), and its ``fun`` is then the failed trial's ``inf``
    while its ``x`` is the last good iterate, so the rule above, read off SciPy's
    result, threw away every step taken before the failure. So L-BFGS-B is shown a
    failed point as a finite penalty above every value seen so far,
    ``f_max + 1 + |f_max|`` with a zero gradient, which no line search accepts and
    from which it backs off; and the result is the lowest finite evaluation, not
    SciPy's ``fun`` (which after an abnormal line-search end is also the last
    trial's). A failure before any finite value is passed on as ``inf``. Runs
    without a failed evaluation are SciPy's own.

    Parameters
    ----------
    objective : callable
        ``theta`` (ndarray of shape (p,)) -> ``(value, gradient of shape (p,))``;
        wrapped with :func:`guarded`.
    theta0 : ndarray of shape (p,)
        Starting point.
    max_iter : int
        L-BFGS-B iterations (``maxiter``).
    bounds : sequence of (float or None, float or None), length p
    max_fun : int or None
        Limit on objective evaluations (``maxfun``); ``None`` keeps SciPy's default.
    start_value : float or None
        The guarded objective's value at ``theta0`` when the caller already has
        it; otherwise it is taken from the optimiser's first evaluation at
        ``theta0`` (or evaluated once more if ``theta0`` lies outside ``bounds``).
    callback : callable or None
        Called with the iterate (ndarray of shape (p,)) after each iteration.

    Returns
    -------
    result : scipy.optimize.OptimizeResult
        ``x``, ``fun`` and ``jac`` are those of the lowest finite evaluation
        (``inf`` if none was finite); ``start_value``, the guarded objective's
        value at ``theta0``; ``n_failed``, the number of failed evaluations.
    accepted : bool
        ``result.fun`` is finite and strictly below the value at ``theta0``.
    """
    theta0 = np.asarray(theta0, dtype=np.float64)
    if len(bounds) != theta0.size:
        raise ValueError(f"bounds has {len(bounds)} entries for a theta0 of size {theta0.size}")
    if max_iter < 0:
        raise ValueError(f"max_iter must be non-negative, got {max_iter!r}")
    safe = guarded(objective)
    at_start: list[float] = []
    # the lowest finite evaluation (value, theta, gradient) and the highest value
    best: list[tuple[float, np.ndarray, np.ndarray]] = []
    highest = [-math.inf]
    failed = [0]

    def recorded(theta: np.ndarray) -> tuple[float, np.ndarray]:
        value, grad = safe(theta)
        if not at_start and np.array_equal(theta, theta0):
            at_start.append(value)
        if not math.isfinite(value):
            failed[0] += 1
            if math.isfinite(highest[0]):
                # finite and above every value seen: the line search backs off
                return highest[0] + 1.0 + abs(highest[0]), grad
            return value, grad
        highest[0] = max(highest[0], value)
        if not best or value < best[0][0]:
            best[:] = [(value, np.array(theta, dtype=np.float64), np.array(grad, copy=True))]
        return value, grad

    options: dict[str, int] = {"maxiter": int(max_iter)}
    if max_fun is not None:
        options["maxfun"] = int(max_fun)
    result = minimize(
        recorded,
        theta0,
        jac=True,
        method="L-BFGS-B",
        bounds=bounds,
        options=options,
        callback=callback,
    )
    if best:
        if not (math.isfinite(result.fun) and float(result.fun) <= best[0][0]):
            value, x, grad = best[0]
            result.x, result.fun, result.jac = x.copy(), value, grad.copy()
    else:
        result.fun = math.inf
    result.n_failed = failed[0]
    if start_value is None:
        start_value = at_start[0] if at_start else safe(theta0)[0]
    result.start_value = float(start_value)
    accepted = math.isfinite(result.fun) and float(result.fun) < start_value
    return result, accepted


#: SciPy's L-BFGS-B ``status`` of a run that stopped at its iteration or evaluation cap
STATUS_CAP = 1
#: SciPy's L-BFGS-B ``status`` of a run that ended abnormally (e.g.
#: ``ABNORMAL_TERMINATION_IN_LNSRCH``: the line search found no lower point)
STATUS_ABNORMAL = 2


@dataclass
class OptimizerRecord:
    """How the :func:`minimize_lbfgsb` runs of one output's fit ended, over all its runs.

    A DTC fit makes one run per M-step, FITC one, the exact GP one per start.

    Attributes
    ----------
    status : int
        The highest status of the runs, SciPy's L-BFGS-B ``status`` (0 converged, 1
        stopped at an iteration or evaluation cap, 2 ended abnormally) except that a
        run whose message says it ended abnormally counts as 2: SciPy reports such
        a run as 1 when its evaluations had passed ``maxfun`` by then (a FITC line
        search that failed past ``n_steps``); -1 while no run was made.
    message : str
        SciPy's message of the first run that ended with ``status`` (``""``: no run;
        SciPy 1.17 says ``"ABNORMAL: "`` for an abnormal end, without its reason).
    n_runs : int
    n_accepted : int
        Runs whose result was taken (it lowered the NLL below the run's start).
    n_failed : int
        Failed evaluations (``result.n_failed``), summed over the runs.
    """

    status: int = -1
    message: str = ""
    n_runs: int = 0
    n_accepted: int = 0
    n_failed: int = 0

    def add(self, result: OptimizeResult, accepted: bool) -> None:
        """Count one run (the result and acceptance :func:`minimize_lbfgsb` returned)."""
        status = int(result.status)
        if str(result.message).startswith("ABNORMAL"):
            status = STATUS_ABNORMAL
        if status > self.status:
            self.status, self.message = status, str(result.message)
        self.n_runs += 1
        self.n_accepted += int(bool(accepted))
        self.n_failed += int(getattr(result, "n_failed", 0))

    def merge(self, later: OptimizerRecord) -> None:
        """Count the runs of ``later``, made after this record's, as if added one by one.

        The counts add up; ``status`` is the higher of the two and ``message`` the
        first run's of that status (this record's on a tie).
        """
        if later.status > self.status:
            self.status, self.message = later.status, later.message
        self.n_runs += later.n_runs
        self.n_accepted += later.n_accepted
        self.n_failed += later.n_failed


@dataclass
class Evaluation:
    """One NLL + gradient evaluation, as an :class:`EvaluationLog` keeps it.

    Attributes
    ----------
    value : float
        The objective's value (``inf`` for a guarded failure).
    gradient : ndarray of float64, shape (p,)
    failed : bool
        The evaluation raised ``LinAlgError`` (replayed by raising it again).
    state : dict of str to str
        What the evaluation changed besides its result, e.g. FITC's
        ``{"work": "float64"}`` when float32 had to give way.
    seconds : float
        Wall-clock seconds the evaluation took when it was computed.
    """

    value: float
    gradient: np.ndarray
    failed: bool = False
    state: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0


class EvaluationLog(Protocol):
    """An append-only sequence of :class:`Evaluation` records with a replay cursor.

    ``next(digest)`` answers the evaluation at the cursor when its digest is
    ``digest`` (and moves the cursor on); at the end of the log it returns
    ``None``, and on a digest mismatch it drops every record from the cursor on
    (they belong to another path) and returns ``None``. ``append`` adds a record
    at the end, which the cursor has then reached.
    """

    def next(self, digest: bytes) -> Evaluation | None: ...

    def append(self, digest: bytes, evaluation: Evaluation) -> None: ...


class MemoryEvaluationLog:
    """:class:`EvaluationLog` in memory (for tests and for the layers' own checks).

    Attributes
    ----------
    records : list of (bytes, Evaluation)
    replayed, evaluated, dropped : int
        Evaluations answered from the log, computed and appended, and records
        dropped at a digest mismatch.
    """

    def __init__(self) -> None:
        self.records: list[tuple[bytes, Evaluation]] = []
        self.cursor = 0
        self.replayed = self.evaluated = self.dropped = 0

    def next(self, digest: bytes) -> Evaluation | None:
        if self.cursor >= len(self.records):
            return None
        key, evaluation = self.records[self.cursor]
        if key != digest:
            self.dropped += len(self.records) - self.cursor
            del self.records[self.cursor :]
            return None
        self.cursor += 1
        self.replayed += 1
        return evaluation

    def append(self, digest: bytes, evaluation: Evaluation) -> None:
        if self.cursor != len(self.records):
            raise RuntimeError("append before the log's end: replay it first")
        self.records.append((bytes(digest), evaluation))
        self.cursor += 1
        self.evaluated += 1

    def rewind(self) -> None:
        """Start replaying from the first record again (a resumed fit, in memory)."""
        self.cursor = 0


def argument_digest(argument: np.ndarray, context: bytes = b"") -> bytes:
    """SHA-256 of an argument vector (as float64) and of ``context`` (32 bytes).

    Parameters
    ----------
    argument : ndarray of shape (p,)
    context : bytes
        What else the evaluation depends on and the argument does not say
        (an M-step's active set and rows, the working precision).
    """
    h = hashlib.sha256(np.ascontiguousarray(argument, dtype=np.float64).tobytes())
    h.update(len(context).to_bytes(8, "little"))
    h.update(context)
    return h.digest()


def logged_evaluation(
    log: EvaluationLog | None,
    digest: bytes,
    compute: Callable[[], Evaluation],
) -> Evaluation:
    """The evaluation with key ``digest``: from ``log`` if it holds it next, else computed.

    A computed evaluation is appended to ``log``; a ``LinAlgError`` raised by
    ``compute`` is recorded as ``failed`` and raised again, here and on replay, so
    that the caller's guard sees the same thing either way.

    Parameters
    ----------
    log : EvaluationLog or None
        ``None`` computes every time.
    digest : bytes
        :func:`argument_digest` of the argument and its context.
    compute : callable
        ``() -> Evaluation``; ``seconds`` is filled in here.

    Returns
    -------
    Evaluation
    """
    if log is None:
        return compute()
    evaluation = log.next(digest)
    if evaluation is None:
        start = time.perf_counter()
        try:
            evaluation = compute()
        except np.linalg.LinAlgError:
            evaluation = Evaluation(math.inf, np.zeros(0), failed=True)
        evaluation.seconds = time.perf_counter() - start
        log.append(digest, evaluation)
    if evaluation.failed:
        raise np.linalg.LinAlgError("this evaluation failed (recorded in the evaluation log)")
    # the caller owns what it gets (the optimiser may keep or change the gradient)
    return replace(evaluation, gradient=evaluation.gradient.copy(), state=dict(evaluation.state))
