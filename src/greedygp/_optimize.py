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

Optimizer state. Replaying a log needs every evaluation's gradient, and a FITC
fit that learns its pseudo-inputs has ``m d + d + 2`` of them (0.34 MB per
evaluation at m = 2000, d = 21; 100-230 MB for a fit). Given an
:class:`OptimizerStateStore`, :func:`minimize_lbfgsb` therefore drives SciPy's
L-BFGS-B itself, through the reverse-communication routine ``setulb`` that
``scipy.optimize.minimize`` calls, and saves L-BFGS-B's whole state between two
iterations (its work arrays: the last ``maxcor`` correction pairs, the iterate,
the line-search state; ``(2 maxcor + 11) p`` float64 and ``3 p`` int32, that is
``(16 maxcor + 100) p`` bytes, 10.9 MB at p = 42,023) with the log's position. A
resumed run loads the state and goes on from there, bit for bit as if uninterrupted:
the evaluations before it are neither replayed nor needed
(:func:`greedygp.checkpoint.compact` drops them from a log). The driver
mirrors SciPy's own loop; it is checked against ``scipy.optimize.minimize``
once per process (:func:`lbfgsb_driver_matches_scipy`), and where it does not
match (another SciPy), runs fall back to SciPy's ``minimize`` without states.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
import scipy
from scipy.optimize import LbfgsInvHessProduct, OptimizeResult, minimize

