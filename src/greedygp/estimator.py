"""The estimator layer: the scikit-learn face of every greedygp model.

All three estimators live here, and only here (issue 10): ``SparseGPRegressor``
(greedy DTC with generalized EM), ``FITCRegressor`` and ``ExactGPRegressor`` (the
paper's baselines). One module rather than one per estimator because they share
the same thin shape and the same imports (scikit-learn's ``BaseEstimator``, the
parameter constraints and :class:`~greedygp.base.GPPredictorMixin`, which gives
them prediction, ``score`` and model files), so scikit-learn is imported by this
layer alone; the math modules they call (:mod:`greedygp.em`, :mod:`greedygp.dtc`,
:mod:`greedygp.fitc`, :mod:`greedygp.exact`) are pure array code, as GPflow's
posteriors and tinygp's solvers are. ``greedygp.fitc.FITCRegressor`` and
``greedygp.exact.ExactGPRegressor`` still resolve, lazily, to the classes here.

Each estimator is thin by design: it validates and standardises the data, builds
the initial hyperparameters, and for every output column calls its engine
(:func:`greedygp.em.fit_dtc`; the FITC optimiser and :func:`~greedygp.fitc.fitc_fit_state`;
:func:`~greedygp.exact.exact_nll_and_grad` and one dense Cholesky factor), as
independent models, each with its own hyperparameters, as in the paper.
"""

from __future__ import annotations

import math
import os
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import replace
from numbers import Integral, Real
from typing import Any

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin, _fit_context
from sklearn.utils._param_validation import Interval, StrOptions
from sklearn.utils.validation import check_is_fitted, validate_data
from threadpoolctl import threadpool_limits

from . import _gpr
from ._inputs import refuse_masked
from ._linalg import jittered_cholesky, solve_lower, solve_upper_from_lower
from ._optimize import (
    LOG_2PI,
    LOG_NOISE_VAR_BOUNDS,
    STATUS_ABNORMAL,
    OptimizerRecord,
    hyperparameter_bounds,
    minimize_lbfgsb,
)
from ._parallel import ThreadPlan, map_outputs, output_generators, worker_count
from .base import (
    COMMON_PARAMETER_CONSTRAINTS,
    DEPRECATED,
    DEPRECATED_CONSTRAINT,
    GPPredictorMixin,
    random_generator,
    random_seed,
    real_targets,
    register,
)
from .checkpoint import FileEvaluationLog, FitCheckpoint
from .criteria import CRITERIA, Selector
from .dtc import negative_log_likelihood
from .em import Progress, fit_dtc
from .exact import exact_nll_and_grad
from .fitc import _optimize_one, fitc_fit_state, fitc_nll_and_grad
from .kernels import Hyperparameters
from .model_file import ModelFileContents, SharedSection, write_model
from .multi_output import (
    SHARED_CRITERIA,
    SharedHyperparameters,
    fit_shared,
    shared_section_arrays,
)
from .online import (
    ONLINE_LOCK,
    REFACTOR_BLOCK,
    GrowthRule,
    OnlineDTC,
    RowBuffer,
    buffer_m_step,
    check_rows,
    state_from_rows,
)
from .predictor import OutputPredictor

__all__ = ["ExactGPRegressor", "FITCRegressor", "SparseGPRegressor"]


