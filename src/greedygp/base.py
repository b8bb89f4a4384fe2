"""What every greedygp estimator shares: standardisation, prediction from
:class:`~greedygp.predictor.OutputPredictor` arrays, model files, validation.

Each fitted estimator holds ``x_mean_``, ``x_scale_`` and one ``OutputPredictor``
per output in ``predictors_``; :meth:`GPPredictorMixin.predict` uses only those,
so a model loaded from its file predicts exactly as the one that wrote it.
"""

from __future__ import annotations

import contextlib
import datetime
import inspect
import math
import os
import sys
import warnings
from collections.abc import Callable, Iterator
from numbers import Integral
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from sklearn.exceptions import ConvergenceWarning
from sklearn.utils import check_random_state
from sklearn.utils._param_validation import Hidden, StrOptions
from sklearn.utils.validation import check_is_fitted, validate_data

from . import _gpr
from ._inputs import refuse_masked
from ._optimize import STATUS_ABNORMAL, STATUS_CAP, OptimizerRecord
from ._version import __version__
from ._warnings import warn_at_caller
from .kernels import KERNELS, Hyperparameters
from .model_file import (
    PARAM_VALUES_KEY,
    PARAMS_NOT_STORED_KEY,
    ModelFileContents,
    ParameterNotStoredWarning,
    decode_parameter,
    encode_parameter,
    read_model,
    write_model,
)
from .predictor import OutputPredictor, predict, predictive_covariance

__all__ = [
    "COMMON_PARAMETER_CONSTRAINTS",
    "DEPRECATED",
    "GPPredictorMixin",
    "initial_hyperparameters",
    "load",
    "random_generator",
    "random_seed",
    "real_targets",
    "stack_outputs",
    "standardize_columns",
]

_REGISTRY: dict[str, type] = {}


def register(cls: type) -> type:
    """Class decorator: make ``cls`` loadable by :func:`load` under its name."""
    _REGISTRY[cls.__name__] = cls
    return cls


#: default of a renamed parameter's old name (scikit-learn's deprecation pattern)
DEPRECATED = "deprecated"


def _same_value(a: Any, b: Any) -> bool:
    """Whether two parameter values are equal (False where ``==`` is not a truth value)."""
    if a is b:
        return True
    try:
        return bool(a == b)
    except (TypeError, ValueError):  # arrays: == is elementwise
        return False


#: its ``_parameter_constraints`` entry, added to the new name's constraints
DEPRECATED_CONSTRAINT = Hidden(StrOptions({DEPRECATED}))
#: the ``_parameter_constraints`` every GP estimator shares (its own are added to them)
COMMON_PARAMETER_CONSTRAINTS: dict[str, Any] = {
    "lengthscale": "no_validation",  # checked with the data's scales
    "signal_var": "no_validation",
    "noise_var": "no_validation",
    "kernel": [StrOptions(set(KERNELS))],
    "random_state": ["random_state", np.random.Generator],
    "callback": [callable, None],
    "prior_mean": [callable, None],
    "verbose": ["verbose"],
}


def random_generator(random_state: Any) -> np.random.Generator:
    """A NumPy ``Generator`` from what scikit-learn accepts as ``random_state``, or a Generator.

    Parameters
    ----------
    random_state : None, int, numpy.random.RandomState or numpy.random.Generator
        ``None``: fresh OS entropy; an int: ``numpy.random.default_rng(int)`` (the
        same draws for the same seed); a ``RandomState`` is advanced by one draw,
        which seeds the generator (as scikit-learn consumes a passed instance); a
        ``Generator`` is used as it is.

    Returns
    -------
    numpy.random.Generator
    """
    if isinstance(random_state, np.random.Generator):
        return random_state
    if isinstance(random_state, np.random.RandomState):
        return np.random.default_rng(int(random_state.randint(np.iinfo(np.int32).max)))
    if random_state is None:
        return np.random.default_rng()
    if isinstance(random_state, Integral) and not isinstance(random_state, (bool, np.bool_)):
        return np.random.default_rng(int(random_state))
    raise ValueError(
        "random_state must be None, an int, a numpy.random.RandomState or a "
        f"numpy.random.Generator, got {random_state!r}"
    )


def random_seed(random_state: Any) -> int:
    """One seed in ``[0, 2^31 - 1)`` drawn from ``random_state`` (as :func:`random_generator`).

    An int, ``None`` or ``RandomState`` gives the seed
    ``check_random_state(random_state).randint(2**31 - 1)`` (scikit-learn's own
    draw); a ``Generator`` gives ``integers(2**31 - 1)``.
    """
    if isinstance(random_state, np.random.Generator):
        return int(random_state.integers(2**31 - 1))
    return int(check_random_state(random_state).randint(2**31 - 1))


# Relative spread (std / max|value|) at or below which a column is constant: a few
# units in the last place, i.e. differences that are round-off, not information.
CONSTANT_COLUMN_RTOL = 8.0 * np.finfo(np.float64).eps
# Largest magnitude an input may have: |x - mean| <= 2 max|x| must stay finite.
_MAX_INPUT_MAGNITUDE = np.finfo(np.float64).max / 2.0
# Target scales whose square (variances are reported in squared target units, and
# the C library multiplies by y_scale^2) stays a normal double with room for sf2.
TARGET_SCALE_RANGE = (1e-150, 1e150)


def real_targets(y: np.ndarray) -> np.ndarray:
    """``y`` as float64, refusing a dtype that is not real numbers (strings, complex).

    scikit-learn's ``validate_data(y_numeric=True)`` converts object arrays only, so a
    ``y`` of strings would otherwise fail later inside the arithmetic.
    """
    if y.dtype.kind not in "biuf":
        raise ValueError(f"y must hold real numbers, got dtype {y.dtype}")
    return y.astype(np.float64, copy=False)