__all__ = [
    "Evaluation",
    "EvaluationLog",
    "LOG_2PI",
    "LOG_LENGTHSCALE_BOUNDS",
    "LOG_NOISE_VAR_BOUNDS",
    "LOG_SIGNAL_VAR_BOUNDS",
    "MemoryEvaluationLog",
    "MemoryStateStore",
    "OptimizerRecord",
    "OptimizerState",
    "OptimizerStateStore",
    "STATUS_ABNORMAL",
    "STATUS_CAP",
    "argument_digest",
    "guarded",
    "hyperparameter_bounds",
    "lbfgsb_driver_matches_scipy",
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
    state_store: OptimizerStateStore | None = None,
    caller_state: tuple[Callable[[], dict[str, Any]], Callable[[dict[str, Any]], None]]
    | None = None,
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

    Optimizer states (module docstring). With ``state_store``, the run is driven
    through SciPy's ``setulb`` here, saves its state to the store between
    iterations (at most every ``state_store.interval`` seconds) and, when the store
    holds a state of this run (same start, bounds and caps), goes on from it instead
    of starting afresh. The result is bitwise that of ``scipy.optimize.minimize``. A
    state whose arrays do not fit the run, or hold values no run saves (offsets and
    indices outside ``setulb``'s arrays, on which it would crash the process, or a
    non-finite float), is refused with a ``ValueError`` before the log is moved.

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
    state_store : OptimizerStateStore or None
        Where the run's state is saved and found again (``None``: SciPy's
        ``minimize``, no state).
    caller_state : (callable, callable) or None
        ``(get, set)``: what the caller keeps beside the objective (FITC: its working
        precision and NLL trace), a JSON-serialisable dict saved with each state and
        handed back to ``set`` when a state is loaded.

    Returns
    -------
    result : scipy.optimize.OptimizeResult
        ``x``, ``fun`` and ``jac`` are those of the lowest finite evaluation
        (``inf`` if none was finite); ``start_value``, the guarded objective's
        value at ``theta0``; ``n_failed``, the number of failed evaluations;
        ``restored_iteration``, the iteration the run went on from (0: none).
    accepted : bool
        ``result.fun`` is finite and strictly below the value at ``theta0``.
    """
    theta0 = np.asarray(theta0, dtype=np.float64)
    if len(bounds) != theta0.size:
        raise ValueError(f"bounds has {len(bounds)} entries for a theta0 of size {theta0.size}")
    if max_iter < 0:
        raise ValueError(f"max_iter must be non-negative, got {max_iter!r}")
    tracked = _Tracked(guarded(objective), theta0)
    options: dict[str, int] = {"maxiter": int(max_iter)}
    if max_fun is not None:
        options["maxfun"] = int(max_fun)
    restored = 0
    if state_store is not None and lbfgsb_driver_matches_scipy():
        result, restored = _lbfgsb_resumable(
            tracked, theta0, bounds, options, callback, state_store, caller_state
        )
    else:
        result = minimize(
            tracked,
            theta0,
            jac=True,
            method="L-BFGS-B",
            bounds=bounds,
            options=options,
            callback=callback,
        )
    if tracked.best is not None:
        value, x, grad = tracked.best
        if not (math.isfinite(result.fun) and float(result.fun) <= value):
            result.x, result.fun, result.jac = x.copy(), value, grad.copy()
    else:
        result.fun = math.inf
    result.n_failed = tracked.failed
    result.restored_iteration = restored
    if start_value is None:
        start_value = tracked.at_start[0] if tracked.at_start else tracked.safe(theta0)[0]
    result.start_value = float(start_value)
    accepted = math.isfinite(result.fun) and float(result.fun) < start_value
    return result, accepted


class _Tracked:
    """The guarded objective as L-BFGS-B sees it, and what :func:`minimize_lbfgsb` keeps.

    Attributes
    ----------
    at_start : list of float
        The value at ``theta0`` once evaluated there (empty before).
    best : (float, ndarray of shape (p,), ndarray of shape (p,)) or None
        The lowest finite evaluation: value, argument, gradient.
    highest : float
        The highest finite value (``-inf`` before any).
    failed : int
        Failed evaluations.
    """

    def __init__(self, safe: Objective, theta0: np.ndarray) -> None:
        self.safe, self.theta0 = safe, theta0
        self.at_start: list[float] = []
        self.best: tuple[float, np.ndarray, np.ndarray] | None = None
        self.highest = -math.inf
        self.failed = 0

    def __call__(self, theta: np.ndarray) -> tuple[float, np.ndarray]:
        value, grad = self.safe(theta)
        if not self.at_start and np.array_equal(theta, self.theta0):
            self.at_start.append(value)
        if not math.isfinite(value):
            self.failed += 1
            if math.isfinite(self.highest):
                # finite and above every value seen: the line search backs off
                return self.highest + 1.0 + abs(self.highest), grad
            return value, grad
        self.highest = max(self.highest, value)
        if self.best is None or value < self.best[0]:
            self.best = (value, np.array(theta, dtype=np.float64), np.array(grad, copy=True))
        return value, grad

    def save(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        arrays = {} if self.best is None else {"best_x": self.best[1], "best_jac": self.best[2]}
        meta = {
            "at_start": list(self.at_start),
            "best_fun": None if self.best is None else self.best[0],
            "highest": self.highest,
            "failed": self.failed,
        }
        return arrays, meta

    def load(self, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
        self.at_start = [float(v) for v in meta["at_start"]]
        self.best = None
        if meta["best_fun"] is not None:
            best_x, best_jac = arrays["best_x"].copy(), arrays["best_jac"].copy()
            self.best = (float(meta["best_fun"]), best_x, best_jac)
        self.highest = float(meta["highest"])
        self.failed = int(meta["failed"])


@dataclass
class OptimizerState:
    """L-BFGS-B between two iterations: what a run needs to go on bit for bit.

    Attributes
    ----------
    arrays : dict of str to ndarray
        ``setulb``'s arrays (``x``, ``g``, ``wa`` of ``2 maxcor p + 5 p + 11 maxcor^2
        + 8 maxcor`` floats, ``iwa``, ``task``, ``ln_task``, ``lsave``, ``isave``,
        ``dsave``), the last evaluation (``last_x``, ``last_g``) and the best one
        (``best_x``, ``best_jac``).
    meta : dict
        JSON-serialisable: iteration and evaluation counts, the current and last
        values, the failure bookkeeping, the caller's state, and what the store adds
        (the evaluation log's position).
    """

    arrays: dict[str, np.ndarray]
    meta: dict[str, Any]


class OptimizerStateStore(Protocol):
    """Where :func:`minimize_lbfgsb` saves a run's :class:`OptimizerState`.

    ``load(key, check)`` returns the state saved under ``key`` (and puts the evaluation
    log it goes with at the position it had then), or ``None``; ``check``, when given,
    is called with the state first and raises to refuse it, before the log is moved
    (a seek outside the log's records drops them). ``save(key, state)`` replaces the
    saved state. ``interval`` is the least number of seconds between two saves.
    """

    interval: float

    def load(
        self, key: bytes, check: Callable[[OptimizerState], None] | None = None
    ) -> OptimizerState | None: ...

    def save(self, key: bytes, state: OptimizerState) -> None: ...


class MemoryStateStore:
    """:class:`OptimizerStateStore` in memory, beside a :class:`MemoryEvaluationLog`.

    Parameters
    ----------
    log : MemoryEvaluationLog or None
        The log whose position goes with each state.
    interval : float
        Seconds between saves (0: every iteration).

    Attributes
    ----------
    key : bytes or None
    state : OptimizerState or None
        The last state saved (a copy).
    saves, loads : int
    """

    def __init__(self, log: MemoryEvaluationLog | None = None, interval: float = 0.0) -> None:
        self.log, self.interval = log, float(interval)
        self.key: bytes | None = None
        self.state: OptimizerState | None = None
        self.saves = self.loads = 0

    def save(self, key: bytes, state: OptimizerState) -> None:
        meta = dict(state.meta)
        if self.log is not None:
            meta["log_position"] = self.log.cursor
            meta["log_elapsed"] = self.log.elapsed
        self.key = bytes(key)
        self.state = OptimizerState({k: v.copy() for k, v in state.arrays.items()}, meta)
        self.saves += 1

    def load(
        self, key: bytes, check: Callable[[OptimizerState], None] | None = None
    ) -> OptimizerState | None:
        if self.state is None or self.key != key:
            return None
        state = OptimizerState(
            {k: v.copy() for k, v in self.state.arrays.items()}, dict(self.state.meta)
        )
        if check is not None:
            check(state)
        self.loads += 1
        if self.log is not None:
            self.log.seek(int(state.meta["log_position"]), state.meta.get("log_elapsed"))
        return state


def _lbfgsb_defaults() -> dict[str, Any]:
    """SciPy's L-BFGS-B options as ``minimize`` uses them (its defaults, read off SciPy)."""
    from scipy.optimize import _lbfgsb_py

    parameters = inspect.signature(_lbfgsb_py._minimize_lbfgsb).parameters
    return {
        name: parameters[name].default
        for name in ("maxcor", "ftol", "gtol", "maxfun", "maxiter", "maxls")
    }


def _run_key(
    theta0: np.ndarray, low: np.ndarray, high: np.ndarray, options: dict[str, Any]
) -> bytes:
    """SHA-256 naming one run: SciPy's version, the start, the bounds and the options."""
    h = hashlib.sha256(f"lbfgsb-state-1 scipy {scipy.__version__}".encode())
    for array in (theta0, low, high):
        h.update(np.ascontiguousarray(array, dtype="<f8").tobytes())
    h.update(repr(sorted(options.items())).encode())
    return h.digest()


_STATE_ARRAYS = ("x", "g", "wa", "iwa", "task", "ln_task", "lsave", "isave", "dsave")


def _lbfgsb_resumable(
    tracked: Callable[[np.ndarray], tuple[float, np.ndarray]] | _Tracked,
    theta0: np.ndarray,
    bounds: Sequence[tuple[float | None, float | None]],
    user_options: dict[str, int],
    callback: Callable[[np.ndarray], None] | None,
    store: OptimizerStateStore | None,
    caller_state: tuple[Callable[[], dict[str, Any]], Callable[[dict[str, Any]], None]]
    | None,
) -> tuple[OptimizeResult, int]:
    """SciPy's ``_minimize_lbfgsb`` loop, line by line, with states saved and loaded.

    What ``minimize(fun, theta0, jac=True, method="L-BFGS-B", bounds, options,
    callback)`` does, for bounds given as pairs and a callback of the iterate:
    clip the start into the bounds, evaluate there (its ``ScalarFunction``), then
    call ``setulb`` until it stops, evaluating where it asks (``task`` FG; a point
    equal to the last one evaluated is answered from it) and checking the caps at
    each new iterate (``task`` NEW_X). Returns the result and the iteration the
    run went on from (0: started afresh).
    """
    from scipy.optimize import _lbfgsb
    from scipy.optimize._lbfgsb_py import status_messages, task_messages

    options = {**_lbfgsb_defaults(), **user_options}
    maxcor, maxls = int(options["maxcor"]), int(options["maxls"])
    max_iter, max_fun = int(options["maxiter"]), int(options["maxfun"])
    factr = float(options["ftol"]) / np.finfo(float).eps
    pgtol = float(options["gtol"])
    n = theta0.size
    low = np.array([-np.inf if b[0] is None else float(b[0]) for b in bounds])
    high = np.array([np.inf if b[1] is None else float(b[1]) for b in bounds])
    # minimize passes the bounds through new_bounds_to_old, which reads a NaN as None
    low, high = np.where(low > -np.inf, low, -np.inf), np.where(high < np.inf, high, np.inf)
    if (low > high).any():
        raise ValueError("LBFGSB - one of the lower bounds is greater than an upper bound.")
    # setulb's bound codes: 0 none, 1 lower only, 2 both, 3 upper only
    nbd = np.zeros(n, np.int32)
    nbd[np.isfinite(low) & ~np.isfinite(high)] = 1
    nbd[np.isfinite(low) & np.isfinite(high)] = 2
    nbd[~np.isfinite(low) & np.isfinite(high)] = 3
    low_bnd = np.where(np.isfinite(low), low, 0.0)
    upper_bnd = np.where(np.isfinite(high), high, 0.0)
    key = _run_key(theta0, low, high, options)

    def evaluate(point: np.ndarray) -> tuple[float, np.ndarray]:
        value, grad = tracked(np.copy(point))
        return float(value), np.atleast_1d(grad)

    def check(state: OptimizerState) -> None:
        _check_state(state.arrays, n, maxcor)

    state = store.load(key, check) if store is not None else None
    if state is None:
        restored = 0
        x = np.clip(theta0, low, high)
        last_x = np.array(x, dtype=np.float64)
        last_f, last_g = evaluate(last_x)  # minimize's ScalarFunction evaluates at once
        n_iterations, n_evaluations = 0, 1
        f: float = 0.0
        g = np.zeros(n, np.float64)
        wa = np.zeros(2 * maxcor * n + 5 * n + 11 * maxcor * maxcor + 8 * maxcor, np.float64)
        iwa = np.zeros(3 * n, np.int32)
        task = np.zeros(2, np.int32)
        ln_task = np.zeros(2, np.int32)
        lsave = np.zeros(4, np.int32)
        isave = np.zeros(44, np.int32)
        dsave = np.zeros(29, np.float64)
    else:
        a, meta = state.arrays, state.meta
        _check_state(a, n, maxcor)  # (again: for a store that does not call check)
        x, g, wa, iwa = a["x"], a["g"], a["wa"], a["iwa"]
        task, ln_task, lsave, isave, dsave = (
            a["task"], a["ln_task"], a["lsave"], a["isave"], a["dsave"]
        )
        last_x, last_g = a["last_x"], a["last_g"]
        f, last_f = float(meta["f"]), float(meta["last_f"])
        n_iterations, n_evaluations = int(meta["n_iterations"]), int(meta["n_evaluations"])
        restored = n_iterations
        if isinstance(tracked, _Tracked):
            tracked.load(a, meta["tracked"])
        if caller_state is not None:
            caller_state[1](meta["caller"])
    last_saved = time.monotonic()
    stopped_by_callback = False
    while True:
        g = g.astype(np.float64)
        _lbfgsb.setulb(maxcor, x, low_bnd, upper_bnd, nbd, f, g, factr, pgtol, wa, iwa,
                       task, lsave, isave, dsave, maxls, ln_task)
        if task[0] == 3:  # FG: the value and gradient at x
            if not np.array_equal(x, last_x):
                last_x = np.array(x, dtype=np.float64)
                last_f, last_g = evaluate(last_x)
                n_evaluations += 1
            f, g = last_f, last_g
        elif task[0] == 1:  # NEW_X: an iteration is done
            n_iterations += 1
            if callback is not None:
                try:
                    callback(np.copy(x))
                except StopIteration:
                    stopped_by_callback = True
                    task[0], task[1] = 5, 505
            if n_iterations >= max_iter:
                task[0], task[1] = 5, 504
            elif n_evaluations > max_fun:
                task[0], task[1] = 5, 502
            if (
                store is not None
                and task[0] == 1
                and time.monotonic() - last_saved >= store.interval
            ):
                arrays = {name: value for name, value in zip(
                    _STATE_ARRAYS, (x, g, wa, iwa, task, ln_task, lsave, isave, dsave),
                    strict=True)}
                arrays = {k: np.array(v, copy=True) for k, v in arrays.items()}
                arrays["g"] = np.asarray(g, dtype=np.float64).copy()
                arrays["last_x"] = last_x.copy()
                arrays["last_g"] = np.asarray(last_g, dtype=np.float64).copy()
                meta = {"f": f, "last_f": last_f, "n_iterations": n_iterations,
                        "n_evaluations": n_evaluations}
                if isinstance(tracked, _Tracked):
                    tracked_arrays, meta["tracked"] = tracked.save()
                    arrays.update(tracked_arrays)
                meta["caller"] = caller_state[0]() if caller_state is not None else {}
                store.save(key, OptimizerState(arrays, meta))
                last_saved = time.monotonic()
        else:
            break
    if task[0] == 4:
        status = 0
    elif n_evaluations > max_fun or n_iterations >= max_iter:
        status = 1
    else:
        status = 2
    s = wa[: maxcor * n].reshape(maxcor, n)
    y = wa[maxcor * n : 2 * maxcor * n].reshape(maxcor, n)
    n_corrections = min(int(isave[30]), maxcor)
    result = OptimizeResult(
        fun=f, jac=g, nfev=n_evaluations, njev=n_evaluations, nit=n_iterations,
        status=status,
        message=status_messages[int(task[0])] + ": " + task_messages[int(task[1])],
        x=x, success=status == 0,
        hess_inv=LbfgsInvHessProduct(s[:n_corrections], y[:n_corrections]),
    )
    if stopped_by_callback:
        result.success, result.status = False, 99
        result.message = "`callback` raised `StopIteration`."
    return result, restored


def _check_state(arrays: dict[str, np.ndarray], n: int, maxcor: int) -> None:
    """Refuse a loaded state whose arrays do not fit a run of ``n`` parameters."""
    expected = {
        "x": (np.float64, n), "g": (np.float64, n), "last_x": (np.float64, n),
        "last_g": (np.float64, n),
        "wa": (np.float64, 2 * maxcor * n + 5 * n + 11 * maxcor * maxcor + 8 * maxcor),
        "iwa": (np.int32, 3 * n), "task": (np.int32, 2), "ln_task": (np.int32, 2),
        "lsave": (np.int32, 4), "isave": (np.int32, 44), "dsave": (np.float64, 29),
    }
    if "best_x" in arrays or "best_jac" in arrays:  # the best evaluation (float32 jac too)
        expected["best_x"] = (np.float64, n)
        jac = arrays.get("best_jac")
        expected["best_jac"] = (
            jac.dtype.type if jac is not None and jac.dtype.kind == "f" else np.float64, n
        )
    for name, (dtype, size) in expected.items():
        array = arrays.get(name)
        if array is None or array.dtype != dtype or array.shape != (size,):
            raise ValueError(
                f"the optimizer state's {name!r} does not fit this run ({n} parameters, "
                f"maxcor {maxcor}): expected {np.dtype(dtype).name} of shape ({size},), "
                f"got {None if array is None else (array.dtype.name, array.shape)}"
            )
        if not array.flags.writeable or not array.flags.c_contiguous:
            arrays[name] = np.array(array, dtype=dtype, copy=True)
    # Contents. setulb takes the offsets of its work arrays and the positions it indexes
    # them with (ring-buffer head and tail, free and active sets) from isave and iwa: a
    # value no run of this size holds makes it read and write outside the arrays (a
    # segfault, not an error); a non-finite float goes on silently to another result.
    # A state saved here always holds what is checked (saved at NEW_X, after the first
    # iteration, with every evaluation guarded finite).
    m = maxcor
    isave, iwa = arrays["isave"], arrays["iwa"]
    layout = [m * n, m * m, 4 * m * m, 0]
    for size in (m * n, m * n, m * m, m * m, m * m, 4 * m * m, 4 * m * m, n, n, n, n, n):
        layout.append(layout[-1] + size)
    # isave[21:] is mainlb's: head 26, col 27, itail 28, nfree 37, nact 38, ileave 39,
    # nenter 40 (SciPy's __lbfgsb.c)
    positions = {26: (0, m - 1), 27: (0, m), 28: (0, m - 1), 37: (0, n), 38: (0, n),
                 39: (0, n), 40: (0, n)}
    problems = []
    if isave[:16].tolist() != layout:
        problems.append("isave's work-array layout")
    problems += [f"isave[{i}]" for i, (lo, hi) in positions.items() if not lo <= isave[i] <= hi]
    if iwa[:n].size and not (0 <= iwa[:n].min() and iwa[:n].max() < n):
        problems.append("iwa's free-variable index")
    if iwa[n:2 * n].size and not (-3 <= iwa[n:2 * n].min() and iwa[n:2 * n].max() <= 3):
        problems.append("iwa's bound status")
    if iwa[2 * n:].size and not (0 <= iwa[2 * n:].min() and iwa[2 * n:].max() < n):
        problems.append("iwa's entering/leaving index")
    if not np.isin(arrays["lsave"], (0, 1)).all():
        problems.append("lsave")
    if arrays["task"][0] != 1:  # NEW_X: states are saved between iterations
        problems.append("task")
    problems += [name for name in ("x", "g", "last_x", "last_g", "wa", "dsave", "best_x",
                                   "best_jac")
                 if name in arrays and not np.isfinite(arrays[name]).all()]
    if problems:
        raise ValueError(
            f"the optimizer state holds values no L-BFGS-B run of {n} parameters (maxcor "
            f"{maxcor}) saves, in {', '.join(problems)}: it is damaged"
        )


def _check_problem(theta: np.ndarray) -> tuple[float, np.ndarray]:
    """A small bounded problem with curvature, for :func:`lbfgsb_driver_matches_scipy`."""
    r = theta - np.array([2.0, -1.0, 0.5, 3.0])
    value = float(r @ r + np.sin(3.0 * theta).sum() + 0.1 * theta[0] ** 4)
    return value, 2.0 * r + 3.0 * np.cos(3.0 * theta) + np.array([0.4 * theta[0] ** 3, 0, 0, 0])


@functools.lru_cache(maxsize=1)
def lbfgsb_driver_matches_scipy() -> bool:
    """Whether this module's L-BFGS-B driver retraces ``scipy.optimize.minimize`` here.

    Runs a 4-variable bounded problem both ways (once per process) and compares
    every evaluated point and the results bitwise. ``False`` (another SciPy, whose
    private ``setulb`` or loop differs) makes :func:`minimize_lbfgsb` use
    ``minimize`` without optimizer states, with a warning.
    """
    bounds = [(-1.0, 1.5), (None, 0.0), (0.0, None), (-5.0, 5.0)]
    theta0 = np.array([0.3, -0.2, 0.9, 0.0])
    points: list[list[np.ndarray]] = [[], []]

    def logged(which: int) -> Objective:
        def fun(theta: np.ndarray) -> tuple[float, np.ndarray]:
            points[which].append(theta.copy())
            return _check_problem(theta)

        return fun

    try:
        theirs = minimize(logged(0), theta0, jac=True, method="L-BFGS-B", bounds=bounds,
                          options={"maxiter": 40})
        ours, _ = _lbfgsb_resumable(logged(1), theta0, bounds, {"maxiter": 40}, None, None,
                                    None)
        same = (
            len(points[0]) == len(points[1])
            and all(np.array_equal(a, b) for a, b in zip(points[0], points[1], strict=True))
            and all(np.array_equal(theirs[k], ours[k]) for k in ("x", "fun", "jac"))
            and all(theirs[k] == ours[k] for k in ("nit", "nfev", "njev", "status", "message"))
        )
    except Exception:  # noqa: BLE001 (any failure of SciPy's private interface)
        same = False
    if not same:
        warnings.warn(
            f"greedygp's L-BFGS-B driver does not match SciPy {scipy.__version__}'s "
            "minimize; fits run without optimizer states (a resumed FITC fit replays its "
            "whole evaluation log)",
            RuntimeWarning,
            stacklevel=2,
        )
    return same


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
    """A sequence of :class:`Evaluation` records with a replay cursor.

    Positions count the evaluations of a fit from 0. The records cover the
    positions ``base`` to ``base + len - 1``: ``base`` is 0 unless the log was
    compacted (:meth:`MemoryEvaluationLog.compact`,
    :func:`greedygp.checkpoint.compact`), which drops the records before an
    optimizer state. ``next(digest)`` answers the evaluation at the cursor when its
    digest is ``digest`` (and moves the cursor on); at the end of the log it
    returns ``None``, and on a digest mismatch it drops every record from the
    cursor on (they belong to another path) and returns ``None``; so does a cursor
    before ``base`` (all records are dropped, the fit evaluates from there; a
    :class:`greedygp.checkpoint.FileEvaluationLog` raises a ``CheckpointError``
    instead, leaving its file as it is: its records are on disk). ``append``
    adds a record at the end, which the cursor has then reached. ``seek(position)``
    moves the cursor to where a loaded :class:`OptimizerState` left the fit: inside
    the records or at their end; anywhere else, every record is dropped and the log
    goes on from ``position``; ``elapsed``, the seconds of the evaluations before
    ``position`` as a state recorded them, lets the log count the skipped ones'
    time. ``cursor`` is the cursor's position, ``elapsed`` the seconds of the
    evaluations before it.
    """

    cursor: int
    elapsed: float

    def next(self, digest: bytes) -> Evaluation | None: ...

    def append(self, digest: bytes, evaluation: Evaluation) -> None: ...

    def seek(self, position: int, elapsed: float | None = None) -> None: ...


class MemoryEvaluationLog:
    """:class:`EvaluationLog` in memory (for tests and for the layers' own checks).

    Attributes
    ----------
    records : list of (bytes, Evaluation)
        The records of positions ``base`` on.
    base : int
    cursor : int
    replayed, evaluated, dropped, skipped : int
        Evaluations answered from the log, computed and appended, records dropped
        (a digest mismatch, a cursor before ``base``, a seek outside the records),
        and positions jumped over by :meth:`seek`.
    """

    def __init__(self) -> None:
        self.records: list[tuple[bytes, Evaluation]] = []
        self.base = self.cursor = 0
        self.replayed = self.evaluated = self.dropped = self.skipped = 0
        self.elapsed = self.skipped_seconds = 0.0

    def _drop_from(self, index: int) -> None:
        self.dropped += len(self.records) - index
        del self.records[index:]

    def next(self, digest: bytes) -> Evaluation | None:
        if self.cursor < self.base:  # the records start later: none can answer
            self._drop_from(0)
            self.base = self.cursor
            return None
        index = self.cursor - self.base
        if index >= len(self.records):
            return None
        key, evaluation = self.records[index]
        if key != digest:
            self._drop_from(index)
            return None
        self.cursor += 1
        self.replayed += 1
        self.elapsed += evaluation.seconds
        return evaluation

    def append(self, digest: bytes, evaluation: Evaluation) -> None:
        if self.cursor != self.base + len(self.records):
            raise RuntimeError("append before the log's end: replay it first")
        self.records.append((bytes(digest), evaluation))
        self.cursor += 1
        self.evaluated += 1
        self.elapsed += evaluation.seconds

    def seek(self, position: int, elapsed: float | None = None) -> None:
        position = int(position)
        if not count_seek(self, position, elapsed, len(self.records)):
            self._drop_from(0)
            self.base = position
        self.cursor = position

    def compact(self, position: int) -> None:
        """Drop the records before ``position`` (a state's; at most the log's end)."""
        position = min(int(position), self.base + len(self.records))
        if position > self.base:
            del self.records[: position - self.base]
            self.base = position

    def rewind(self) -> None:
        """Start replaying from the first position again (a resumed fit, in memory)."""
        self.cursor = 0


def count_seek(log: Any, position: int, elapsed: float | None, n_records: int) -> bool:
    """The bookkeeping of an :meth:`EvaluationLog.seek` to ``position``, for both logs.

    Positions jumped forward count as ``skipped`` and, with ``elapsed`` (the seconds
    of the evaluations before ``position``, as a state recorded them), the time they
    took as ``skipped_seconds``; ``elapsed`` becomes the log's. Returns whether
    ``position`` lies inside the records (``base`` to ``base + n_records``), where
    the log keeps them; elsewhere the caller drops them and starts there.
    """
    if position > log.cursor:
        log.skipped += position - log.cursor
        if elapsed is not None:
            log.skipped_seconds += max(0.0, float(elapsed) - log.elapsed)
    if elapsed is not None:
        log.elapsed = float(elapsed)
    return bool(log.base <= position <= log.base + n_records)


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