@register
class SparseGPRegressor(GPPredictorMixin, RegressorMixin, BaseEstimator):
    """Sparse GP regression (DTC) with a greedily grown active set and generalized EM.

    Parameters
    ----------
    n_active : int, default=1000
        Final active-set size ``m``. ``n_active >= n_samples`` uses every usable
        point, which is the exact GP.
    criterion : {"me", "random", "ig", "cs", "sb", "variance"}, default="me"
        Selection criterion (``"me"``: the paper's maximum error, eq. 10).
    batch_size : int, default=1
        Points inserted per block. 1 is the paper exactly; 16–64 runs the
        updates as BLAS-3 products and picks each block with
        ``min_novelty``-filtered top candidates.
    n_em_iter : int, default=10
        Generalized-EM M-steps; 0 keeps the initial hyperparameters.
    em_schedule : {"incremental", "restart"}, default="incremental"
        ``"incremental"`` interleaves the M-steps with the growth of the active
        set (the paper); ``"restart"`` re-selects from scratch every iteration.
    m_step_iter : int, default=5
        L-BFGS-B iterations per M-step.
    optimize_max_samples : int or None, default=None
        Evaluate each M-step on the active points plus a random subset, this many
        rows in all, or on the active points alone once they are more (``None``:
        all rows, as in the paper).
    lengthscale : float or array-like of shape (d,), default=None
        Initial ARD length scales (of ``kernel``) in input units; ``None``: ``sqrt(d)`` input
        standard deviations.
    signal_var : float or array-like of shape (k,), default=None
        Initial ``sf2`` in squared target units, one for all outputs or one per
        output; ``None``: each target's variance.
    noise_var : float or array-like of shape (k,), default=None
        Initial ``sn2`` in squared target units, likewise; ``None``: half of each
        target's variance.
        Half, because a small initial noise with a still tiny active set makes
        the first M-step's NLL huge, which can send L-BFGS-B to the "everything
        is noise" optimum (length scales at their bounds); the measurements are in
        docs/robot.md ("EM collapse").
    kernel : {"se", "matern52", "matern32"}, default="se"
        The stationary ARD covariance function (:mod:`greedygp.kernels`): the
        paper's squared exponential (eq. 14), or Matern-5/2 / Matern-3/2, whose
        sample paths are less smooth (docs/kernels.md measures them on robot data).
    n_candidates : int, default=59
        ``r`` for ``criterion="sb"``: random candidates scored per inserted point.
    min_novelty : float, default=0.5
        Block selection: a candidate joins a block only if at least this fraction
        of its conditional variance is not explained by the block so far.
    chunk_size : int, default=8192
        Rows per block in the streamed likelihood and gradient.
    blas_threads : int or None, default=None
        Upper limit on BLAS threads during ``fit`` (through threadpoolctl);
        ``None``: the pool's size (OpenBLAS: every core, or
        ``OPENBLAS_NUM_THREADS``). Within it, matrix-vector phases (insertions in
        blocks smaller than 16, e.g. the paper's B = 1) run on one thread, where
        more threads only add overhead, and matrix-matrix phases (M-steps,
        rebuilds, large blocks) on all of them if the phase is large enough to gain
        from them (``rows * m**2 >= 5e10``; smaller ones were as fast or faster on
        one thread), or on one while the 1-minute load average exceeds the core
        count (docs/benchmarks.md, "Threads"). An explicit ``blas_threads`` applies
        to every matrix-matrix phase, whatever its size.
    n_jobs : int or None, default=None
        Cores for ``fit`` (scikit-learn's meaning: ``None`` is 1, ``-1`` all
        cores). Outputs fit at the same time, with the BLAS threads split between
        them so the cores are never oversubscribed. Cores that no output holds
        (more cores than outputs, or a worker's core once no output is left for it)
        run the M-steps' NLL row shards of the outputs still fitting, so a single
        output fits on every core too (:mod:`greedygp._parallel`). With
        ``blas_threads`` set, the results equal those of ``n_jobs=1`` bitwise. With
        ``blas_threads=None`` on an idle machine, ``n_jobs=1`` runs the
        matrix-matrix phases on every core and ``n_jobs=2`` on one each; OpenBLAS's
        threaded sums round differently, and the M-step's optimiser can carry that
        into slightly different hyperparameters.
    dtype : {"float64", "float32"}, default="float64"
        Precision of the M-steps' n-sized products (the kernel chunks, ``V`` and
        the gradient's weights), which run at twice the rate in float32; the
        m x m matrices, their factorisations and every sum over rows stay float64.
        Selection, rebuild and the final model are always float64: their Schur
        complements cancel down to ``sn2``, which float32 sums over n rows cannot
        resolve. An M-step whose float32 NLL fails falls back to float64 with a
        warning. Each M-step evaluation is ~1.9x faster, but the one full fit
        measured was not (more evaluations; docs/benchmarks.md, "float32").
    multi_output : {"independent", "shared"}, default="independent"
        ``"independent"``: one model per output, each with its own active set and
        hyperparameters (the paper). ``"shared"``: one active set and one set of
        length scales for all outputs, with a signal and a noise variance per
        output; ME picks the largest standardised residual across outputs and EM
        minimises the summed NLL (:mod:`greedygp.multi_output`; criteria "me",
        "random", "variance"; float64; the incremental ``em_schedule``). A k-output
        fit then costs about one output's; ``nll_trace_`` holds the summed NLL for
        every output and ``fit_time_`` the fit's time split evenly
        (docs/multi_output.md says when to choose it).
    random_state : int, RandomState instance, Generator or None, default=None
        Seeds the selection's random draws and the M-steps' row subsets.
    callback : callable or None, default=None
        Called with a :class:`greedygp.em.Progress` after every inserted block and
        M-step (the CLI draws its progress bar from it). With ``n_jobs`` > 1 it is
        called from the threads of the outputs fitting at once, possibly at the
        same time (``Progress.output`` says which output). Not stored in model
        files: ``greedygp.load`` warns that it is set to None (a
        ``ParameterNotStoredWarning``).
    prior_mean : callable or None, default=None
        A function ``X (n, d) -> y (n,) or (n, k)`` in the caller's units: the GP
        models ``y - prior_mean(X)`` and prediction adds ``prior_mean(X)`` back
        (a semi-parametric model, e.g. rigid-body inverse dynamics with the GP on
        the residual). Not stored in model files: the file records that one is
        required, and ``greedygp.load(path, prior_mean=f)`` takes it again.
    verbose : bool, default=False
        Show a tqdm progress bar per output on standard error during ``fit``.
    forgetting : float, default=1.0
        :meth:`partial_fit` only: ``lambda`` in (0, 1]. Each new row multiplies the
        weight of every older row's data term by ``lambda`` (the prior ``sn2 I`` never
        decays; DESIGN §8). 1 is exact.
    max_active : int or None, default=None
        :meth:`partial_fit` only: ``None`` keeps the active set fixed; an integer lets
        it grow online up to this size, then replace points (:mod:`greedygp.online`).
    growth_error : float, default=2.0
        Growth: a row qualifies when ``|y - mu|`` exceeds this many noise standard
        deviations ...
    growth_variance : float, default=0.05
        ... and its conditional variance given the active set exceeds this fraction
        of ``sf2``.
    buffer_size : int or None, default=None
        :meth:`partial_fit` only: ``None`` keeps the hyperparameters fixed online; an
        integer keeps a ring buffer of the last ``buffer_size`` rows (the fit's rows
        seed it) on which :meth:`online_m_step` re-learns them.
    checkpoint : str, path-like or None, default=None
        A directory in which ``fit`` logs every M-step evaluation (NLL, gradient)
        as it is computed, one append-only file per output, flushed after each
        record (:mod:`greedygp.checkpoint`). A ``fit`` with the same directory,
        data and parameters (``n_jobs``, ``blas_threads``, ``callback`` and
        ``verbose`` may differ) resumes: the logged evaluations are answered from
        the files and the rest are computed and appended, and the fit equals an
        uninterrupted one bitwise (hyperparameters, active sets, predictions)
        wherever the same BLAS threads round the same way; where a resumed
        evaluation's argument differs from the logged one, the log is cut there and
        the fit evaluates for real. Selection and rebuilds are re-run: 22.6 % of
        the CPU time of a B = 1 fit at m = 500 on 10,000 rows, 8.9 % with
        ``batch_size=32`` (docs/results.md, "Fits that outlast a session").
        Data, parameters or library code other than the log's are refused with a
        :class:`greedygp.checkpoint.CheckpointError`. With ``random_state=None`` the
        seed drawn by the first fit is stored and reused. Disk: ``d + 2`` floats
        plus 82 bytes per evaluation (266 bytes at d = 21; a 10-EM fit keeps
        a few kB). The files are kept
        after the fit (a refit replays them in a fraction of the time); remove the
        directory to start afresh. Not available with ``multi_output="shared"``
        or dask inputs.
    m_step_max_samples : int or None, default="deprecated"
        Old name of ``optimize_max_samples``; setting it warns (``FutureWarning``).

    Attributes
    ----------
    active_set_ : list of ndarray of int
        Per output, the active training rows in insertion order.
    hyperparameters_ : list of dict
        Per output, ``lengthscale`` (input units), ``signal_var`` and
        ``noise_var`` (squared target units).
    nll_trace_ : list of list of float
        Per output, the NLL (standardised units) after the first E-step, after
        every M-step, and once more if the active set had to be regrown because
        the new hyperparameters made some active points numerical duplicates
        (``em_schedule="restart"``: once more after the final E-step, always).
    predictors_ : list of OutputPredictor
        What prediction uses, in standardised units.
    fit_time_ : list of float
        Per output, seconds spent in :func:`greedygp.em.fit_dtc`.
    n_active_ : ndarray of int, shape (k,)
        Per output, the final active-set size; below ``min(n_active, n_samples)``
        when the rest of the points were numerical duplicates of the active set
        (a warning says so).
    n_iter_ : ndarray of int, shape (k,)
        Per output, the generalized-EM M-steps run, :meth:`online_m_step`'s included.
    optimizer_status_ : ndarray of int, shape (k,)
        Per output, the highest SciPy L-BFGS-B ``status`` of its M-steps (those of
        :meth:`online_m_step` included, which add to the five attributes below as
        its docstring says): 0 converged,
        1 stopped at ``m_step_iter`` (an M-step's normal end), 2 ended abnormally
        (e.g. ``ABNORMAL_TERMINATION_IN_LNSRCH``: the line search found no lower
        point); -1 with no M-step (``n_em_iter=0``). With
        ``multi_output="shared"``, the shared M-steps', for every output.
    optimizer_message_ : list of str
        Per output, SciPy's message of the first M-step that ended with that status
        (``""`` with none).
    n_failed_evaluations_ : ndarray of int, shape (k,)
        Per output, NLL evaluations that failed (a Gram matrix not positive
        definite, a non-finite value) over all M-steps; the line search backs off
        from them (:func:`greedygp._optimize.minimize_lbfgsb`).
    n_optimizer_runs_ : ndarray of int, shape (k,)
        Per output, L-BFGS-B runs: one per M-step.
    n_accepted_runs_ : ndarray of int, shape (k,)
        Per output, M-steps whose step was taken (0: the initial hyperparameters
        were kept). Only an output whose M-steps ended abnormally and were all
        rejected, or whose M-steps all failed to move after a failed evaluation,
        warns (``sklearn.exceptions.ConvergenceWarning``); an M-step that stops at
        ``m_step_iter``, or ends abnormally after others moved, does not.
        These five attributes are saved in the model file with ``n_iter_``. A model
        loaded from a file that did not record them has -1, ``""`` and 0, and saving
        it again writes them as not recorded (docs/model-format.md).
    checkpoint_stats_ : list of dict
        Per output with ``checkpoint`` (else empty): ``replayed`` and ``evaluated``
        (evaluations answered from the log and computed), ``dropped`` (records
        dropped: a cut-short tail or a divergent path), ``skipped`` (evaluations
        an optimizer state made unnecessary; FITC only) and ``replayed_seconds``
        (what the replayed and the skipped evaluations took when they were
        computed).
    log_marginal_likelihood_value_ : float or ndarray of shape (k,)
        Eq. 4 at the fitted state in the caller's target units (see
        :meth:`log_marginal_likelihood`).
    n_features_in_ : int
    n_samples_seen_ : int
        Rows used so far: the fit's plus those of every :meth:`partial_fit`.

    Notes
    -----
    One vocabulary across :class:`SparseGPRegressor`, :class:`~greedygp.FITCRegressor`
    and :class:`~greedygp.ExactGPRegressor`:

    * ``n_active``: the number of inputs a sparse model is built on, the active
      points here and FITC's pseudo-inputs (the model file calls both its
      ``active_inputs``); every fitted model reports the number used in ``n_active_``.
    * ``optimize_max_samples``: how many training rows the hyperparameter
      optimiser sees (here each M-step; FITC: its joint optimisation; the exact
      GP: its subset likelihood); ``None`` is all rows.
    * ``chunk_size``: rows per block of a computation whose result does not
      depend on it (memory only); ``batch_size`` is different: it changes the
      selection (points inserted per step).

    Old names (``m_step_max_samples`` here, FITC's ``n_inducing``, the exact GP's
    ``n_subset`` and ``block_size``) still work in this release with a
    ``FutureWarning``.

    Examples
    --------
    >>> import numpy as np
    >>> from greedygp import SparseGPRegressor
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-3, 3, size=(400, 2))
    >>> y = np.sin(X[:, 0]) * np.cos(X[:, 1]) + 0.05 * rng.standard_normal(400)
    >>> model = SparseGPRegressor(n_active=40, n_em_iter=3, random_state=0).fit(X, y)
    >>> mean, std = model.predict(X[:5], return_std=True)  # latent std (eq. 6)
    >>> mean.shape, std.shape
    ((5,), (5,))
    >>> bool(model.score(X, y) > 0.95), model.n_active_.tolist()
    (True, [40])
    >>> model.sample_y(X[:5], n_samples=3).shape
    (5, 3)
    >>> lml, grad = model.log_marginal_likelihood(model.theta_, eval_gradient=True)
    >>> grad.shape  # d length scales, signal and noise variance
    (4,)
    >>> model.save("model.ggp")  # for greedygp.load or the C library
    """

    _parameter_constraints: dict = {
        **COMMON_PARAMETER_CONSTRAINTS,
        "n_active": [Interval(Integral, 1, None, closed="left")],
        "criterion": [StrOptions(set(CRITERIA))],
        "batch_size": [Interval(Integral, 1, None, closed="left")],
        "n_em_iter": [Interval(Integral, 0, None, closed="left")],
        "em_schedule": [StrOptions({"incremental", "restart"})],
        "m_step_iter": [Interval(Integral, 1, None, closed="left")],
        "optimize_max_samples": [Interval(Integral, 1, None, closed="left"), None],
        "n_candidates": [Interval(Integral, 1, None, closed="left")],
        "min_novelty": [Interval(Real, 0, 1, closed="both")],
        "chunk_size": [Interval(Integral, 1, None, closed="left")],
        "blas_threads": [Interval(Integral, 1, None, closed="left"), None],
        "n_jobs": [Integral, None],  # range checked by worker_count
        "dtype": [StrOptions({"float64", "float32"})],
        "multi_output": [StrOptions({"independent", "shared"})],
        "forgetting": [Interval(Real, 0, 1, closed="right")],
        "max_active": [Interval(Integral, 1, None, closed="left"), None],
        "growth_error": [Interval(Real, 0, None, closed="left")],
        "growth_variance": [Interval(Real, 0, None, closed="left")],
        "buffer_size": [Interval(Integral, 1, None, closed="left"), None],
        "checkpoint": [str, os.PathLike, None],
        "m_step_max_samples": [
            Interval(Integral, 1, None, closed="left"), None, DEPRECATED_CONSTRAINT
        ],
    }
    _renamed_params = {"m_step_max_samples": "optimize_max_samples"}

    def __init__(
        self,
        n_active: int = 1000,
        criterion: str = "me",
        batch_size: int = 1,
        n_em_iter: int = 10,
        em_schedule: str = "incremental",
        m_step_iter: int = 5,
        optimize_max_samples: int | None = None,
        lengthscale: float | np.ndarray | None = None,
        signal_var: float | np.ndarray | None = None,
        noise_var: float | np.ndarray | None = None,
        kernel: str = "se",
        n_candidates: int = 59,
        min_novelty: float = 0.5,
        chunk_size: int = 8192,
        blas_threads: int | None = None,
        n_jobs: int | None = None,
        dtype: str = "float64",
        multi_output: str = "independent",
        random_state: Any = None,
        callback: Callable[[Progress], None] | None = None,
        prior_mean: Callable[[np.ndarray], Any] | None = None,
        verbose: bool = False,
        forgetting: float = 1.0,
        max_active: int | None = None,
        growth_error: float = 2.0,
        growth_variance: float = 0.05,
        buffer_size: int | None = None,
        checkpoint: str | os.PathLike | None = None,
        m_step_max_samples: Any = DEPRECATED,
    ):
        self.n_active = n_active
        self.criterion = criterion
        self.batch_size = batch_size
        self.n_em_iter = n_em_iter
        self.em_schedule = em_schedule
        self.m_step_iter = m_step_iter
        self.optimize_max_samples = optimize_max_samples
        self.lengthscale = lengthscale
        self.signal_var = signal_var
        self.noise_var = noise_var
        self.kernel = kernel
        self.n_candidates = n_candidates
        self.min_novelty = min_novelty
        self.chunk_size = chunk_size
        self.blas_threads = blas_threads
        self.n_jobs = n_jobs
        self.dtype = dtype
        self.multi_output = multi_output
        self.random_state = random_state
        self.callback = callback
        self.prior_mean = prior_mean
        self.verbose = verbose
        self.forgetting = forgetting
        self.max_active = max_active
        self.growth_error = growth_error
        self.growth_variance = growth_variance
        self.buffer_size = buffer_size
        self.checkpoint = checkpoint
        self.m_step_max_samples = m_step_max_samples

    def _check_param_combinations(self) -> None:
        """What ``_parameter_constraints`` cannot say: parameters that exclude each other."""
        if self.multi_output == "shared" and self.criterion not in SHARED_CRITERIA:
            raise ValueError(
                f"criterion {self.criterion!r} is not available with multi_output='shared'; "
                f"choose one of {', '.join(SHARED_CRITERIA)}"
            )
        if self.multi_output == "shared" and self.em_schedule != "incremental":
            # fit_shared interleaves its M-steps with the growth; it has no restart
            raise ValueError(
                f"em_schedule {self.em_schedule!r} is not available with "
                "multi_output='shared', which runs the incremental schedule; use "
                "em_schedule='incremental'"
            )
        if self.multi_output == "shared" and self.dtype != "float64":
            raise ValueError("multi_output='shared' runs in float64 only; use dtype='float64'")
        if self.multi_output == "shared" and self.checkpoint is not None:
            raise ValueError("checkpoint is not available with multi_output='shared'")
        worker_count(self.n_jobs, 1)

    @_fit_context(prefer_skip_nested_validation=True)
    def fit(self, X: Any, y: Any) -> SparseGPRegressor:
        """Fit one sparse GP per target column.

        Parameters
        ----------
        X : array-like of shape (n, d)
        y : array-like of shape (n,) or (n, k)

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Bad data (NaN or inf, mismatched lengths, no rows) or parameters; the
            message names the problem.
        TypeError
            ``X`` or ``y`` is a masked array (its mask would be dropped and the values
            under it fitted as they are): pass ``X.filled(value)`` or leave the
            masked rows out.

        Notes
        -----
        A fit that raises once it has begun on the data (or is interrupted) leaves
        the estimator unfitted: every fitted attribute is removed, an earlier fit's
        included. A parameter value that scikit-learn's validation refuses before
        that (one out of its range) changes nothing. ``X`` is taken in row-major order (a
        column-major array is copied), so the same numbers give the same model
        whatever their layout.
        """
        self._resolve_renamed_params()
        self._check_param_combinations()
        with self._unfitted_on_error():
            if self.blas_threads is not None:
                with threadpool_limits(limits=int(self.blas_threads), user_api="blas"):
                    return self._fit(X, y)
            return self._fit(X, y)

    def _fit(self, X: Any, y: Any) -> SparseGPRegressor:
        if "dask" in sys.modules:
            from . import distributed

            if distributed.is_dask_collection(X, y):
                if self.checkpoint is not None:
                    raise ValueError(
                        "checkpoint is not available with dask inputs; "
                        "greedygp.distributed.fit_dtc_distributed has its own checkpoint="
                    )
                # dask arrays chunked by rows: the fit runs on the default Dask client
                return distributed.fit_estimator_on_cluster(self, X, y)
        Z, Y = self._validate_fit_data(X, y)
        n = Z.shape[0]
        checkpoint = _open_checkpoint(self, Z, Y)
        seed = random_seed(self.random_state) if checkpoint is None else checkpoint.seed
        self._start_fitted_attributes(n, Y.shape[1], train_data=(Z, Y))
        bar = _gpr.FitProgressBar("pt") if self.verbose else None
        try:
            self._fit_outputs(Z, Y, seed, bar, checkpoint)
        finally:
            if bar is not None:
                bar.close()
        # stacklevel 4: the caller of fit (through scikit-learn's _fit_context)
        self._finish_fitted_attributes(n, stacklevel=4)
        return self

    def _start_fitted_attributes(
        self, n: int, k: int, train_data: tuple[np.ndarray, np.ndarray] | None
    ) -> None:
        """Empty per-output fitted attributes for a fit of ``k`` outputs on ``n`` rows.

        ``train_data`` (standardised ``Z`` and ``Y``) is kept for
        :meth:`log_marginal_likelihood`; None where the rows stay elsewhere (a cluster).
        """
        self.n_samples_ = n
        self.predictors_ = []
        self.active_set_: list[np.ndarray] = []
        self.nll_trace_: list[list[float]] = []
        self.fit_time_: list[float] = []
        self._raw_nll = []
        self._online_b: list[np.ndarray] = []  # b = L_M^-1 V y per output, for partial_fit
        self._online: list[OnlineDTC] | None = None
        self._online_buffer: RowBuffer | None = None
        # multi_output="shared": the file's shared section and the predictors_ list it
        # was computed for (save() recomputes it for another list)
        self._shared_section: tuple[SharedSection, list] | None = None
        self._train_data = train_data
        self.n_iter_ = np.zeros(k, dtype=int)
        self.checkpoint_stats_: list[dict] = []
        self._optimizer_records: list[OptimizerRecord] = []

    def _store_output_fit(self, j: int, result: Any, seconds: float) -> None:
        """Append output ``j``'s fit (an EM result with a ``DTCState``) to the fitted attributes."""
        self.fit_time_.append(seconds)
        predictor = result.state.predictor()
        predictor.y_mean, predictor.y_scale = float(self._y_mean[j]), float(self._y_scale[j])
        self.predictors_.append(predictor)
        self.active_set_.append(result.state.active_set.copy())
        self.nll_trace_.append(list(result.nll_trace))
        self._raw_nll.append(result.nll_trace[-1])
        self._online_b.append(result.state.b[: result.state.m].copy())
        self._optimizer_records.append(result.optimizer)

    def _finish_fitted_attributes(self, n: int, stacklevel: int) -> None:
        """``n_active_``, ``n_samples_seen_`` and the optimiser's outcome; warn when fewer
        active points were usable, and when no M-step moved an output's hyperparameters
        because they ended abnormally or their trial points failed (``ConvergenceWarning``).

        ``stacklevel`` points the first warning at the user's call of ``fit``.
        """
        # an M-step is a few iterations of an optimiser restarted at each one: its cap
        # (m_step_iter) is its normal end, and an abnormal end is made good by the next
        # M-step; only an output whose M-steps all failed to move is worth a warning
        # (the rule every estimator shares: no warn_for of its own)
        self._record_optimizer_outcome(
            self._optimizer_records,
            warn_for=lambda r: False,
            advice="The initial hyperparameters were kept; give closer ones (lengthscale, "
            "signal_var, noise_var) or fit in float64",
        )
        self.n_active_ = np.array([a.size for a in self.active_set_], dtype=int)
        asked = min(int(self.n_active), n)
        if np.any(self.n_active_ < asked):
            # n_active >= n asks for every row: name both numbers, not the cap as if asked
            wanted = (f"{asked} active points asked for" if asked == int(self.n_active) else
                      f"{asked} training rows (n_active={int(self.n_active)} asks for all)")
            warnings.warn(
                f"only {self.n_active_.min()} of the {wanted} could be used: the other "
                "points are numerical duplicates of the active set under the learned "
                "hyperparameters (see n_active_)",
                UserWarning,
                stacklevel=stacklevel + 1,
            )
        self.n_samples_seen_ = n

    def _fit_outputs(
        self,
        Z: np.ndarray,
        Y: np.ndarray,
        seed: int,
        bar: _gpr.FitProgressBar | None,
        checkpoint: FitCheckpoint | None = None,
    ) -> None:
        k = Y.shape[1]
        if self.multi_output == "shared":
            self._fit_shared(Z, Y, seed, bar)
            return
        # one random stream per output, so that n_jobs cannot change the results
        generators = output_generators(seed, k)

        def fit_one(j: int, plan: ThreadPlan) -> tuple[Any, float, dict | None]:
            def callback(progress: Progress) -> None:
                progress = replace(progress, output=j, n_outputs=k)
                if progress.stage == "m_step":
                    self.n_iter_[j] += 1
                if bar is not None:
                    bar.show_progress(progress)
                if self.callback is not None:
                    self.callback(progress)

            rng = generators[j]
            selector = Selector(
                self.criterion,
                n_candidates=self.n_candidates,
                min_novelty=self.min_novelty,
                rng=rng,
            )
            start = time.perf_counter()
            log = None if checkpoint is None else checkpoint.log(j)
            try:
                result = fit_dtc(
                    Z,
                    np.ascontiguousarray(Y[:, j]),
                    self._initial_hyperparameters(j, k, default_noise=0.5),
                    n_active=self.n_active,
                    selector=selector,
                    batch_size=self.batch_size,
                    n_em_iter=self.n_em_iter,
                    schedule=self.em_schedule,
                    m_step_iter=self.m_step_iter,
                    m_step_max_samples=self._param("optimize_max_samples"),
                    chunk_size=self.chunk_size,
                    rng=rng,
                    callback=callback,
                    dtype=self.dtype,
                    thread_plan=plan,
                    evaluation_log=log,
                )
            finally:
                stats = _close_log(log)
            return result, time.perf_counter() - start, stats

        results = map_outputs(fit_one, k, n_jobs=self.n_jobs, blas_threads=self.blas_threads)
        for j, (result, seconds, stats) in enumerate(results):
            self._store_output_fit(j, result, seconds)
            if stats is not None:
                self.checkpoint_stats_.append(stats)

    def _fit_shared(
        self, Z: np.ndarray, Y: np.ndarray, seed: int, bar: _gpr.FitProgressBar | None
    ) -> None:
        """``multi_output="shared"``: one :func:`greedygp.multi_output.fit_shared` for all k."""
        k = Y.shape[1]
        initial = [
            self._initial_hyperparameters(j, k, default_noise=0.5)
            for j in range(k)
        ]

        def callback(progress: Progress) -> None:
            if progress.stage == "m_step":
                self.n_iter_ += 1
            if bar is not None:
                bar.show_progress(progress)
            if self.callback is not None:
                self.callback(progress)

        def fit_all(_: int, plan: ThreadPlan) -> Any:
            return fit_shared(
                Z,
                Y,
                SharedHyperparameters.from_outputs(initial),
                n_active=self.n_active,
                criterion=self.criterion,
                batch_size=self.batch_size,
                n_em_iter=self.n_em_iter,
                m_step_iter=self.m_step_iter,
                m_step_max_samples=self._param("optimize_max_samples"),
                min_novelty=self.min_novelty,
                chunk_size=self.chunk_size,
                rng=output_generators(seed, 1)[0],
                callback=callback,
                thread_plan=plan,
            )

        # one fit for every output: the BLAS threads of map_outputs' plan for one output,
        # and the cores n_jobs asks for beyond it for the M-steps' row shards
        start = time.perf_counter()
        result = map_outputs(fit_all, 1, n_jobs=self.n_jobs, blas_threads=self.blas_threads)[0]
        seconds = time.perf_counter() - start
        state = result.state
        nlls = state.negative_log_likelihoods()
        for j, predictor in enumerate(state.predictors()):
            predictor.y_mean, predictor.y_scale = float(self._y_mean[j]), float(self._y_scale[j])
            self.predictors_.append(predictor)
            self.active_set_.append(state.active_set.copy())
            self.nll_trace_.append(list(result.nll_trace))
            self._raw_nll.append(float(nlls[j]))
            self._online_b.append(state.b[: state.m, j].copy())
            self.fit_time_.append(seconds / k)
            self._optimizer_records.append(replace(result.optimizer))  # one for all k
        shared = state.shared_predictor()
        # valid only while predictors_ is this list (partial_fit and load replace it)
        self._shared_section = (
            SharedSection(shared.transform, shared.var_weights),
            self.predictors_,
        )

    def save(self, path: Any, *, include_variance: bool = True) -> None:
        """Write the fitted model to ``path`` (format: ``docs/model-format.md``).

        A ``multi_output="shared"`` model is written as a version-2 file with the
        shared section (read by ``greedygp_rt_shared`` in C and
        :class:`~greedygp.realtime.SharedRealtimePredictor`; ``ggrt_load_file``,
        ``RealtimePredictor`` and ``RealtimeOnlineModel`` read version 1 only) as
        long as its outputs still share one kernel and active set: after the fit,
        after loading such a file, and after :meth:`partial_fit` with a fixed active
        set (with or without ``forgetting``), the section then recomputed from the
        updated outputs
        (:func:`greedygp.multi_output.shared_section_arrays`). Once online growth or
        :meth:`online_m_step` has given the outputs their own active sets or length
        scales it is written as version 1 (independent outputs); either file
        predicts what the model in memory predicts.

        Parameters
        ----------
        path : str or path-like
        include_variance : bool
            Store the factors needed by ``predict(return_std=True)``.
        """
        check_is_fitted(self, "predictors_")
        outputs = self.predictors_  # one read: an online_m_step may swap it meanwhile
        section = self._current_shared_section(outputs)
        if section is None:
            super().save(path, include_variance=include_variance)
            return
        if not include_variance:
            outputs = [o.mean_only() for o in outputs]
            section = SharedSection(None, None)
        write_model(
            path,
            ModelFileContents(self.x_mean_, self.x_scale_, outputs, self._metadata(), section),
        )

    def _current_shared_section(self, outputs: list) -> SharedSection | None:
        """The shared section of ``outputs`` (the current ``predictors_``), or None.

        None for a model not fitted (or loaded) as ``multi_output="shared"``, and
        for one whose outputs no longer share their kernel and active set.
        """
        cached = getattr(self, "_shared_section", None)
        if cached is None:
            return None
        section, owner = cached
        if owner is outputs:
            return section
        arrays = shared_section_arrays(outputs)
        if arrays is None:
            return None
        section = SharedSection(*arrays)
        self._shared_section = (section, outputs)
        return section

    def partial_fit(self, X: Any, y: Any) -> SparseGPRegressor:
        """Add rows to the fitted posterior without the rows seen before (DESIGN §8).

        With the active set and hyperparameters fixed (``max_active=None``) and
        ``forgetting=1`` the update is exact: the model equals a batch DTC with the
        same active set and hyperparameters on every row seen, whether rows come in
        blocks or one at a time. One row costs ``O(m^2 + m d)`` per output (a Givens
        update of ``L_M`` and ``b``); memory does not depend on the rows seen. With
        ``forgetting < 1`` each call refactors ``M`` (``O(t m^2 + m^3)``), so feed
        rows in blocks; with ``max_active`` the active set grows, approximately
        (:mod:`greedygp.online` states the approximation and the replacement rule).

        The input and target standardisation stays the one of the first ``fit``;
        the hyperparameters are not re-learned. :meth:`log_marginal_likelihood` is
        NaN after an update, and with growth ``active_set_`` is emptied (the active
        points are no longer all training rows; ``predictors_`` holds them). On a
        model not fitted yet, ``partial_fit(X, y)`` is ``fit(X, y)`` (scikit-learn's
        convention).

        Parameters
        ----------
        X : array-like of shape (t, d)
        y : array-like of shape (t,) or (t, k)
            As in the fit.

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Rows with NaN or inf, a wrong number of features or outputs, targets
            whose column names are not ``target_names_`` (in order), or bad online
            parameters; the model is then left unchanged.
        TypeError
            ``X`` or ``y`` is a masked array; the model is left unchanged.
        """
        if not hasattr(self, "predictors_"):
            return self.fit(X, y)
        options = self._online_options()
        refuse_masked(X=X, y=y)
        X = validate_data(
            self, X, reset=False, dtype=np.float64, order="C", ensure_all_finite=False,
            ensure_2d=True,
        )
        # np.asarray(y) drops a DataFrame's column names: outputs in another order
        # would update the wrong models
        self._check_target_names(y)
        Y = np.asarray(y)
        if Y.dtype.kind == "O":  # converted, as fit's validation converts object arrays
            Y = Y.astype(np.float64)
        Y = real_targets(Y)  # as in fit: complex was cast with its imaginary part dropped
        k = len(self.predictors_)
        given = Y.shape  # for the message: (5,), not the (5, 1) it becomes below
        if Y.ndim == 1 and k == 1:
            Y = Y[:, None]
        if Y.ndim != 2 or Y.shape != (X.shape[0], k):
            raise ValueError(
                f"expected targets of shape ({X.shape[0]},{'' if k == 1 else f' {k}'}) "
                f"for {X.shape[0]} rows and {k} output(s), got shape {given}"
            )
        if np.all(np.isfinite(X)):  # (bad rows are refused below, by check_rows)
            # the GP models the residual of the prior mean, as in fit
            prior = self._prior_mean_at_prediction(X)
            if prior is not None:
                Y = Y - prior
        Z = (X - self.x_mean_) / self.x_scale_
        Ys = [(Y[:, j] - out.y_mean) / out.y_scale for j, out in enumerate(self.predictors_)]
        for ys in Ys:
            check_rows(Z, ys, self.n_features_in_)
        with ONLINE_LOCK:  # an online M-step swaps states only between two calls
            self._partial_fit_checked(Z, np.column_stack(Ys), options)
        return self

    def _online_states(self, options: dict) -> list[OnlineDTC]:
        """The online state per output (made from the fit at the first call)."""
        states = getattr(self, "_online", None)
        if states is None:
            stored_b = getattr(self, "_online_b", None) or [None] * len(self.predictors_)
            states = [
                OnlineDTC.from_predictor(out, b, **_state_options(options))
                for out, b in zip(self.predictors_, stored_b, strict=True)
            ]
            self._online = states
        buffer = getattr(self, "_online_buffer", None)
        if options["buffer_size"] is None:
            self._online_buffer = None
        elif buffer is None or buffer.capacity != options["buffer_size"]:
            buffer = RowBuffer(options["buffer_size"], self.n_features_in_, len(states))
            data = getattr(self, "_train_data", None)
            if data is not None:  # the fit's rows (standardised, as the online rows are)
                buffer.append(*data)
            self._online_buffer = buffer
        return states

    def _partial_fit_checked(self, Z: np.ndarray, Ys: np.ndarray, options: dict) -> None:
        """The update of :meth:`partial_fit` on checked standardised rows (lock held)."""
        k = len(self.predictors_)
        columns = [Ys[:, j] for j in range(k)]
        states = self._online_states(options)
        snapshots = [state._arrays() for state in states]
        try:
            for state, ys in zip(states, columns, strict=True):
                state.forgetting, state.growth = options["forgetting"], options["growth"]
                state.update(Z, ys)
        except BaseException:  # Ctrl-C too: no output may keep rows the others lack
            for state, arrays in zip(states, snapshots, strict=True):
                state._restore_arrays(arrays)
            raise
        self._swap_online(states)
        self.n_samples_seen_ = int(getattr(self, "n_samples_seen_", self.n_samples_)) + Z.shape[0]
        if self._online_buffer is not None:
            self._online_buffer.append(Z, Ys)
        # the fit's rows alone no longer define the model: no likelihood at another theta
        self._train_data = None
        self.n_active_ = np.array([out.n_active for out in self.predictors_], dtype=int)

    def online_m_step(self, max_iter: int | None = None) -> list[bool]:
        """Re-learn the hyperparameters on the row buffer and swap the new posterior in.

        Needs ``buffer_size``. Meant to run on a thread of its own while the control
        loop calls :meth:`partial_fit` and :meth:`predict`: the M-step (eq. 13 with
        the current active inputs fixed, :func:`greedygp.online.buffer_m_step`) and
        the rebuild of ``S, r`` from the buffer (``O(n_buffer m^2)`` per output) run
        without the lock; rows that arrive meanwhile are replayed onto the new
        states, also without the lock while more than a few arrived; the lock is
        taken only to replay the last few (at most 8) and to swap
        ``predictors_`` in one assignment, so a concurrent :meth:`predict` sees the
        old model or the new one, never a mix. The rows older than the buffer are
        dropped from the new posterior (:mod:`greedygp.online` says why): with a
        buffer that holds every row seen, the result is the batch DTC of all rows
        with the same active set under the new hyperparameters.

        Each output's run counts as one more M-step of the model, in the same
        attributes as the fit's M-steps (published with the new posterior): ``n_iter_``
        and ``n_optimizer_runs_`` grow by 1, ``n_accepted_runs_`` by 1 where it was
        accepted, ``n_failed_evaluations_`` by its failed evaluations, and
        ``optimizer_status_`` stays the highest status of all the runs, fit and
        online, with ``optimizer_message_`` that of the first run to reach it (so an
        abnormal end is not hidden by a later run; the latest run's acceptance is the
        return value). These attributes, and the model file that saves them, then
        describe the batch fit and every online M-step since; ``nll_trace_`` stays the
        fit's (an online M-step's NLL is of the buffer, not of the fit's rows). No
        ``ConvergenceWarning`` is raised here: the return value says whether the
        step was taken.

        Parameters
        ----------
        max_iter : int or None
            L-BFGS-B iterations per output; ``None``: ``m_step_iter``.

        Returns
        -------
        accepted : list of bool
            Per output, whether the M-step lowered the NLL on the buffer (if not,
            the hyperparameters are kept and ``S, r`` are still rebuilt from it).

        Raises
        ------
        ValueError
            Unfitted model, no ``buffer_size`` or an empty buffer.
        """
        check_is_fitted(self, "predictors_")
        if self.buffer_size is None:
            raise ValueError("online_m_step needs a row buffer: set buffer_size")
        iterations = self.m_step_iter if max_iter is None else max_iter
        if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)):
            raise ValueError(f"max_iter must be a positive integer, got {iterations!r}")
        if iterations < 1:
            raise ValueError(f"max_iter must be a positive integer, got {iterations!r}")
        with ONLINE_LOCK:
            options = self._online_options()
            states = self._online_states(options)
            buffer = self._online_buffer
            assert buffer is not None  # buffer_size is set (checked above)
            if len(buffer) == 0:
                raise ValueError("online_m_step: the row buffer is empty")
            Z, Y = buffer.rows()
            stamp = buffer.total
            starts = [(state.hyperparameters, state.active_inputs.copy()) for state in states]
        new_states, accepted = [], []
        records = [OptimizerRecord() for _ in starts]
        for j, (hyperparameters, active_inputs) in enumerate(starts):
            new_hyp, ok = buffer_m_step(
                Z,
                Y[:, j],
                active_inputs,
                hyperparameters,
                max_iter=iterations,
                chunk_size=self.chunk_size,
                record=records[j],
            )
            accepted.append(ok)
            new_states.append(
                state_from_rows(new_hyp, active_inputs, Z, Y[:, j], **_state_options(options))
            )
        while True:
            with ONLINE_LOCK:
                if self._online_buffer is not buffer:
                    raise ValueError("buffer_size changed during online_m_step")
                if buffer.total - stamp > len(buffer):  # rows lost: rebuild from the buffer
                    Z, Y = buffer.rows()
                    new_states = [
                        state_from_rows(
                            s.hyperparameters,
                            s.active_inputs,
                            Z,
                            Y[:, j],
                            **_state_options(options),
                        )
                        for j, s in enumerate(new_states)
                    ]
                    stamp = buffer.total
                Z_new, Y_new = buffer.since(stamp)
                if Z_new.shape[0] <= REFACTOR_BLOCK:
                    for j, state in enumerate(new_states):
                        state.update(Z_new, Y_new[:, j])
                    self._swap_online(new_states)
                    self._count_online_m_step(records)
                    return accepted
            stamp += Z_new.shape[0]
            for j, state in enumerate(new_states):  # catch up without the lock
                state.update(Z_new, Y_new[:, j])

    def _count_online_m_step(self, records: list[OptimizerRecord]) -> None:
        """Add one online M-step's runs (a record per output) to the fitted counts (lock held).

        ``n_iter_`` counts it as an M-step; the optimiser's attributes merge it as one
        more run (:meth:`greedygp._optimize.OptimizerRecord.merge`).
        """
        k = len(records)
        merged = self._optimizer_records_from_attributes(k)
        for total, record in zip(merged, records, strict=True):
            total.merge(record)
        self._set_optimizer_attributes(merged)
        n_iter = getattr(self, "n_iter_", None)
        if n_iter is None or len(n_iter) != k:
            n_iter = np.zeros(k, dtype=int)
        self.n_iter_ = np.asarray(n_iter, dtype=int) + np.array(
            [r.n_runs for r in records], dtype=int
        )

    def _swap_online(self, states: list[OnlineDTC]) -> None:
        """Publish ``states`` (lock held): one assignment of ``predictors_``."""
        self._online = states
        self.predictors_ = [
            state.predictor(out.y_mean, out.y_scale)
            for state, out in zip(states, self.predictors_, strict=True)
        ]
        self.active_set_ = [
            active if state.growth is None else np.zeros(0, dtype=np.intp)
            for active, state in zip(self.active_set_, states, strict=True)
        ]
        self._raw_nll = [math.nan] * len(states)
        self._train_data = None
        self.n_active_ = np.array([out.n_active for out in self.predictors_], dtype=int)

    def _online_options(self) -> dict:
        """``forgetting`` and the growth rule, checked (``ValueError`` naming the problem)."""
        # set_params may have changed them since fit: the same constraints as fit's
        self._validate_params()
        forgetting = self.forgetting
        growth = None
        if self.max_active is not None:
            largest = max(out.n_active for out in self.predictors_)
            if self.max_active < largest:
                raise ValueError(
                    f"max_active ({self.max_active}) is below the fitted active-set size "
                    f"({largest})"
                )
            growth = GrowthRule(
                int(self.max_active), float(self.growth_error), float(self.growth_variance)
            )
        buffer_size = None if self.buffer_size is None else int(self.buffer_size)
        return {"forgetting": float(forgetting), "growth": growth, "buffer_size": buffer_size}

    def _negative_log_likelihood(
        self, output: int, hyperparameters: Hyperparameters, X: np.ndarray, y: np.ndarray
    ) -> tuple[float, np.ndarray]:
        # eq. 4 / corrected eq. 11 with this output's fitted active set fixed
        return negative_log_likelihood(
            hyperparameters.to_vector(),
            X,
            y,
            self.active_set_[output],
            chunk_size=self.chunk_size,
            kernel_name=hyperparameters.kernel_name,
        )

    def _metadata(self) -> dict:
        metadata = super()._metadata()
        # partial_fit's rows count too: a loaded model keeps counting from here
        metadata["n_samples_seen"] = int(getattr(self, "n_samples_seen_", metadata["n_samples"]))
        return metadata

    def _output_metadata(self) -> list[dict]:
        records = super()._output_metadata()
        for record, active in zip(records, self.active_set_, strict=True):
            record["active_set"] = [int(i) for i in active]
        return records

    def _restore(self, contents: ModelFileContents) -> None:
        super()._restore(contents)
        outputs = contents.metadata.get("outputs") or [{} for _ in contents.outputs]
        self.active_set_ = [np.asarray(o.get("active_set", []), dtype=np.intp) for o in outputs]
        self.n_samples_seen_ = int(contents.metadata.get("n_samples_seen", self.n_samples_))
        self._online_b, self._online = [], None  # b is recovered from alpha if needed
        self._shared_section = (
            None if contents.shared is None else (contents.shared, self.predictors_)
        )