def standardize_columns(
    A: np.ndarray, *, what: str = "X", scale_range: tuple[float, float] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Column means and scales, computed without overflow or underflow.

    Each column is divided by its largest magnitude ``c`` before the mean and
    standard deviation are taken, so values near 1e308 or 1e-300 standardise as
    well as values near 1. A column is constant when its standard deviation is at
    most :data:`CONSTANT_COLUMN_RTOL` times ``c`` (round-off relative to its own
    magnitude, whatever that magnitude is); its scale is then ``max(c, 1)``, so
    the standardised column stays at or below round-off size.

    Parameters
    ----------
    A : ndarray of shape (n, k)
        Finite values.
    what : str
        Name of the table in error messages ("X", "y").
    scale_range : (float, float) or None
        If given, every non-constant column's scale must lie in this closed range.

    Returns
    -------
    mean, scale : ndarray of shape (k,)
        ``(A - mean) / scale`` has zero mean and unit standard deviation per
        non-constant column.

    Raises
    ------
    ValueError
        A value is not finite, too large to standardise (above ~9e307), or a
        scale falls outside ``scale_range``; the message names the column.
    """
    A = np.asarray(A, dtype=np.float64)
    if A.ndim != 2:
        raise ValueError(f"{what} must be 2-D to standardise its columns, got shape {A.shape}")
    finite = np.all(np.isfinite(A), axis=0)
    magnitude = np.max(np.abs(A), axis=0) if A.shape[0] else np.zeros(A.shape[1])
    divisor = _checked_column_divisor(finite, magnitude, what)
    unit = A / divisor  # every entry in [-1, 1]
    return _column_mean_and_scale(
        unit.mean(axis=0), unit.std(axis=0), magnitude, divisor, what, scale_range
    )


def _checked_column_divisor(finite: np.ndarray, magnitude: np.ndarray, what: str) -> np.ndarray:
    """The first pass of :func:`standardize_columns`, from its column reductions.

    Parameters
    ----------
    finite : ndarray of bool, shape (k,)
        Whether every entry of each column is finite.
    magnitude : ndarray of shape (k,)
        Largest magnitude ``c`` of each column.
    what : str
        Name of the table in error messages.

    Returns
    -------
    divisor : ndarray of shape (k,)
        ``c``, or 1 for an all-zero column.
    """
    if not np.all(finite):
        column = int(np.flatnonzero(~finite)[0])
        raise ValueError(f"{what} column {column} contains NaN or infinity")
    too_large = np.flatnonzero(magnitude > _MAX_INPUT_MAGNITUDE)
    if too_large.size:
        j = int(too_large[0])
        raise ValueError(
            f"{what} column {j} has values up to {magnitude[j]:.3g}, too large to standardise "
            f"(the limit is {_MAX_INPUT_MAGNITUDE:.3g}); rescale it"
        )
    return np.where(magnitude > 0, magnitude, 1.0)


def _column_mean_and_scale(
    unit_mean: np.ndarray,
    unit_std: np.ndarray,
    magnitude: np.ndarray,
    divisor: np.ndarray,
    what: str,
    scale_range: tuple[float, float] | None,
) -> tuple[np.ndarray, np.ndarray]:
    """The second pass of :func:`standardize_columns`, from the moments of ``A / c``.

    Parameters
    ----------
    unit_mean, unit_std : ndarray of shape (k,)
        Mean and standard deviation of each column of ``A / divisor``.
    magnitude, divisor : ndarray of shape (k,)
        As returned by the first pass (:func:`_checked_column_divisor`).
    what : str
    scale_range : (float, float) or None

    Returns
    -------
    mean, scale : ndarray of shape (k,)
    """
    mean = unit_mean * divisor
    constant = unit_std <= CONSTANT_COLUMN_RTOL
    scale = np.where(constant, np.maximum(magnitude, 1.0), unit_std * divisor)
    if scale_range is not None:
        low, high = scale_range
        bad = np.flatnonzero(~constant & ((scale < low) | (scale > high)))
        if bad.size:
            j = int(bad[0])
            raise ValueError(
                f"{what} column {j} has standard deviation {scale[j]:.3g}, outside "
                f"[{low:.0e}, {high:.0e}] where its variance is representable; rescale it"
            )
    return mean, scale


# Standardised hyperparameters outside this range make x / ell or the kernel's
# squared distances overflow (or the variances vanish) long before EM's bounds.
STANDARDISED_HYPERPARAMETER_RANGE = (1e-150, 1e150)


def _check_positive_finite(
    name: str, values: np.ndarray, unit: str = "", limits: tuple[float, float] = (0.0, np.inf)
) -> None:
    """Raise ``ValueError`` naming ``name`` unless every entry is finite and in ``(low, high]``."""
    low, high = limits
    bad = ~(np.isfinite(values) & (values > low) & (values <= high))
    if np.any(bad):
        first = values[bad].ravel()[0]
        raise ValueError(f"{name} must be finite and positive{unit}, got {float(first)!r}")


def initial_hyperparameters(
    lengthscale: Any,
    signal_var: Any,
    noise_var: Any,
    x_scale: np.ndarray,
    y_scale: float,
    *,
    output: int = 0,
    n_outputs: int = 1,
    default_noise: float,
    kernel: str = "se",
) -> Hyperparameters:
    """Initial hyperparameters in standardised units from values in the caller's units.

    Parameters
    ----------
    lengthscale : None, float or array-like of shape (d,)
        In input units; ``None``: ``sqrt(d)`` input standard deviations.
    signal_var, noise_var : None, float or array-like of shape (n_outputs,)
        In squared target units, one for all outputs or one per output; ``None``:
        the target variance for ``sf2`` and ``default_noise`` times it for ``sn2``.
    x_scale : ndarray of shape (d,)
        Input standardisation scales.
    y_scale : float
        This output's target scale.
    output, n_outputs : int
        Which output, of how many (for per-output values).
    default_noise : float
        ``sn2`` in standardised units when ``noise_var`` is ``None``.
    kernel : str
        The covariance function, a key of :data:`greedygp.kernels.KERNELS`.
    """
    d = x_scale.shape[0]
    if lengthscale is None:
        ell = np.full(d, math.sqrt(d))
    else:
        try:
            ell = np.asarray(lengthscale, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(
                f"lengthscale must be a number or an array of {d}, got {lengthscale!r}"
            ) from None
        if ell.ndim > 1 or ell.size not in (1, d):
            raise ValueError(f"lengthscale must be a scalar or have {d} entries")
        _check_positive_finite("lengthscale", ell)
        with np.errstate(over="ignore", under="ignore"):
            ell = np.broadcast_to(ell, (d,)) / x_scale
        _check_positive_finite(
            "lengthscale",
            ell,
            " and within [1e-150, 1e150] after dividing by the input scales",
            STANDARDISED_HYPERPARAMETER_RANGE,
        )

    def per_output(name: str, value: Any) -> float | None:
        if value is None:
            return None
        try:
            values = np.asarray(value, dtype=np.float64).ravel()
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a number or one per output, got {value!r}") from None
        if np.ndim(value) == 0:
            values = values[:1]
        elif values.size != n_outputs:
            raise ValueError(
                f"{name} must be a scalar or have one entry per output ({n_outputs}), "
                f"got {values.size}"
            )
        _check_positive_finite(name, values)
        return float(values[0 if values.size == 1 else output])

    signal_var = per_output("signal_var", signal_var)
    noise_var = per_output("noise_var", noise_var)
    # divide twice: y_scale**2 alone can overflow or vanish where the ratio does not
    with np.errstate(over="ignore", under="ignore"):
        y_scale = np.float64(y_scale)
        sf2 = 1.0 if signal_var is None else float(signal_var / y_scale / y_scale)
        sn2 = default_noise if noise_var is None else float(noise_var / y_scale / y_scale)
    for name, value in (("signal_var", sf2), ("noise_var", sn2)):
        _check_positive_finite(
            name,
            np.asarray(value),
            " and within [1e-150, 1e150] after dividing by the target variance",
            STANDARDISED_HYPERPARAMETER_RANGE,
        )
    return Hyperparameters.from_values(ell, sf2, sn2, d, kernel)


def _column_names(table: Any) -> list[str] | None:
    """String column names of a DataFrame (``columns``) or Series (``name``), else None."""
    columns = getattr(table, "columns", None)
    if columns is not None:
        names = list(columns)
    elif getattr(table, "name", None) is not None and getattr(table, "ndim", 0) == 1:
        names = [table.name]
    else:
        return None
    return [str(n) for n in names] if all(isinstance(n, str) for n in names) else None


#: the integer fitted attributes of the optimiser's outcome (without the trailing "_"),
#: stored per output under these keys of the model file's metadata
_OPTIMIZER_COUNTS = ("optimizer_status", "n_failed_evaluations", "n_optimizer_runs",
                     "n_accepted_runs")

#: parameters a model file never stores: the checkpoint directory is the log of the
#: fit that wrote the file, not part of the model (a resumed fit equals an
#: uninterrupted one, so a refit without it computes the same model)
_PARAMS_NEVER_STORED = frozenset({"checkpoint"})
#: parameters :func:`load` does not warn about when the file lacks them: the
#: checkpoint (above) and the prior mean, which the file records as required
#: (``load(path, prior_mean=f)`` takes it again; predicting without it refuses)
_PARAMS_NOT_WARNED = frozenset({"checkpoint", "prior_mean"})
_JSON_SCALARS = (str, int, float, bool, type(None))


def _type_name(value: object) -> str:
    """``value``'s type for messages: ``function``, ``pathlib.PosixPath``, ..."""
    kind = type(value)
    return kind.__qualname__ if kind.__module__ == "builtins" else (
        f"{kind.__module__}.{kind.__qualname__}"
    )


def parameters_for_file(params: dict[str, Any]) -> tuple[dict, dict, dict]:
    """Split an estimator's parameters into the model file's three metadata keys.

    Parameters
    ----------
    params : dict
        ``get_params(deep=False)``.

    Returns
    -------
    plain : dict
        ``"params"``: the values JSON writes as numbers, strings, booleans and nulls
        (instances of those types, NumPy's float64 and string scalars included; the
        key that greedygp versions before ``"param_values"`` read).
    typed : dict
        ``"param_values"``: every value that ``plain`` does not hold exactly (another
        type, or a non-finite float), encoded by
        :func:`greedygp.model_file.encode_parameter`; it overrides ``plain`` on load.
    not_stored : dict
        ``"params_not_stored"``: name -> type name of the values that cannot be
        stored (callables, other objects) and of a ``checkpoint`` that is set
        (never stored).
    """
    plain: dict[str, Any] = {}
    typed: dict[str, Any] = {}
    not_stored: dict[str, str] = {}
    for name, value in params.items():
        if name in _PARAMS_NEVER_STORED:
            if value is not None:
                not_stored[name] = _type_name(value)
            continue
        if isinstance(value, _JSON_SCALARS) and not (
            isinstance(value, float) and not math.isfinite(value)
        ):
            plain[name] = value
            if type(value) in _JSON_SCALARS:
                continue  # exactly this type: JSON holds it as it is
        try:
            typed[name] = encode_parameter(value)
        except TypeError:
            if name not in plain:
                not_stored[name] = _type_name(value)
    return plain, typed, not_stored


def parameters_from_file(metadata: dict, known: dict[str, Any]) -> tuple[dict, dict]:
    """The parameters a model file's metadata holds, and those it names as not stored.

    Parameters
    ----------
    metadata : dict
        Validated metadata (:func:`greedygp.model_file.validate_metadata`).
    known : dict
        The estimator class's parameters (``cls().get_params()``): other names are
        ignored.

    Returns
    -------
    params : dict
        ``"params"`` overridden by the decoded ``"param_values"`` (a file written
        before those existed holds only the scalar parameters).
    not_stored : dict
        ``"params_not_stored"``: name -> type name of the value that was not stored.
    """
    params = {k: v for k, v in metadata.get("params", {}).items() if k in known}
    for name, encoded in metadata.get(PARAM_VALUES_KEY, {}).items():
        if name in known:
            params[name] = decode_parameter(encoded)
    not_stored = {
        k: str(v) for k, v in metadata.get(PARAMS_NOT_STORED_KEY, {}).items() if k in known
    }
    return params, not_stored


class GPPredictorMixin:
    """Prediction, scoring inputs and model files for the fitted GP estimators.

    Put it first in the bases (``class X(GPPredictorMixin, RegressorMixin,
    BaseEstimator)``) so its scikit-learn tags extend the regressor's.
    """

    # set by the estimator classes (parameters) and by fit / _restore
    predictors_: list[OutputPredictor]
    x_mean_: np.ndarray
    x_scale_: np.ndarray
    n_samples_: int
    prior_mean: Any
    lengthscale: Any
    signal_var: Any
    noise_var: Any
    _y_scale: np.ndarray
    _y_2d: bool
    _raw_nll: list[float]
    _prior_mean_required: bool
    _train_data: tuple[np.ndarray, np.ndarray] | None

    #: renamed parameters, old name -> new name (the old one works for one release)
    _renamed_params: ClassVar[dict[str, str]] = {}
    #: test rows per block in :meth:`predict`
    _predict_chunk_size: ClassVar[int] = 4096

    if TYPE_CHECKING:  # BaseEstimator's, which comes after this mixin in the bases

        def get_params(self, deep: bool = True) -> dict[str, Any]: ...

    def _resolve_renamed_params(self) -> None:
        """Warn about every renamed parameter set under its old name; remember its value.

        scikit-learn's pattern: the old name's default is ``"deprecated"``; set to
        anything else it takes effect with a ``FutureWarning``. Call at the start of
        ``fit``; :meth:`_param` then reads the value in effect.
        """
        in_effect: dict[str, Any] = {}
        defaults = {
            name: parameter.default
            for name, parameter in inspect.signature(type(self).__init__).parameters.items()
        }
        for old, new in self._renamed_params.items():
            value = getattr(self, old)
            if isinstance(value, str) and value == DEPRECATED:
                continue
            current = getattr(self, new)
            if not _same_value(current, defaults.get(new)):
                # the old name would silently override a value the caller chose
                raise ValueError(
                    f"{type(self).__name__}: both '{old}' (the old name) and '{new}' are "
                    f"set ({old}={value!r}, {new}={current!r}); pass {new} alone"
                )
            warnings.warn(
                f"{type(self).__name__}: '{old}' was renamed to '{new}' (greedygp "
                f"{__version__}) and will be removed in the next release; pass "
                f"{new}={value!r} instead",
                FutureWarning,
                stacklevel=4,  # the caller of fit (through scikit-learn's _fit_context)
            )
            in_effect[new] = value
        self._renamed_in_effect = in_effect

    def _param(self, name: str) -> Any:
        """The value in effect of parameter ``name``, its old name's if that was set."""
        in_effect = getattr(self, "_renamed_in_effect", {})
        return in_effect[name] if name in in_effect else getattr(self, name)

    def __sklearn_tags__(self):
        # y may be (n,) or (n, k): one independent model per output column
        tags = super().__sklearn_tags__()  # type: ignore[misc]  # RegressorMixin's
        tags.target_tags.multi_output = True
        tags.target_tags.single_output = True
        return tags

    def __sklearn_is_fitted__(self) -> bool:
        """Fitted when it holds its predictors (scikit-learn's ``check_is_fitted(model)``).

        Without it, scikit-learn counts any attribute ending in ``_``: after a ``fit``
        that raised (:meth:`_unfitted_on_error`), ``x_mean_`` and ``n_features_in_`` made
        ``check_is_fitted(model)`` accept a model that cannot predict.
        """
        return hasattr(self, "predictors_")

    @contextlib.contextmanager
    def _unfitted_on_error(self) -> Iterator[None]:
        """Around ``fit``'s work: if it raises (an interrupt included), the estimator is
        left unfitted before the exception goes on (a context manager, not a wrapper
        call, so the warnings' ``stacklevel`` still points at the caller of ``fit``).

        ``fit`` overwrites the standardisation and starts new per-output lists before
        the outputs are fitted: an interrupted or failed fit would otherwise leave a
        model that ``check_is_fitted`` accepts and that predicts the outputs that
        finished only, or the old outputs with the new standardisation. All fitted
        attributes go, not ``predictors_`` alone: an earlier fit's ``n_active_`` or
        ``hyperparameters_`` would describe a model that no longer predicts.
        """
        try:
            yield
        except BaseException:
            # every fitted attribute (scikit-learn's rule: a public name ending in "_"),
            # so that none of an earlier fit's (``n_active_``, ``hyperparameters_``...)
            # lingers beside an estimator that is no longer fitted
            for name in [k for k in vars(self) if k.endswith("_") and not k.startswith("_")]:
                delattr(self, name)
            raise

    def _check_target_names(self, y: Any) -> None:
        """Refuse targets ``y`` whose column names (a DataFrame's) or name (a Series')
        are not ``target_names_`` in the same order, as scikit-learn refuses ``X``
        with other feature names; targets without names, or a model fitted without
        them, pass.

        Raises
        ------
        ValueError
            Naming both lists.
        """
        fitted = getattr(self, "target_names_", None)
        names = _column_names(y)
        if fitted is None or names is None:
            return
        if [str(t) for t in fitted] != names:
            raise ValueError(
                f"y's column names {names} are not the targets this model was fitted on, "
                f"{[str(t) for t in fitted]} (same names, same order); reorder or rename "
                "the columns, or pass a plain array"
            )

    def _validate_fit_data(
        self, X: Any, y: Any, *, standardize: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """Validate, record column names and standardise ``X`` (n, d) and ``y`` (n,) or (n, k).

        ``feature_names_in_`` follows scikit-learn (set when ``X`` has string
        column names); ``target_names_`` is set likewise from ``y``'s column
        names (a DataFrame) or name (a Series). Both go into the model file.
        With ``standardize=False`` the means are 0 and the scales 1 (the values
        are still checked as for standardisation).
        """
        target_names = _column_names(y)
        refuse_masked(X=X, y=y)
        X, y = validate_data(
            self,
            X,
            y,
            multi_output=True,
            y_numeric=True,
            dtype=np.float64,
            # row-major whatever the caller's layout (a DataFrame or a MATLAB file is
            # column-major): the products round alike, so the same numbers give the
            # same model bit for bit (a Fortran-ordered X moved predictions by 6e-10)
            order="C",
            ensure_min_samples=1,
        )
        y = real_targets(y)
        self._y_2d = y.ndim == 2
        Y = y.reshape(y.shape[0], -1)
        # the GP models the residual of the prior mean (semi-parametric model)
        prior = self._prior_mean_at_fit(X, Y.shape[1])
        if prior is not None:
            Y = Y - prior
        if target_names is not None and len(target_names) == Y.shape[1]:
            self.target_names_ = np.asarray(target_names, dtype=object)
        elif hasattr(self, "target_names_"):
            del self.target_names_
        self.x_mean_, self.x_scale_ = standardize_columns(X, what="X")
        # per column, so each output's model is independent of the others bit for bit
        columns = [
            standardize_columns(
                np.ascontiguousarray(Y[:, [j]]), what="y", scale_range=TARGET_SCALE_RANGE
            )
            for j in range(Y.shape[1])
        ]
        y_mean = np.concatenate([mean for mean, _ in columns])
        y_scale = np.concatenate([scale for _, scale in columns])
        if not standardize:
            self.x_mean_, self.x_scale_ = np.zeros(X.shape[1]), np.ones(X.shape[1])
            y_mean, y_scale = np.zeros(Y.shape[1]), np.ones(Y.shape[1])
        self._y_mean, self._y_scale = y_mean, y_scale
        return (X - self.x_mean_) / self.x_scale_, (Y - y_mean) / y_scale

    def predict(
        self,
        X: Any,
        return_std: bool = False,
        return_cov: bool = False,
        include_noise: bool = False,
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Predictive mean (eq. 6) and optionally its standard deviation or covariance.

        As scikit-learn's ``GaussianProcessRegressor.predict``, except that the
        standard deviation and covariance are those of the latent function unless
        ``include_noise=True`` (scikit-learn's include the noise only if the kernel
        has a ``WhiteKernel``).

        Parameters
        ----------
        X : array-like of shape (n_test, d)
        return_std : bool
            Also return the predictive standard deviation.
        return_cov : bool
            Also return the joint predictive covariance of the test points
            (``O(n_test^2)`` memory); at most one of ``return_std`` and
            ``return_cov`` may be set.
        include_noise : bool
            The standard deviation or covariance of noisy observations (latent
            variance + ``sn2``) instead of the latent function's.

        Returns
        -------
        mean : ndarray of shape (n_test,) or (n_test, k)
            In the units of the training targets, with ``prior_mean(X)`` added.
        std : ndarray of the same shape, if ``return_std``
        cov : ndarray of shape (n_test, n_test) or (n_test, n_test, k), if ``return_cov``
            scikit-learn's layout for several outputs.
        """
        if return_std and return_cov:
            raise ValueError("at most one of return_std and return_cov can be requested")
        check_is_fitted(self, "predictors_")
        if "dask" in sys.modules:
            from . import distributed

            if distributed.is_dask_collection(X):  # lazily, chunk by chunk
                return distributed.predict_on_blocks(
                    self,
                    X,
                    return_std=return_std,
                    return_cov=return_cov,
                    include_noise=include_noise,
                )
        refuse_masked(X=X)
        X = validate_data(self, X, reset=False, dtype=np.float64, order="C")
        Z = (X - self.x_mean_) / self.x_scale_
        prior = self._prior_mean_at_prediction(X)
        means, spreads = [], []
        for j, out in enumerate(self.predictors_):
            mean, var = predict(
                out, Z, return_var=return_std, chunk_size=self._predict_chunk_size_in_use()
            )
            means.append(out.y_mean + out.y_scale * mean + (0.0 if prior is None else prior[:, j]))
            if return_std:
                assert var is not None  # predict returns it when asked to
                if include_noise:
                    var = var + out.hyperparameters.noise_var
                spreads.append(out.y_scale * np.sqrt(var))
            elif return_cov:
                cov = predictive_covariance(out, Z, include_noise=include_noise)
                spreads.append(out.y_scale**2 * cov)
        if not self._y_2d:
            return (means[0], spreads[0]) if spreads else means[0]
        mean_2d = np.column_stack(means)
        if return_std:
            return mean_2d, np.column_stack(spreads)
        if return_cov:
            return mean_2d, np.stack(spreads, axis=-1)
        return mean_2d

    def sample_y(
        self, X: Any, n_samples: int = 1, random_state: Any = 0, *, include_noise: bool = False
    ) -> np.ndarray:
        """Draw functions from the predictive distribution at ``X``.

        As scikit-learn's ``GaussianProcessRegressor.sample_y``: joint draws from
        ``N(mean, cov)`` of :meth:`predict` with ``return_cov=True``, independent
        across outputs.

        Parameters
        ----------
        X : array-like of shape (n_test, d)
        n_samples : int
            Draws per output.
        random_state : int, RandomState instance, Generator or None, default=0
            scikit-learn's default of 0 makes repeated calls return the same draws;
            an int, a ``RandomState`` or ``None`` draws as scikit-learn does, a
            ``numpy.random.Generator`` draws from (and advances) that generator.
        include_noise : bool
            Draw noisy observations instead of latent function values.

        Returns
        -------
        samples : ndarray of shape (n_test, n_samples) or (n_test, k, n_samples)
        """
        return _gpr.sample_y(self.predict, X, n_samples, random_state, include_noise)

    def _predict_chunk_size_in_use(self) -> int:
        return self._predict_chunk_size

    def _initial_hyperparameters(
        self, output: int, n_outputs: int, *, default_noise: float
    ) -> Hyperparameters:
        """:func:`initial_hyperparameters` of output ``output`` from this estimator's
        ``lengthscale``, ``signal_var``, ``noise_var`` and ``kernel`` (after
        :meth:`_validate_fit_data`, which sets the scales)."""
        return initial_hyperparameters(
            self.lengthscale,
            self.signal_var,
            self.noise_var,
            self.x_scale_,
            float(self._y_scale[output]),
            output=output,
            n_outputs=n_outputs,
            default_noise=default_noise,
            kernel=getattr(self, "kernel", "se"),
        )

    @property
    def hyperparameters_(self) -> list[dict]:
        """Per output: ``lengthscale`` [d] (input units), ``signal_var``, ``noise_var``.

        The fitted hyperparameters in the caller's units (the variances in squared
        target units), converted from each output's standardised ones.
        """
        check_is_fitted(self, "predictors_")
        return [
            {
                "lengthscale": out.hyperparameters.lengthscale * self.x_scale_,
                "signal_var": out.hyperparameters.signal_var * out.y_scale**2,
                "noise_var": out.hyperparameters.noise_var * out.y_scale**2,
            }
            for out in self.predictors_
        ]

    # ------------------------------------------------------- marginal likelihood
    def log_marginal_likelihood(
        self, theta: Any = None, eval_gradient: bool = False
    ) -> float | np.ndarray | tuple[float | np.ndarray, np.ndarray]:
        """Log marginal likelihood of the training targets, scikit-learn's meaning.

        ``theta`` holds log hyperparameters in the caller's units,
        ``[log lengthscale (d), log signal_var, log noise_var]`` (the logarithms of
        :attr:`hyperparameters_`'s entries, see :attr:`theta_`); the model's
        structure (the active set, or FITC's pseudo-inputs) stays as fitted. Unlike
        scikit-learn with ``normalize_y=True``, the value is the density of ``y``
        in the caller's units: it includes the Jacobian ``-n log y_scale`` of the
        target standardisation, so values of models fitted to rescaled targets
        compare correctly. Each output is its own model: with k outputs the result
        has one entry per output (scikit-learn sums them).

        Parameters
        ----------
        theta : array-like of shape (d + 2,) or (k, d + 2), default=None
            ``None``: the value at the fitted hyperparameters,
            :attr:`log_marginal_likelihood_value_` (NaN after ``partial_fit``, whose
            update does not keep what the likelihood needs). Other values need the training
            data, which a model does not have once loaded from a file, joined by
            ``stack_outputs``, fitted on dask arrays or updated by ``partial_fit``.
        eval_gradient : bool
            Also return the gradient with respect to ``theta`` (only with a
            ``theta``, as in scikit-learn).

        Returns
        -------
        log_likelihood : float or ndarray of shape (k,)
        log_likelihood_gradient : ndarray of shape (d + 2,) or (k, d + 2)
            Only if ``eval_gradient``.
        """
        check_is_fitted(self, "predictors_")
        if theta is None:
            if eval_gradient:
                raise ValueError("the gradient can only be evaluated for a given theta")
            return self.log_marginal_likelihood_value_
        data = getattr(self, "_train_data", None)
        if data is None:
            raise ValueError(
                "log_marginal_likelihood(theta) needs the training data, which this model "
                "does not keep (it was loaded from a file, joined by stack_outputs, fitted "
                "on dask arrays or updated by partial_fit); theta=None gives the value at "
                "the fitted hyperparameters"
            )
        X_std, Y_std = data

        def nll(output: int, hyperparameters: Hyperparameters) -> tuple[float, np.ndarray]:
            # theta moves the values; the kernel stays the fitted one
            fitted = self.predictors_[output].hyperparameters
            return self._negative_log_likelihood(
                output,
                fitted.with_vector(hyperparameters.to_vector()),
                X_std,
                np.ascontiguousarray(Y_std[:, output]),
            )

        return _gpr.log_marginal_likelihood_at(
            theta,
            eval_gradient,
            x_scale=self.x_scale_,
            y_scales=[out.y_scale for out in self.predictors_],
            n_samples=X_std.shape[0],
            y_2d=self._y_2d,
            negative_log_likelihood=nll,
        )

    def _negative_log_likelihood(
        self, output: int, hyperparameters: Hyperparameters, X: np.ndarray, y: np.ndarray
    ) -> tuple[float, np.ndarray]:
        """The model's NLL of standardised targets and its gradient in ``theta_std``."""
        raise NotImplementedError(f"{type(self).__name__} has no likelihood at other theta")

    def _fitted_negative_log_likelihoods(self) -> list[float]:
        """Per output, the NLL (standardised units) at the fitted state."""
        return list(self._raw_nll)

    @property
    def log_marginal_likelihood_value_(self) -> float | np.ndarray:
        """Log marginal likelihood at the fitted state, in the caller's units.

        ``-NLL_std - n log y_scale`` per output: a float for 1-D targets, else an
        array of shape (k,).
        """
        check_is_fitted(self, "predictors_")
        values = np.array(
            [
                -nll - self.n_samples_ * math.log(out.y_scale)
                for nll, out in zip(
                    self._fitted_negative_log_likelihoods(), self.predictors_, strict=True
                )
            ]
        )
        return values if self._y_2d else float(values[0])

    @property
    def theta_(self) -> np.ndarray:
        """Fitted ``[log lengthscale, log signal_var, log noise_var]``, caller's units.

        Shape (d + 2,), or (k, d + 2) for 2-D targets: the point at which
        ``log_marginal_likelihood(theta_)`` equals :attr:`log_marginal_likelihood_value_`.
        """
        check_is_fitted(self, "predictors_")
        rows = np.array(
            [
                _gpr.theta_from_standardised(out.hyperparameters, self.x_scale_, out.y_scale)
                for out in self.predictors_
            ]
        )
        return rows if self._y_2d else rows[0]

    # ---------------------------------------------------------------- prior mean
    def _prior_mean_at_fit(self, X: np.ndarray, n_outputs: int) -> np.ndarray | None:
        """``prior_mean(X)`` [n, k] for the targets' residual, or None; records the flag."""
        prior_mean = getattr(self, "prior_mean", None)
        _gpr.check_prior_mean(prior_mean)
        self._prior_mean_required = prior_mean is not None
        if prior_mean is None:
            return None
        return _gpr.evaluate_prior_mean(prior_mean, X, n_outputs)

    def _prior_mean_at_prediction(self, X: np.ndarray) -> np.ndarray | None:
        """``prior_mean(X)`` [n_test, k] to add to the GP's mean, or None."""
        prior_mean = getattr(self, "prior_mean", None)
        required = bool(getattr(self, "_prior_mean_required", False))
        if required and prior_mean is None:
            raise ValueError(
                "this model was fitted with a prior mean: pass the same function, "
                "greedygp.load(path, prior_mean=f) or model.set_params(prior_mean=f)"
            )
        if not required and prior_mean is not None:
            raise ValueError(
                "prior_mean was set after fitting a model that has none; fit again with it, "
                "or set prior_mean=None"
            )
        if prior_mean is None:
            return None
        _gpr.check_prior_mean(prior_mean)
        return _gpr.evaluate_prior_mean(prior_mean, X, len(self.predictors_))

    # ------------------------------------------------------------------ optimiser outcome
    def _record_optimizer_outcome(
        self,
        records: list[OptimizerRecord],
        warn_for: Callable[[OptimizerRecord], bool],
        advice: str,
    ) -> None:
        """Set the optimiser's fitted attributes from one record per output; warn for some.

        ``optimizer_status_``, ``optimizer_message_``, ``n_failed_evaluations_``,
        ``n_optimizer_runs_`` and ``n_accepted_runs_`` (the estimators' docstrings).
        The outputs whose record ``warn_for`` picks, and those whose runs all kept
        their start after an abnormal end or a failed evaluation (every estimator:
        SciPy reports convergence when each trial point failed), are named in one
        ``ConvergenceWarning`` at the user's call of ``fit``, followed by ``advice``.
        """
        self._set_optimizer_attributes(records)
        # a fit's record: known for every output (a loaded old file's may not be)
        self._optimizer_recorded = [True] * len(records)
        lines = []
        for j, r in enumerate(records):
            stuck = r.n_runs > 0 and r.n_accepted == 0 and (
                r.status == STATUS_ABNORMAL or r.n_failed > 0
            )
            if not (stuck or warn_for(r)):
                continue
            endings = {0: "reported convergence", STATUS_CAP: "stopped at its iteration cap",
                       STATUS_ABNORMAL: "ended abnormally"}
            how = endings.get(r.status, f"ended with status {r.status}")
            line = f"output {j}: L-BFGS-B {how} ({r.message})"
            if r.n_failed:
                line += f", {r.n_failed} failed evaluation{'s' if r.n_failed > 1 else ''}"
            if r.n_accepted == 0:
                line += ", and no run lowered the NLL below its start: the start was kept"
            lines.append(line)
        if lines:
            warn_at_caller(
                f"{type(self).__name__}: the hyperparameter optimisation may not have "
                f"converged: {'; '.join(lines)}. {advice} (see optimizer_status_, "
                "optimizer_message_, n_failed_evaluations_ and n_accepted_runs_)",
                ConvergenceWarning,
            )

    def _set_optimizer_attributes(self, records: list[OptimizerRecord]) -> None:
        """The optimiser's five fitted attributes from one record per output (no warning).

        Each attribute is a new object, so a reader on another thread sees the old
        values or the new ones.
        """
        self.optimizer_status_ = np.array([r.status for r in records], dtype=int)
        self.optimizer_message_ = [r.message for r in records]
        self.n_failed_evaluations_ = np.array([r.n_failed for r in records], dtype=int)
        self.n_optimizer_runs_ = np.array([r.n_runs for r in records], dtype=int)
        self.n_accepted_runs_ = np.array([r.n_accepted for r in records], dtype=int)

    def _optimizer_records_from_attributes(self, n_outputs: int) -> list[OptimizerRecord]:
        """The optimiser's fitted attributes as one record per output.

        A model without them (or with another number of outputs) gives records of no
        run, as a model file written before they were recorded loads.
        """
        messages = getattr(self, "optimizer_message_", None)
        if messages is None or len(messages) != n_outputs:
            return [OptimizerRecord() for _ in range(n_outputs)]
        return [
            OptimizerRecord(
                status=int(self.optimizer_status_[j]),
                message=str(messages[j]),
                n_runs=int(self.n_optimizer_runs_[j]),
                n_accepted=int(self.n_accepted_runs_[j]),
                n_failed=int(self.n_failed_evaluations_[j]),
            )
            for j in range(n_outputs)
        ]

    # ------------------------------------------------------------------ files
    def _metadata(self) -> dict:
        params, typed, not_stored = parameters_for_file(self.get_params(deep=False))
        return {
            "library": "greedygp",
            "library_version": __version__,
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(),
            "estimator": type(self).__name__,
            "params": params,
            PARAM_VALUES_KEY: typed,
            PARAMS_NOT_STORED_KEY: not_stored,
            "n_samples": int(getattr(self, "n_samples_", 0)),
            "y_2d": bool(self._y_2d),
            "feature_names": [str(f) for f in getattr(self, "feature_names_in_", [])],
            "target_names": [str(t) for t in getattr(self, "target_names_", [])],
            "outputs": self._output_metadata(),
            # the file predicts only the residual: whoever loads it adds prior_mean(X)
            _gpr.PRIOR_MEAN_REQUIRED_KEY: bool(getattr(self, "_prior_mean_required", False)),
            _gpr.PRIOR_MEAN_NAME_KEY: (
                _gpr.prior_mean_name(self.prior_mean)
                if getattr(self, "prior_mean", None) is not None
                else None
            ),
        }

    def _output_metadata(self) -> list[dict]:
        """Per output, the fit's record every estimator keeps (model file ``outputs``).

        ``nll_trace`` (``nll_trace_``), ``negative_log_likelihood`` (standardised
        units, at the fitted state), ``fit_time`` (``fit_time_``), ``n_iter``
        (``n_iter_``) and the optimiser's outcome (``optimizer_status``,
        ``optimizer_message``, ``n_failed_evaluations``, ``n_optimizer_runs``,
        ``n_accepted_runs``: the attributes of those names); a value that is not
        known is ``null``, as is the whole outcome of an output loaded from a file
        that did not record it (not "no run"). Estimators add their own keys (the
        DTC's ``active_set``) to these dicts.
        """
        k = len(self.predictors_)
        traces = getattr(self, "nll_trace_", None) or [[] for _ in range(k)]
        times = getattr(self, "fit_time_", None) or [math.nan] * k
        iterations = getattr(self, "n_iter_", None)
        iterations = [None] * k if iterations is None else [int(i) for i in iterations]

        def known(value: float) -> float | None:
            return None if math.isnan(value) else float(value)

        outcome: list[dict] = [{} for _ in range(k)]
        messages = getattr(self, "optimizer_message_", None)
        recorded = getattr(self, "_optimizer_recorded", None)
        if recorded is None or len(recorded) != k:
            recorded = [True] * k
        if messages is not None and len(messages) == k:
            for j in range(k):
                if not recorded[j]:
                    # loaded from a file without the record: still not recorded
                    outcome[j] = dict.fromkeys(("optimizer_message", *_OPTIMIZER_COUNTS))
                    continue
                outcome[j] = {"optimizer_message": str(messages[j])}
                for key in _OPTIMIZER_COUNTS:
                    outcome[j][key] = int(getattr(self, key + "_")[j])
        return [
            {
                "nll_trace": [float(v) for v in trace],
                "negative_log_likelihood": known(nll),
                "fit_time": known(seconds),
                "n_iter": n_iter,
                **extra,
            }
            for trace, nll, seconds, n_iter, extra in zip(
                traces, self._fitted_negative_log_likelihoods(), times, iterations, outcome,
                strict=True,
            )
        ]

    def save(self, path: str | os.PathLike, *, include_variance: bool = True) -> None:
        """Write the fitted model to ``path`` (format: ``docs/model-format.md``).

        Parameters
        ----------
        path : str or path-like
        include_variance : bool
            Store the Cholesky factors needed by ``predict(return_std=True)``;
            without them the file holds only what the mean needs (O(md) per output).
        """
        check_is_fitted(self, "predictors_")
        outputs = self.predictors_
        if not include_variance:
            outputs = [o.mean_only() for o in outputs]
        write_model(path, ModelFileContents(self.x_mean_, self.x_scale_, outputs, self._metadata()))

    def _restore(self, contents: ModelFileContents) -> None:
        """Set the fitted attributes from a model file (override to add more)."""
        meta = contents.metadata
        self.x_mean_, self.x_scale_ = contents.x_mean, contents.x_scale
        self.predictors_ = contents.outputs
        self.n_features_in_ = contents.n_features
        # the prediction's shape follows the numeric sections: k > 1 outputs are
        # always columns; only a single output may be 1-D or (n, 1)
        self._y_2d = len(contents.outputs) > 1 or meta.get("y_2d", False) is True
        names_in_file = (("feature_names_in_", "feature_names"), ("target_names_", "target_names"))
        for attribute, key in names_in_file:
            names = meta.get(key) or []
            if names:
                setattr(self, attribute, np.asarray(names, dtype=object))
            elif hasattr(self, attribute):
                delattr(self, attribute)
        self.n_samples_ = int(meta.get("n_samples", 0))
        self._prior_mean_required = meta.get(_gpr.PRIOR_MEAN_REQUIRED_KEY, False) is True
        self.n_active_ = np.array([out.n_active for out in contents.outputs], dtype=int)
        # the fit's record (_output_metadata); a file without it gives NaN and 0
        outputs = meta.get("outputs") or [{} for _ in contents.outputs]

        def number(value: Any) -> float:
            return math.nan if value is None else float(value)

        self.nll_trace_ = [list(o.get("nll_trace", [])) for o in outputs]
        self._raw_nll = [number(o.get("negative_log_likelihood")) for o in outputs]
        self.fit_time_ = [number(o.get("fit_time")) for o in outputs]
        self.n_iter_ = np.array([int(o.get("n_iter") or 0) for o in outputs], dtype=int)
        # the optimiser's outcome; a file written before it was recorded: -1, "" and 0s,
        # and not recorded (_output_metadata writes it so again, not as "no run")
        self._optimizer_recorded = [
            all(o.get(key) is not None for key in _OPTIMIZER_COUNTS) for o in outputs
        ]
        self.optimizer_message_ = [str(o.get("optimizer_message") or "") for o in outputs]
        for key in _OPTIMIZER_COUNTS:
            default = -1 if key == "optimizer_status" else 0
            values = [o.get(key) for o in outputs]
            setattr(self, key + "_", np.array(
                [default if v is None else int(v) for v in values], dtype=int))
        self._train_data = None  # a file holds the model, not the training rows


def stack_outputs(models: list) -> GPPredictorMixin:
    """One multi-output model from fitted models of the same inputs.

    Outputs are independent in every greedygp estimator, so models fitted one
    output at a time (in separate processes, or with a checkpoint after each) can
    be joined into the single model file a controller loads. The models must be
    of one class and standardise the inputs identically (same ``X`` at fit time):
    ``x_mean_`` and ``x_scale_`` are compared exactly.

    Parameters
    ----------
    models : list of fitted estimators, length >= 1
        Each with one or more outputs; the result has their outputs in order.

    Returns
    -------
    estimator
        A new fitted estimator of the models' class (parameters of the first),
        predicting ``(n_test, k_total)``, with the per-output fit metadata kept.

    Raises
    ------
    ValueError
        No models, mixed classes or kernels, or a different input standardisation.

    Examples
    --------
    Fit two torques one at a time (e.g. with a checkpoint after each), then join
    them into the one model file a controller loads:

    >>> import numpy as np
    >>> from greedygp import SparseGPRegressor, stack_outputs
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-3, 3, size=(200, 3))
    >>> Y = np.column_stack([np.sin(X[:, 0]), np.cos(X[:, 1]) * X[:, 2]])
    >>> Y += 0.1 * rng.standard_normal(Y.shape)
    >>> parts = [SparseGPRegressor(n_active=30, n_em_iter=2).fit(X, Y[:, j]) for j in range(2)]
    >>> both = stack_outputs(parts)
    >>> both.predict(X[:4]).shape
    (4, 2)
    >>> bool(np.allclose(both.predict(X[:4])[:, 1], parts[1].predict(X[:4])))
    True
    """
    models = list(models)
    if not models:
        raise ValueError("stack_outputs needs at least one fitted model")
    first = models[0]
    for model in models:
        check_is_fitted(model, "predictors_")
        if type(model) is not type(first):
            raise ValueError(
                f"cannot stack {type(model).__name__} with {type(first).__name__}"
            )
        if not (
            np.array_equal(model.x_mean_, first.x_mean_)
            and np.array_equal(model.x_scale_, first.x_scale_)
        ):
            raise ValueError(
                "models standardise their inputs differently: they were not fitted on the same X"
            )
    kernels = sorted({o.hyperparameters.kernel_name for model in models for o in model.predictors_})
    if len(kernels) > 1:
        # the model file (and the C predictor) hold one kernel for all outputs
        raise ValueError(
            f"cannot stack models of different kernels ({', '.join(kernels)}): a model "
            "file holds one kernel for all outputs"
        )
    metadata = first._metadata()
    metadata["y_2d"] = True
    metadata["outputs"] = [o for model in models for o in model._output_metadata()]
    target_names = [list(getattr(model, "target_names_", [])) for model in models]
    joined = [str(t) for names in target_names for t in names]
    # names only when every model has them and they stay distinct
    metadata["target_names"] = (
        joined if all(target_names) and len(set(joined)) == len(joined) else []
    )
    outputs = [o for model in models for o in model.predictors_]
    stacked = type(first)(**first.get_params())
    stacked._restore(ModelFileContents(first.x_mean_, first.x_scale_, outputs, metadata))
    # each model's prior mean covers its own outputs (None: zero)
    priors = [getattr(model, "prior_mean", None) for model in models]
    if any(f is not None for f in priors):
        stacked.prior_mean = _gpr.StackedPriorMean(
            [(f, len(model.predictors_)) for f, model in zip(priors, models, strict=True)]
        )
        stacked._prior_mean_required = True
    return stacked


def load(path: str | os.PathLike, *, prior_mean: Any = None):
    """Load a model file written by ``save()``; returns a fitted estimator.

    The estimator gets the constructor parameters of the one that saved the file,
    exactly: scalars, NumPy scalars and arrays (dtype and shape), lists, tuples and
    a ``RandomState`` or ``Generator`` (its state at the time of ``save``), so
    ``sklearn.base.clone(greedygp.load(path)).fit(X, y)`` computes what refitting a
    clone of the saved estimator does. Not stored, and left at their defaults:
    ``checkpoint`` (the directory belongs to the fit that wrote the file; a refit
    without it computes the same model), ``prior_mean`` (pass it here) and any value
    no file can hold (a ``callback``, another callable or object), about which a
    :class:`~greedygp.model_file.ParameterNotStoredWarning` names the parameters. A
    file written before greedygp stored the non-scalar parameters holds only the
    scalars (numbers, strings, booleans, None); the others get their defaults,
    without a warning (the file does not say which were set).

    Parameters
    ----------
    path : str or path-like
    prior_mean : callable or None
        The prior mean the model was fitted with, if its file says one is required
        (a function cannot be stored in the file). Without it, such a model refuses
        to predict instead of returning the residual alone.

    Returns
    -------
    estimator
        Fitted, of the class that wrote the file.

    Raises
    ------
    greedygp.model_file.ModelFileError
        If the file is missing, truncated, corrupted, of another version, or
        its metadata does not fit the schema.

    Warns
    -----
    UserWarning
        If the metadata names an estimator this greedygp does not know; the
        model is then loaded as a ``SparseGPRegressor``, which predicts exactly
        what the file's numeric sections define.
    greedygp.model_file.ParameterNotStoredWarning
        If the file names parameters it could not hold (above).

    Examples
    --------
    >>> import numpy as np
    >>> import greedygp
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-3, 3, size=(200, 2))
    >>> y = np.sin(X[:, 0]) + 0.1 * X[:, 1] + 0.1 * rng.standard_normal(200)
    >>> model = greedygp.SparseGPRegressor(n_active=20, n_em_iter=2).fit(X, y)
    >>> model.save("model.ggp")
    >>> same = greedygp.load("model.ggp")
    >>> bool(np.array_equal(same.predict(X[:5]), model.predict(X[:5])))
    True

    The parameters come back exactly, arrays included, so a clone refits the same:

    >>> from sklearn.base import clone
    >>> ard = greedygp.SparseGPRegressor(n_active=20, n_em_iter=2, blas_threads=1,
    ...                                  lengthscale=np.array([1.0, 3.0]), random_state=0)
    >>> ard.fit(X, y).save("ard.ggp")
    >>> back = greedygp.load("ard.ggp")
    >>> back.get_params()["lengthscale"]
    array([1., 3.])
    >>> again = clone(back).fit(X, y).predict(X[:5])
    >>> bool(np.array_equal(again, clone(ard).fit(X, y).predict(X[:5])))
    True

    A model fitted with a prior mean needs it again (the file records that):

    >>> trend = lambda A: 0.1 * A[:, 1]
    >>> semi = greedygp.SparseGPRegressor(n_active=20, n_em_iter=2, prior_mean=trend)
    >>> semi.fit(X, y).save("semi.ggp")
    >>> loaded = greedygp.load("semi.ggp", prior_mean=trend)
    >>> bool(np.allclose(loaded.predict(X[:5]), semi.predict(X[:5])))
    True
    """
    contents = read_model(path)
    # importing greedygp (the parent package) has registered every estimator
    name = contents.metadata.get("estimator", "SparseGPRegressor")
    cls = _REGISTRY.get(name)
    if cls is None:
        # prediction reads only the numeric sections, which every estimator shares
        warnings.warn(
            f"{path}: metadata names an unknown estimator {name!r}; loading it as a "
            "SparseGPRegressor (predictions are the file's, refitting uses default parameters)",
            stacklevel=2,
        )
        cls = _REGISTRY["SparseGPRegressor"]
    params, not_stored = parameters_from_file(contents.metadata, cls().get_params())
    model = cls(**params)
    model._restore(contents)
    if prior_mean is not None:
        _gpr.check_prior_mean(prior_mean)
        if not model._prior_mean_required:
            raise ValueError(f"{path}: this model was fitted without a prior mean")
        model.prior_mean = prior_mean
    lost = {k: v for k, v in not_stored.items() if k not in _PARAMS_NOT_WARNED}
    if lost:
        described = ", ".join(f"{k} (a {v})" for k, v in lost.items())
        warnings.warn(
            f"{path}: the {name} that wrote this file had parameters that a model file "
            f"cannot hold, set to their defaults here: {described}; set them again "
            "(set_params) before refitting",
            ParameterNotStoredWarning,
            stacklevel=2,
        )
    return model