def _open_checkpoint(estimator: Any, X: np.ndarray, Y: np.ndarray) -> FitCheckpoint | None:
    """The estimator's checkpoint directory for a fit on standardised ``X``, ``Y``, or None."""
    if estimator.checkpoint is None:
        return None
    return FitCheckpoint(
        estimator.checkpoint, estimator, X, Y, estimator.random_state, random_seed
    )


def _close_log(log: FileEvaluationLog | None) -> dict | None:
    """Close an output's log; its counts for ``checkpoint_stats_`` (None without one)."""
    if log is None:
        return None
    log.close()
    return {
        "replayed": log.replayed,
        "evaluated": log.evaluated,
        "dropped": log.dropped,
        "skipped": log.skipped,
        # the skipped evaluations were answered too (by the state that stood for them)
        "replayed_seconds": log.replayed_seconds + log.skipped_seconds,
    }


def _state_options(options: dict) -> dict:
    """The :class:`~greedygp.online.OnlineDTC` keywords of :meth:`_online_options`."""
    return {"forgetting": options["forgetting"], "growth": options["growth"]}


@register
class FITCRegressor(GPPredictorMixin, RegressorMixin, BaseEstimator):
    """FITC sparse GP regression with optimized pseudo-inputs (Snelson & Ghahramani 2006).

    Inputs and targets are standardized internally (zero mean, unit variance per
    column); the hyperparameters live in those units. ``y`` of shape (n, k) gives k
    independent models. Prediction, ``score``, ``save`` and ``greedygp.load`` are
    shared with :class:`greedygp.SparseGPRegressor` (``predict(X, return_std=True,
    include_noise=False)``); the pseudo-inputs are stored as the model file's
    ``active_inputs`` and ``chol_m = sqrt(sn2) L_A`` (module docstring).

    Parameters
    ----------
    n_active : int, default=500
        Number of pseudo-inputs ``m`` (capped at ``n``), the model file's active
        inputs (the name is shared with :class:`SparseGPRegressor`; see Notes).
    n_steps : int or None, default=None
        Optimizer steps: L-BFGS-B iterations are capped at this number, and so are
        likelihood evaluations, except that SciPy checks the evaluation cap only
        between iterations, so the fit ends with the line search under way and
        ``n_iter_`` is ``n_steps + 1`` or a few more when the cap is reached.
        ``None`` uses the paper's learning-curve rule ``150 + m/4``; the paper's
        per-DoF comparison used 650.
    lengthscale : float or array-like of shape (d,) or None
        Initial length scales in input units (default ``sqrt(d)`` input standard
        deviations), as for ``SparseGPRegressor``.
    signal_var, noise_var : float, array-like of shape (k,) or None
        Initial ``sf2``, ``sn2`` in squared target units, one for all outputs or one
        per output (defaults: the target variance and 1% of it).
        The noise default is lower than :class:`SparseGPRegressor`'s half of the
        variance on purpose: that guards the DTC's first M-step, taken with a tenth
        of the active set; here the likelihood sees the whole model from the start.
    kernel : {"se", "matern52", "matern32"}, default="se"
        The stationary ARD covariance function (:mod:`greedygp.kernels`), as for
        ``SparseGPRegressor``.
    optimize_inducing : bool, default=True
        Optimize ``Z`` jointly with the hyperparameters (False: only the
        hyperparameters, ``Z`` stays at the random training subset).
    chunk_size : int, default=4096
        Training rows per chunk in the likelihood and gradient. The sums over the
        chunks round differently for each size, and the optimizer can carry that
        into the fit (300 rows, m = 12, 40 steps: chunk sizes 7 and 4096 fitted
        log hyperparameters 0.03 apart and predictions 3e-5 apart).
    optimize_max_samples : int or None, default=None
        Optimize ``Z`` and the hyperparameters on a random subset of this many
        training rows (``None``: all rows, as in the paper); the final model always
        conditions on all rows. A budget knob: one evaluation costs O(n m^2).
    random_state : int, RandomState instance, Generator or None, default=None
        Seeds the random subsets (pseudo-input initialisation, optimization rows).
    callback : callable or None
        Called with a :class:`greedygp.em.Progress` after each likelihood
        evaluation (``stage="optimize"``, ``em_iteration``: evaluations so far,
        ``n_em_iter``: their cap ``n_steps``, or the evaluations so far once the
        fit has passed it (see ``n_steps``), ``nll``: the value) and once per output
        when it is done (``stage="done"``). Not stored in model files: ``greedygp.load``
        warns that it is set to None (a ``ParameterNotStoredWarning``).
    dtype : {"float64", "float32"}, default="float64"
        Precision of the n-sized products in the optimizer's NLL and gradient
        (:func:`fitc_nll_and_grad`); the final model conditions on all rows in
        float64. An output whose ``K_mm`` is, or becomes, too ill-conditioned for
        float32 (many or close pseudo-inputs, long length scales: the paper's
        m = 2000 on SARCOS) is optimized in float64 from that evaluation on, with a
        ``RuntimeWarning``; so is one whose float32 NLL fails at the start
        (docs/benchmarks.md, "FITC").
    prior_mean : callable or None, default=None
        A function ``X (n, d) -> y (n,) or (n, k)`` in the caller's units; the GP
        models the residual ``y - prior_mean(X)`` and prediction adds it back (as
        for :class:`SparseGPRegressor`).
    verbose : bool, default=False
        Show a tqdm progress bar per output (likelihood evaluations) during ``fit``.
    blas_threads : int or None, default=None
        Upper limit on BLAS threads during ``fit`` (through threadpoolctl);
        ``None``: the pool's size for evaluations of at least ``rows * m**2 = 5e10``,
        else one thread, and one thread while the 1-minute load average exceeds the
        core count (as for :class:`SparseGPRegressor`).
    n_jobs : int or None, default=None
        Cores for ``fit`` (scikit-learn's meaning: ``None`` is 1, ``-1`` all
        cores). Outputs fit at the same time, on threads with the BLAS threads split
        between them so the cores are never oversubscribed; cores that no output
        holds run the likelihood's row shards of the outputs still fitting, so one
        output uses every core too (:mod:`greedygp._parallel`). Each output has its
        own random stream, so with ``blas_threads`` set the results equal those of
        ``n_jobs=1`` bitwise (with ``blas_threads=None``, see
        :class:`SparseGPRegressor`).
    checkpoint : str, path-like or None, default=None
        A directory in which ``fit`` logs every NLL + gradient evaluation of the
        optimiser (with the precision it ran in), one append-only file per output,
        flushed after each record (:mod:`greedygp.checkpoint`). A ``fit`` with the
        same directory, data and parameters (``n_jobs``, ``blas_threads``,
        ``callback`` and ``verbose`` may differ) resumes: the logged evaluations
        are answered from the files and the rest computed and appended, so the fit
        equals an uninterrupted one bitwise (pseudo-inputs, hyperparameters,
        ``nll_trace_``, predictions; a float32 fit switches to float64 at the same
        evaluation) wherever the same BLAS threads round the same way; where a
        resumed evaluation's argument differs from the logged one, the log is cut
        there and the fit evaluates for real. Data, parameters or library code
        other than the log's are refused with a
        :class:`greedygp.checkpoint.CheckpointError`; with
        ``random_state=None`` the seed drawn by the first fit is stored and reused.
        Disk: a record holds the gradient, ``m d + d + 2`` floats with
        ``optimize_inducing`` (``d + 2`` without), plus 99 bytes: at m = 2000,
        d = 21, 336 kB per evaluation and ~220 MB for the paper's 650 steps. So
        L-BFGS-B's own state is saved beside each log too (``output_<j>.state``,
        at most every 30 s; ``(16 maxcor + 100) p`` bytes, 10.9 MB at that size): a
        resumed fit goes on from it without the records before it, and
        :func:`greedygp.checkpoint.compact` drops those records, which leaves a
        directory of a few MB to move to another machine or keep. The files are
        kept after the fit (a refit goes on from the last state or replays, then
        only re-runs the final conditioning on all rows); remove the directory to
        start afresh.
    n_inducing : int, default="deprecated"
        Old name of ``n_active``; setting it warns (``FutureWarning``).

    Attributes
    ----------
    predictors_ : list of OutputPredictor
        What prediction uses (standardized units); ``active_inputs`` are the
        optimized pseudo-inputs.
    hyperparameters_ : list of dict
        Per output: ``lengthscale`` (input units), ``signal_var``, ``noise_var``
        (squared target units).
    nll_trace_ : list of list of float
        FITC NLL (standardized units) at every evaluation, per output.
    fit_time_ : list of float
        Seconds per output.
    n_active_ : ndarray of int, shape (k,)
        Pseudo-inputs per output, ``min(n_active, n_samples)``.
    n_iter_ : ndarray of int, shape (k,)
        Likelihood-and-gradient evaluations per output (``n_steps`` caps both the
        L-BFGS-B iterations and these; scipy checks the cap between iterations, so
        the line search under way when it is reached ends a few evaluations past
        it: 8 evaluations for ``n_steps=5`` were seen).
    optimizer_status_ : ndarray of int, shape (k,)
        Per output, SciPy's L-BFGS-B ``status``: 0 converged, 1 stopped at the
        ``n_steps`` cap (FITC's normal end), 2 ended abnormally before it (e.g.
        ``ABNORMAL_TERMINATION_IN_LNSRCH``: the line search found no lower point;
        also a run that SciPy reports as 1 because its evaluations had passed
        ``n_steps`` when the line search failed, its message then ``"ABNORMAL: "``),
        which warns (``sklearn.exceptions.ConvergenceWarning``), as does a run that
        failed evaluations and kept its start; -1 with ``n_steps=0``.
    optimizer_message_ : list of str
        Per output, SciPy's message (``""`` with no run).
    n_failed_evaluations_ : ndarray of int, shape (k,)
        Per output, evaluations that failed (a Gram matrix not positive definite, a
        non-finite value); the line search backs off from them and the fit keeps the
        lowest NLL evaluated (:func:`greedygp._optimize.minimize_lbfgsb`).
    n_optimizer_runs_ : ndarray of int, shape (k,)
        Per output, L-BFGS-B runs (1; 0 with ``n_steps=0``).
    n_accepted_runs_ : ndarray of int, shape (k,)
        Per output, 1 if the run lowered the NLL below the start's, else 0 (the
        initial pseudo-inputs and hyperparameters were kept). These five attributes
        are saved in the model file with ``n_iter_``. A model loaded from a file that did
        not record them has -1, ``""`` and 0, and saving it again writes them as not
        recorded (docs/model-format.md).
    checkpoint_stats_ : list of dict
        Per output with ``checkpoint`` (else empty), as for
        :class:`SparseGPRegressor`.
    log_marginal_likelihood_value_ : float or ndarray of shape (k,)
        The FITC log marginal likelihood at the fitted state, in the caller's
        target units (see :meth:`log_marginal_likelihood`).
    n_features_in_ : int

    Notes
    -----
    The estimators share one vocabulary (:class:`SparseGPRegressor`'s Notes):
    ``n_active`` is the number of inputs the model is built on, here the
    pseudo-inputs; ``optimize_max_samples`` the rows the optimiser sees;
    ``chunk_size`` rows per block (memory, and rounding: see above). ``n_inducing``
    is the old name of ``n_active`` and still works in this release with a
    ``FutureWarning``.

    Examples
    --------
    >>> import numpy as np
    >>> from greedygp import FITCRegressor
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-3, 3, size=(300, 2))
    >>> y = np.sin(X[:, 0]) * np.cos(X[:, 1]) + 0.05 * rng.standard_normal(300)
    >>> model = FITCRegressor(n_active=20, n_steps=40, random_state=0).fit(X, y)
    >>> model.predictors_[0].active_inputs.shape  # the optimized pseudo-inputs
    (20, 2)
    >>> bool(model.score(X, y) > 0.9)
    True
    >>> mean, cov = model.predict(X[:4], return_cov=True)
    >>> cov.shape
    (4, 4)
    """

    _parameter_constraints: dict = {
        **COMMON_PARAMETER_CONSTRAINTS,
        "n_active": [Interval(Integral, 1, None, closed="left")],
        "n_steps": [Interval(Integral, 0, None, closed="left"), None],
        "optimize_inducing": ["boolean"],
        "chunk_size": [Interval(Integral, 1, None, closed="left")],
        "optimize_max_samples": [Interval(Integral, 2, None, closed="left"), None],
        "dtype": [StrOptions({"float64", "float32"})],
        "blas_threads": [Interval(Integral, 1, None, closed="left"), None],
        "n_jobs": [Integral, None],  # range checked by worker_count
        "checkpoint": [str, os.PathLike, None],
        "n_inducing": [Interval(Integral, 1, None, closed="left"), DEPRECATED_CONSTRAINT],
    }
    _renamed_params = {"n_inducing": "n_active"}

    def __init__(
        self,
        n_active: int = 500,
        n_steps: int | None = None,
        lengthscale: float | np.ndarray | None = None,
        signal_var: float | None = None,
        noise_var: float | None = None,
        kernel: str = "se",
        optimize_inducing: bool = True,
        chunk_size: int = 4096,
        optimize_max_samples: int | None = None,
        random_state: Any = None,
        callback: Callable[[Progress], None] | None = None,
        dtype: str = "float64",
        prior_mean: Callable[[np.ndarray], Any] | None = None,
        verbose: bool = False,
        blas_threads: int | None = None,
        n_jobs: int | None = None,
        checkpoint: str | os.PathLike | None = None,
        n_inducing: Any = DEPRECATED,
    ):
        self.n_active = n_active
        self.n_steps = n_steps
        self.lengthscale = lengthscale
        self.signal_var = signal_var
        self.noise_var = noise_var
        self.kernel = kernel
        self.optimize_inducing = optimize_inducing
        self.chunk_size = chunk_size
        self.optimize_max_samples = optimize_max_samples
        self.random_state = random_state
        self.callback = callback
        self.prior_mean = prior_mean
        self.verbose = verbose
        self.blas_threads = blas_threads
        self.n_jobs = n_jobs
        self.dtype = dtype
        self.checkpoint = checkpoint
        self.n_inducing = n_inducing

    @_fit_context(prefer_skip_nested_validation=True)
    def fit(self, X: Any, y: Any) -> FITCRegressor:
        """Optimize pseudo-inputs and hyperparameters for every output column.

        Parameters
        ----------
        X : array-like of shape (n, d)
        y : array-like of shape (n,) or (n, k)

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Bad data (NaN or inf, mismatched lengths, no rows) or parameters; the
            message names the problem.
        TypeError
            ``X`` or ``y`` is a masked array (its mask would be dropped and the values
            under it fitted as they are): pass ``X.filled(value)`` or leave the
            masked rows out.

        Notes
        -----
        A fit that raises once it has begun on the data (or is interrupted) leaves
        the estimator unfitted: every fitted attribute is removed, an earlier fit's
        included. A parameter value that scikit-learn's validation refuses before
        that (one out of its range) changes nothing. ``X`` is taken in row-major order (a
        column-major array is copied), so the same numbers give the same model
        whatever their layout.
        """
        self._resolve_renamed_params()
        with self._unfitted_on_error():
            return self._fit(X, y)

    def _fit(self, X: Any, y: Any) -> FITCRegressor:
        # validation and standardization shared with the DTC estimator
        Xs, Ys = self._validate_fit_data(X, y)
        n, d = Xs.shape
        if n < 2:
            raise ValueError(f"FITC needs at least 2 training samples, got n_samples={n}")
        self.n_samples_ = n
        m = int(min(self._param("n_active"), n))
        n_steps = 150 + m // 4 if self.n_steps is None else int(self.n_steps)
        checkpoint = _open_checkpoint(self, Xs, Ys)
        seed = random_seed(self.random_state) if checkpoint is None else checkpoint.seed
        self.checkpoint_stats_: list[dict] = []
        self.predictors_: list[OutputPredictor] = []
        self.nll_trace_: list[list[float]] = []
        self.fit_time_: list[float] = []
        self._raw_nll: list[float] = []
        self._optimizer_records: list[OptimizerRecord] = []
        self._train_data = (Xs, Ys)  # for log_marginal_likelihood(theta)
        bar = _gpr.FitProgressBar("eval") if self.verbose else None
        try:
            self._fit_outputs(Xs, Ys, m, n_steps, seed, bar, checkpoint)
        finally:
            if bar is not None:
                bar.close()
        self.n_active_ = np.array([out.n_active for out in self.predictors_], dtype=int)
        self.n_iter_ = np.array([len(trace) for trace in self.nll_trace_], dtype=int)
        # the n_steps cap is FITC's normal end; an abnormal one stopped short of it
        self._record_optimizer_outcome(
            self._optimizer_records,
            warn_for=lambda r: r.status == STATUS_ABNORMAL,
            advice="The fitted model is the one of the lowest NLL evaluated; other "
            "initial hyperparameters (lengthscale, noise_var) or dtype='float64' may "
            "get further",
        )
        return self

    def _fit_outputs(
        self,
        Xs: np.ndarray,
        Ys: np.ndarray,
        m: int,
        n_steps: int,
        seed: int,
        bar: _gpr.FitProgressBar | None,
        checkpoint: FitCheckpoint | None = None,
    ) -> None:
        n = Xs.shape[0]
        n_outputs = Ys.shape[1]
        # one random stream per output, so that n_jobs cannot change the results
        generators = output_generators(seed, n_outputs)

        def report(progress: Progress) -> None:
            if bar is not None:
                bar.show_progress(progress)
            if self.callback is not None:
                self.callback(progress)

        def callback(event: dict) -> None:
            evaluation = int(event["evaluation"])
            report(
                Progress(
                    "optimize",
                    m,
                    m,
                    evaluation,
                    # SciPy checks the evaluation cap between iterations only, so a fit
                    # can pass n_steps: the total then follows the count (never "41 of 40")
                    max(n_steps, evaluation),
                    float(event["nll"]),
                    int(event["output"]),
                    n_outputs,
                )
            )

        def fit_one(
            k: int, plan: ThreadPlan
        ) -> tuple[OutputPredictor, list[float], float, float, dict | None, OptimizerRecord]:
            t0 = time.perf_counter()
            record = OptimizerRecord()
            rng = generators[k]
            hyp0 = self._initial_hyperparameters(k, Ys.shape[1], default_noise=0.01)
            # rows the optimizer sees (all of them unless a budget is set)
            rows = np.arange(n)
            if self.optimize_max_samples is not None and self.optimize_max_samples < n:
                rows = np.sort(rng.choice(n, size=int(self.optimize_max_samples), replace=False))
            # initialise Z from a random subset of those training inputs (of all of them
            # when the optimizer sees fewer rows than there are pseudo-inputs, so that
            # the model has the m = min(n_active, n) pseudo-inputs asked for)
            pool = rows if rows.size >= m else np.arange(n)
            Z0 = Xs[pool[np.sort(rng.choice(pool.size, size=m, replace=False))]]
            # every step of a FITC fit is matrix-matrix work
            log = None if checkpoint is None else checkpoint.log(k)
            # FITC's records hold the pseudo-input gradient: L-BFGS-B's state is kept too,
            # so that a resumed fit needs no records before it (checkpoint.compact)
            states = None if checkpoint is None or log is None else checkpoint.optimizer_state(
                k, log
            )
            with plan.limit(plan.matrix_threads(rows.size, m)):
                try:
                    hyp, Z, trace = _optimize_one(
                        Xs[rows],
                        Ys[rows, k],
                        hyp0,
                        Z0,
                        n_steps,
                        self.optimize_inducing,
                        int(self.chunk_size),
                        callback,
                        k,
                        self.dtype,
                        evaluation_log=log,
                        thread_plan=plan,
                        record=record,
                        state_store=states,
                    )
                finally:
                    stats = _close_log(log)
                st = fitc_fit_state(hyp, Z, Xs, Ys[:, k], chunk_size=int(self.chunk_size))
            predictor = st.predictor(float(self._y_mean[k]), float(self._y_scale[k]))
            report(
                Progress("done", m, m, len(trace), max(n_steps, len(trace)), st.nll, k, n_outputs)
            )
            return predictor, trace, st.nll, time.perf_counter() - t0, stats, record

        results = map_outputs(
            fit_one, n_outputs, n_jobs=self.n_jobs, blas_threads=self.blas_threads
        )
        for predictor, trace, nll, seconds, stats, record in results:
            self._optimizer_records.append(record)
            self.predictors_.append(predictor)
            self.nll_trace_.append(trace)
            self._raw_nll.append(nll)
            self.fit_time_.append(seconds)
            if stats is not None:
                self.checkpoint_stats_.append(stats)

    def _negative_log_likelihood(
        self, output: int, hyperparameters: Hyperparameters, X: np.ndarray, y: np.ndarray
    ) -> tuple[float, np.ndarray]:
        # the FITC NLL with this output's fitted pseudo-inputs fixed
        nll, grad_theta, _ = fitc_nll_and_grad(
            hyperparameters,
            self.predictors_[output].active_inputs,
            X,
            y,
            chunk_size=int(self.chunk_size),
        )
        return nll, grad_theta


@register
class ExactGPRegressor(GPPredictorMixin, RegressorMixin, BaseEstimator):
    """Exact GP regression on all n points, hyperparameters from a random subset.

    Parameters
    ----------
    optimize_max_samples : int or None, default=2000
        Rows of the random subset whose exact marginal likelihood the
        hyperparameters are fitted on (capped at n; ``None``: all rows, ``O(n^3)``
        per evaluation).
    optimizer : {"lbfgs", None}, default="lbfgs"
        ``None`` keeps the initial hyperparameters (as scikit-learn's ``optimizer=None``).
    max_iter : int, default=200
        L-BFGS-B iterations on the subset likelihood, per start.
    n_starts : int, default=2
        L-BFGS-B runs from this many starting points and keeps the one with the
        lowest subset NLL. Start ``i`` (0-based) is the initial hyperparameters
        below with the noise variance times ``10**i`` (default: 1 %, then 10 % of
        the target variance), as long as that stays within the optimiser's noise
        bounds (``sn2`` in [1e-7, 1e2], standardized units); the starts that would
        pass the upper bound go down instead, to the initial noise variance divided
        by 10, 100, ... down to the lower bound, so that every start is distinct
        (past a bound, L-BFGS-B clipped them all to it and reran one optimisation).
        That leaves 10 starts for the default noise (1e-7 to 1e2 of the target
        variance); more than the starts a ``noise_var`` leaves is a ``ValueError``
        naming the limit. One start can end in a white-noise fit: on the real
        Barrett WAM's DoF 6 (``X_hyper``, 1,200 rows) the 1 % start stopped after 7
        iterations with every length scale at 0.2 input standard deviations
        (subset log marginal likelihood 323, test NMSE 0.99), the 10 % start found
        length scales of 7-10^4 (log marginal likelihood 1039, NMSE 0.25).
    lengthscale : float or array-like of shape (d,) or None
        Initial length scales in input units (default ``sqrt(d)`` input standard
        deviations), as for ``SparseGPRegressor``.
    signal_var, noise_var : float, array-like of shape (k,) or None
        Initial ``sf2``, ``sn2`` in squared target units, one for all outputs or one
        per output (defaults: the target variance and 1% of it).
        The noise default is lower than :class:`SparseGPRegressor`'s half of the
        variance on purpose: that guards the DTC's first M-step, taken with a tenth
        of the active set; here the likelihood sees the whole model from the start.
    kernel : {"se", "matern52", "matern32"}, default="se"
        The stationary ARD covariance function (:mod:`greedygp.kernels`), as for
        ``SparseGPRegressor``.
    standardize : bool, default=True
        Standardize inputs and targets internally (False: the model works in the
        caller's units, which is how it is compared with scikit-learn). Without it
        the defaults above become ``sqrt(d)``, 1 and 0.01 in the caller's units, and
        the optimizer's bounds (length scales in [1e-3, 1e4], ``sf2`` in [1e-4, 1e3],
        ``sn2`` in [1e-7, 1e2]) apply in those units too: they suit data of about
        unit scale, so ``fit`` warns when an input's or a target's standard
        deviation is more than 10 times away from 1 and hyperparameters are optimised.
    keep_factor : bool, default=True
        Keep the factors per output (two n×n arrays, module docstring), needed by
        ``return_std`` and ``return_cov``; False keeps O(n d) per output when only
        the mean is wanted.
    chunk_size : int, default=2048
        Rows per block when building ``K`` and test rows per block when predicting.
    random_state : int, RandomState instance, Generator or None, default=None
        Seeds the subset.
    callback : callable or None, default=None
        Called with a :class:`greedygp.em.Progress` (``stage="optimize"``) after
        every L-BFGS-B iteration and once per output when it is done. Not stored in
        model files: ``greedygp.load`` warns that it is set to None (a
        ``ParameterNotStoredWarning``).
    prior_mean : callable or None, default=None
        A function ``X (n, d) -> y (n,) or (n, k)`` in the caller's units; the GP
        models the residual ``y - prior_mean(X)`` and prediction adds it back (as
        for :class:`SparseGPRegressor`).
    verbose : bool, default=False
        Show a tqdm progress bar per output (L-BFGS-B iterations on the subset)
        during ``fit``.
    n_subset : int, default="deprecated"
        Old name of ``optimize_max_samples``; setting it warns (``FutureWarning``).
    block_size : int, default="deprecated"
        Old name of ``chunk_size``; setting it warns (``FutureWarning``).

    Attributes
    ----------
    predictors_ : list of OutputPredictor
        What prediction uses (standardized units): every training row as an
        active input, ``alpha = K^-1 y`` and the factors of the module docstring.
    hyperparameters_ : list of dict
        Per output: ``lengthscale`` (input units), ``signal_var``, ``noise_var``
        (squared target units).
    alpha_ : list of ndarray of shape (n,)
        ``K^-1 y`` per output (standardized units).
    subset_ : ndarray of int
        Rows of the hyperparameter subset.
    fit_time_ : list of float
        Seconds per output (subset optimization plus the exact factorisation).
    n_active_ : ndarray of int, shape (k,)
        Per output, the rows the model conditions on (``n``).
    n_iter_ : ndarray of int, shape (k,)
        L-BFGS-B iterations per output, summed over the ``n_starts`` runs (0 with
        ``optimizer=None``).
    optimizer_status_ : ndarray of int, shape (k,)
        Per output, the highest SciPy L-BFGS-B ``status`` of its ``n_starts`` runs:
        0 converged, 1 stopped at ``max_iter``, 2 ended abnormally (e.g.
        ``ABNORMAL_TERMINATION_IN_LNSRCH``: the line search found no lower point);
        -1 with ``optimizer=None`` or ``max_iter=0``. As with scikit-learn's
        ``GaussianProcessRegressor``, a status above 0 warns
        (``sklearn.exceptions.ConvergenceWarning``), as do runs that all failed
        evaluations and kept their starts.
    optimizer_message_ : list of str
        Per output, SciPy's message of the first run that ended with that status
        (``""`` with no run).
    n_failed_evaluations_ : ndarray of int, shape (k,)
        Per output, evaluations that failed (``K`` not positive definite, a
        non-finite value) over the runs; the line search backs off from them
        (:func:`greedygp._optimize.minimize_lbfgsb`).
    n_optimizer_runs_ : ndarray of int, shape (k,)
        Per output, L-BFGS-B runs (``n_starts``; 0 without optimisation).
    n_accepted_runs_ : ndarray of int, shape (k,)
        Per output, runs that lowered the subset NLL below their start's (0: the
        hyperparameters are one of the starts). These five attributes are saved in
        the model file with ``n_iter_``. A model loaded from a file that did
        not record them has -1, ``""`` and 0, and saving it again writes them as not
        recorded (docs/model-format.md).
    log_marginal_likelihood_value_ : float or ndarray of shape (k,)
        Log marginal likelihood of all n training targets at the fitted
        hyperparameters, in the caller's target units (see
        :meth:`log_marginal_likelihood`).
    n_features_in_ : int

    Notes
    -----
    The three estimators share one vocabulary. ``optimize_max_samples`` is, in
    each, the number of rows the hyperparameter optimiser sees (DTC: each
    M-step; FITC: the pseudo-input and hyperparameter optimisation; here: the
    subset likelihood); ``chunk_size`` is rows per block of a computation whose
    result does not depend on it (memory only); ``n_active`` is the number of
    inputs a sparse model is built on (active points or pseudo-inputs), and the
    fitted ``n_active_`` of every model, here ``n``.

    Examples
    --------
    >>> import numpy as np
    >>> from greedygp import ExactGPRegressor
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-3, 3, size=(300, 2))
    >>> y = np.sin(X[:, 0]) * np.cos(X[:, 1]) + 0.05 * rng.standard_normal(300)
    >>> model = ExactGPRegressor(optimize_max_samples=100, max_iter=50, random_state=0)
    >>> bool(model.fit(X, y).score(X, y) > 0.95)
    True
    >>> mean, std = model.predict(X[:3], return_std=True, include_noise=True)
    >>> std.shape
    (3,)
    """

    _parameter_constraints: dict = {
        **COMMON_PARAMETER_CONSTRAINTS,
        "optimize_max_samples": [Interval(Integral, 1, None, closed="left"), None],
        "optimizer": [StrOptions({"lbfgs"}), None],
        "max_iter": [Interval(Integral, 0, None, closed="left")],
        "n_starts": [Interval(Integral, 1, None, closed="left")],
        "standardize": ["boolean"],
        "keep_factor": ["boolean"],
        "chunk_size": [Interval(Integral, 1, None, closed="left")],
        "n_subset": [Interval(Integral, 1, None, closed="left"), DEPRECATED_CONSTRAINT],
        "block_size": [Interval(Integral, 1, None, closed="left"), DEPRECATED_CONSTRAINT],
    }
    _renamed_params = {"n_subset": "optimize_max_samples", "block_size": "chunk_size"}

    def __init__(
        self,
        optimize_max_samples: int | None = 2000,
        optimizer: str | None = "lbfgs",
        max_iter: int = 200,
        n_starts: int = 2,
        lengthscale: float | np.ndarray | None = None,
        signal_var: float | None = None,
        noise_var: float | None = None,
        kernel: str = "se",
        standardize: bool = True,
        keep_factor: bool = True,
        chunk_size: int = 2048,
        random_state: Any = None,
        callback: Callable[[Progress], None] | None = None,
        prior_mean: Callable[[np.ndarray], Any] | None = None,
        verbose: bool = False,
        n_subset: Any = DEPRECATED,
        block_size: Any = DEPRECATED,
    ):
        self.optimize_max_samples = optimize_max_samples
        self.optimizer = optimizer
        self.max_iter = max_iter
        self.n_starts = n_starts
        self.lengthscale = lengthscale
        self.signal_var = signal_var
        self.noise_var = noise_var
        self.kernel = kernel
        self.standardize = standardize
        self.keep_factor = keep_factor
        self.chunk_size = chunk_size
        self.random_state = random_state
        self.callback = callback
        self.prior_mean = prior_mean
        self.verbose = verbose
        self.n_subset = n_subset
        self.block_size = block_size

    @staticmethod
    def _warn_off_unit_scale(X: np.ndarray, Y: np.ndarray) -> None:
        """Warn when ``X`` (n, d) or ``Y`` (n, k), in the caller's units, is far from unit scale.

        ``ExactGPRegressor(standardize=False)`` optimises with the bounds and defaults
        meant for standardized data; an input or target standard deviation more than
        10 times from 1 puts its fitted hyperparameters near or at those bounds (e.g.
        targets of variance 1e6 ended at ``sf2 = 1e3``, every length scale at 1e-3 and
        test NMSE 1.0).
        """
        for what, A in (("X", X), ("y", Y)):
            std = np.std(A, axis=0)
            off = np.flatnonzero((std > 0) & ((std > 10.0) | (std < 0.1)))
            if off.size:
                j = int(off[0])
                warnings.warn(
                    f"ExactGPRegressor(standardize=False): {what} column {j} has standard "
                    f"deviation {std[j]:.3g}, but the optimizer's bounds and defaults are for "
                    "data of about unit scale (length scales 1e-3..1e4, default sqrt(d); sf2 "
                    "1e-4..1e3, default 1; sn2 1e-7..1e2, default 0.01, in the caller's "
                    "units); use standardize=True, rescale the data, or fix the "
                    "hyperparameters (optimizer=None)",
                    UserWarning,
                    stacklevel=5,  # the caller of fit (through scikit-learn's _fit_context)
                )
                return

    def _predict_chunk_size_in_use(self) -> int:
        return int(self._param("chunk_size"))

    def _factorise(self, hyp: Hyperparameters, X: np.ndarray) -> np.ndarray:
        """``L = chol(K(X, X) + sn2 I)``, ``K`` built block by block in one n×n array."""
        kern = hyp.kernel()
        n = X.shape[0]
        block = int(self._param("chunk_size"))
        K = np.empty((n, n))
        Zs = kern.scale(X)
        for start in range(0, n, block):
            rows = slice(start, min(start + block, n))
            K[rows] = kern.evaluate_scaled(Zs[rows], Zs)
        K[np.diag_indices(n)] += hyp.noise_var
        L, _ = jittered_cholesky(K)
        return L

    @_fit_context(prefer_skip_nested_validation=True)
    def fit(self, X: Any, y: Any) -> ExactGPRegressor:
        """Fit hyperparameters on a subset, then factorise the full kernel matrix.

        Parameters
        ----------
        X : array-like of shape (n, d)
        y : array-like of shape (n,) or (n, k)

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Bad data (NaN or inf, mismatched lengths, no rows) or parameters; the
            message names the problem. Also ``n_starts`` above the distinct
            starts the noise bounds hold (see ``n_starts``), before any output is
            fitted.
        TypeError
            ``X`` or ``y`` is a masked array (its mask would be dropped and the values
            under it fitted as they are): pass ``X.filled(value)`` or leave the
            masked rows out.

        Notes
        -----
        A fit that raises once it has begun on the data (or is interrupted) leaves
        the estimator unfitted: every fitted attribute is removed, an earlier fit's
        included. A parameter value that scikit-learn's validation refuses before
        that (one out of its range) changes nothing. ``X`` is taken in row-major order (a
        column-major array is copied), so the same numbers give the same model
        whatever their layout.
        """
        self._resolve_renamed_params()
        with self._unfitted_on_error():
            return self._fit(X, y)

    def _fit(self, X: Any, y: Any) -> ExactGPRegressor:
        Xs, Ys = self._validate_fit_data(X, y, standardize=bool(self.standardize))
        if not self.standardize and self.optimizer == "lbfgs" and self.max_iter > 0:
            self._warn_off_unit_scale(Xs, Ys)
        n = Xs.shape[0]
        self.n_samples_ = n
        rng = random_generator(self.random_state)
        cap = self._param("optimize_max_samples")
        s = n if cap is None else min(int(cap), n)
        self.subset_ = np.sort(rng.choice(n, size=s, replace=False))
        self.predictors_: list[OutputPredictor] = []
        self.fit_time_: list[float] = []
        self.n_iter_ = np.zeros(Ys.shape[1], dtype=int)
        self._raw_nll: list[float] = []
        self._optimizer_records: list[OptimizerRecord] = []
        self._train_data = (Xs, Ys)  # for log_marginal_likelihood(theta)
        bar = _gpr.FitProgressBar("it") if self.verbose else None
        try:
            self._fit_outputs(Xs, Ys, bar)
        finally:
            if bar is not None:
                bar.close()
        self.n_active_ = np.full(Ys.shape[1], n, dtype=int)
        # as scikit-learn's GaussianProcessRegressor: any start that did not converge,
        # max_iter reached included, warns
        self._record_optimizer_outcome(
            self._optimizer_records,
            warn_for=lambda r: r.status > 0,
            advice=f"Increase max_iter (now {int(self.max_iter)}) or n_starts, or give "
            "initial hyperparameters closer to the optimum",
        )
        return self

    def _report(self, progress: Progress, bar: _gpr.FitProgressBar | None) -> None:
        if bar is not None:
            bar.show_progress(progress)
        if self.callback is not None:
            self.callback(progress)

    def _noise_starts(self, hyp0: Hyperparameters, output: int) -> list[float]:
        """``log sn2`` of each of the ``n_starts`` starts from ``hyp0`` (see ``n_starts``).

        Start 0 is ``hyp0``'s own; then ``+ j log 10`` for ``j = 1, 2, ...`` while
        within the upper noise bound, then ``- j log 10`` while within the lower one.

        Raises
        ------
        ValueError
            ``n_starts`` is more than the distinct starts within the bounds.
        """
        low, high = LOG_NOISE_VAR_BOUNDS
        first = float(hyp0.to_vector()[-1])
        slack = 1e-9  # a start on a bound up to rounding (1 % times 10**4 = 1e2) counts
        clipped = min(max(first, low), high)  # where L-BFGS-B starts start 0
        starts = [first]
        step = math.log(10.0)
        for direction in (1, -1):
            j = 1
            while len(starts) < int(self.n_starts):
                value = first + direction * j * step
                if not low - slack <= value <= high + slack:
                    break
                if abs(value - clipped) > slack:
                    starts.append(value)
                j += 1
        if len(starts) < int(self.n_starts):
            units = "standardized" if self.standardize else "the caller's"
            raise ValueError(
                f"n_starts={int(self.n_starts)} asks for more starts than the noise bounds "
                f"hold: from output {output}'s initial noise variance {math.exp(first):.3g} "
                f"({units} units), {len(starts)} starts 10 times apart lie within the "
                f"optimizer's bounds sn2 in [{math.exp(low):.0e}, {math.exp(high):.0e}]; "
                f"use n_starts <= {len(starts)}"
            )
        return starts

    def _fit_outputs(
        self, Xs: np.ndarray, Ys: np.ndarray, bar: _gpr.FitProgressBar | None
    ) -> None:
        n, d = Xs.shape
        n_outputs = Ys.shape[1]
        bounds = hyperparameter_bounds(d)
        max_iter = int(self.max_iter)
        optimise = self.optimizer == "lbfgs" and max_iter > 0
        initial = [
            self._initial_hyperparameters(k, n_outputs, default_noise=0.01)
            for k in range(n_outputs)
        ]
        # every output's starts are checked before the first is fitted
        noise_starts = [self._noise_starts(h, k) for k, h in enumerate(initial)] if optimise else []
        for k in range(n_outputs):
            t0 = time.perf_counter()
            hyp = initial[k]
            record = OptimizerRecord()
            if optimise:
                hyp = self._optimise(
                    hyp, Xs[self.subset_], Ys[self.subset_, k], k, bar, bounds, noise_starts[k],
                    record,
                )
            self._optimizer_records.append(record)
            # exact conditioning on all n rows: a = L^-T L^-1 y
            L = self._factorise(hyp, Xs)
            a = solve_upper_from_lower(L, solve_lower(L, Ys[:, k]))
            # NLL of all n rows: ½ y^T a + Σ log L_ii + n/2 log 2π
            self._raw_nll.append(
                0.5 * float(Ys[:, k] @ a) + float(np.sum(np.log(np.diag(L)))) + 0.5 * n * LOG_2PI
            )
            chol_active = chol_m = None
            if self.keep_factor:
                # L = L_0 / sqrt(2), L_M = sqrt(2 sn2) I: the shared formula's
                # 2q - q is the exact latent variance's q (greedygp.predictor)
                L *= math.sqrt(0.5)
                chol_active = L
                chol_m = np.eye(n) * math.sqrt(2.0 * hyp.noise_var)
            del L
            self.predictors_.append(
                OutputPredictor(
                    hyp, Xs, a, chol_active, chol_m, float(self._y_mean[k]),
                    float(self._y_scale[k]),
                )
            )
            self.fit_time_.append(time.perf_counter() - t0)
            self._report(
                Progress("done", n, n, int(self.n_iter_[k]), max_iter * int(self.n_starts),
                         self._raw_nll[-1], k, n_outputs),
                bar,
            )

    def _optimise(
        self,
        hyp0: Hyperparameters,
        X_subset: np.ndarray,
        y_subset: np.ndarray,
        output: int,
        bar: _gpr.FitProgressBar | None,
        bounds: list[tuple[float, float]],
        noise_starts: list[float],
        record: OptimizerRecord,
    ) -> Hyperparameters:
        """L-BFGS-B on the subset's exact NLL from ``n_starts`` points, the best kept.

        Start ``i`` is ``hyp0`` with ``log sn2 = noise_starts[i]``
        (:meth:`_noise_starts`); each run keeps its own start unless it improves on
        it, and the run with the lowest NLL wins (the first on ties), so
        ``n_starts=1`` is the single run of earlier versions. ``record`` counts the runs.
        """
        n_outputs = len(self._y_scale)
        max_iter = int(self.max_iter)
        last = [math.nan]
        iterations = [0]

        def fun(theta: np.ndarray) -> tuple[float, np.ndarray]:
            nll, grad = exact_nll_and_grad(hyp0.with_vector(theta), X_subset, y_subset)
            last[0] = nll
            return nll, grad

        def show(_: np.ndarray) -> None:
            iterations[0] += 1
            m = X_subset.shape[0]
            self._report(
                Progress("optimize", m, m, iterations[0], max_iter * int(self.n_starts),
                         last[0], output, n_outputs),
                bar,
            )

        best: tuple[float, Hyperparameters] | None = None
        for start_index, log_noise in enumerate(noise_starts):
            # theta = [log ell, log sf2, log sn2]; start 0 is hyp0's own, bit for bit
            theta0 = hyp0.to_vector()
            if start_index:
                theta0[-1] = log_noise
            res, accepted = minimize_lbfgsb(
                fun, theta0, max_iter=max_iter, bounds=bounds, callback=show
            )
            record.add(res, accepted)
            end = hyp0.with_vector(res.x if accepted else theta0)
            value = float(res.fun) if accepted else res.start_value
            if best is None or value < best[0]:
                best = (value, end)
        self.n_iter_[output] = iterations[0]
        assert best is not None  # n_starts >= 1
        return best[1]

    def predict(
        self,
        X: Any,
        return_std: bool = False,
        return_cov: bool = False,
        include_noise: bool = False,
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Exact predictive mean (and standard deviation or covariance).

        :meth:`greedygp.SparseGPRegressor.predict` on this model's predictors;
        the spreads need ``keep_factor=True``.

        Parameters
        ----------
        X : array-like of shape (n_test, d)
        return_std : bool
        return_cov : bool
            At most one of ``return_std`` and ``return_cov``.
        include_noise : bool
            With ``return_std``: ``sqrt(latent + sn2)`` instead of the latent std;
            with ``return_cov``: ``sn2`` added to the diagonal.

        Returns
        -------
        mean : ndarray of shape (n_test,) or (n_test, k)
            With ``prior_mean(X)`` added.
        std : ndarray of the same shape, if ``return_std``
        cov : ndarray of shape (n_test, n_test) or (n_test, n_test, k), if ``return_cov``
        """
        if (return_std or return_cov) and not all(
            out.has_variance for out in getattr(self, "predictors_", [])
        ):
            raise ValueError(
                "return_std and return_cov need the Cholesky factors: fit with "
                "keep_factor=True (and save with include_variance=True)"
            )
        return super().predict(
            X, return_std=return_std, return_cov=return_cov, include_noise=include_noise
        )

    @property
    def alpha_(self) -> list[np.ndarray]:
        """``K^-1 y`` per output, shape (n,) each (standardized units)."""
        return [out.alpha for out in self.predictors_]

    def _negative_log_likelihood(
        self, output: int, hyperparameters: Hyperparameters, X: np.ndarray, y: np.ndarray
    ) -> tuple[float, np.ndarray]:
        # the exact NLL of all n training rows, O(n^3)
        return exact_nll_and_grad(hyperparameters, X, y)
