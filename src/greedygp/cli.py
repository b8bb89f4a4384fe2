"""The ``greedygp`` command line: ``fit``, ``predict``, ``info`` and ``demo``.

This is the only layer that prints or touches data files; progress from the
library arrives through the estimator's ``callback`` and is drawn with tqdm.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from ._gpr import FitProgressBar
from .base import load
from .criteria import CRITERIA
from .datasets import DatasetNotFoundError, nmse, read_table
from .em import Progress
from .estimator import SparseGPRegressor
from .model_file import (
    FORMAT_VERSION,
    PARAM_VALUES_KEY,
    PARAMS_NOT_STORED_KEY,
    SHARED_FORMAT_VERSION,
    ModelFileError,
    decode_parameter,
    is_model_file,
    read_model,
    write_atomically,
)

__all__ = ["main", "read_table", "select_columns"]


class CLIError(Exception):
    """A user-facing error: printed as ``greedygp: error: ...``, exit status 2."""


def _int_at_least(low: int, high: int | None = None) -> Callable[[str], int]:
    """An argparse ``type``: an integer of at least ``low`` (and at most ``high``).

    Values out of range are refused by the parser, with the option's name, before
    any data are read (the estimator's own check named its parameter instead, e.g.
    "The 'batch_size' parameter of SparseGPRegressor", after reading the file).
    """

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be at least {low}, got {value}")
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"must be at most {high}, got {value}")
        return value

    return parse


#: the seeds numpy's RandomState (scikit-learn's random_state) takes
_MAX_SEED = 2**32 - 1


# Options whose values may start with "-" ("-1", "-2:"), which argparse would
# otherwise take for an option.
_COLUMN_OPTIONS = ("--targets", "--inputs")


# ----------------------------------------------------------------------- data
def select_columns(table: np.ndarray, spec: str, names: list[str] | None, what: str) -> np.ndarray:
    """Columns of ``table`` chosen by ``spec``: ``"0:21"``, ``"-7:"``, ``"3,5,9"`` or names.

    Parameters
    ----------
    table : ndarray of shape (n, k)
    spec : str
    names : list of str or None
    what : str
        "inputs" or "targets", for messages.

    Returns
    -------
    ndarray of int, the column indices
    """
    k = table.shape[1]
    chosen: list[int] = []
    for part in (p.strip() for p in spec.split(",") if p.strip()):
        if names is not None and part in names:  # a header name wins, even "a:b" or "-1"
            if names.count(part) > 1:
                raise CLIError(f"--{what}: the header has more than one column named {part!r}")
            chosen.append(names.index(part))
        elif ":" in part:
            bounds = part.split(":")
            try:
                if len(bounds) > 3:
                    raise ValueError
                values = [int(b) if b.strip() else None for b in bounds]
                if len(values) == 3 and values[2] == 0:
                    raise ValueError
            except ValueError:
                raise CLIError(
                    f"--{what}: {part!r} is not a slice like 0:21, -7: or 0:21:2"
                ) from None
            chosen.extend(range(k)[slice(*values)])
        else:
            try:
                index = int(part)
            except ValueError:
                raise CLIError(f"--{what}: no column named {part!r}") from None
            if not -k <= index < k:
                raise CLIError(f"--{what}: column {index} out of range (table has {k})")
            chosen.append(index % k)
    if not chosen:
        raise CLIError(f"--{what} {spec!r} selects no column")
    return np.asarray(chosen)


def _check_finite(table: np.ndarray, columns: np.ndarray | None, data: str, what: str) -> None:
    """A ``CLIError`` naming the first NaN or infinite cell of the chosen columns.

    Parameters
    ----------
    table : ndarray of shape (n, k)
        The table as read (or the chosen columns alone when ``columns`` is None).
    columns : ndarray of int or None
        Indices of the chosen columns in ``table``.
    data : str
        The file, for the message.
    what : {"input", "target"}
    """
    chosen = table if columns is None else table[:, columns]
    bad = ~np.isfinite(chosen)
    if bad.any():
        row, col = (int(i) for i in np.argwhere(bad)[0])
        column = col if columns is None else int(columns[col])
        where = f"column {column}" if columns is not None else f"{what} column {column}"
        raise CLIError(
            f"{data}: {int(bad.sum())} NaN or infinite {what} value(s), the first in data row "
            f"{row} (counting from 0), {where}"
        )


def _keyed_array(args: argparse.Namespace, key: str | None, columns: str | None,
                 what: str) -> np.ndarray:
    """The NPZ/MAT array ``key`` of ``args.data`` (n, c), cut to ``columns`` if given."""
    A, _ = read_table(args.data, key)
    return A[:, select_columns(A, columns, None, what)] if columns else A


def _inputs_and_targets(
    args: argparse.Namespace,
) -> tuple[np.ndarray, np.ndarray, list[str] | None, list[str] | None]:
    """Inputs (n, d), targets (n, k), and the input and target column names (or None)."""
    if bool(args.x_key) != bool(args.y_key) and Path(args.data).suffix.lower() in (
        ".npz",
        ".mat",
    ):
        # the other array was "the only one in the file": with one array, the whole of it
        # became the inputs and --targets chose the targets from it, so every target
        # column was an input as well
        given, missing = ("--x-key", "--y-key") if args.x_key else ("--y-key", "--x-key")
        role = "targets" if args.x_key else "inputs"
        raise CLIError(
            f"{given} without {missing}: name the array of the {role} with {missing} (the "
            f"same key for one array holding both, split by --targets)"
        )
    if (args.x_key or args.y_key) and args.x_key != args.y_key:
        X = _keyed_array(args, args.x_key, args.inputs, "inputs")
        Y = _keyed_array(args, args.y_key, args.targets, "targets")
        if X.shape[0] != Y.shape[0]:
            raise CLIError(
                f"{args.data}: {args.x_key or 'inputs'} has {X.shape[0]} rows but "
                f"{args.y_key or 'targets'} has {Y.shape[0]}"
            )
        _check_finite(X, None, args.data, "input")
        _check_finite(Y, None, args.data, "target")
        return X, Y, None, None
    # a text table, or one array holding both (--x-key A --y-key A): columns as in a CSV
    table, names = read_table(args.data, args.x_key)
    if not args.targets:
        raise CLIError("say which columns are targets, e.g. --targets -1 or --targets 21:28")
    targets = select_columns(table, args.targets, names, "targets")
    if args.inputs:
        inputs = select_columns(table, args.inputs, names, "inputs")
    else:
        inputs = np.setdiff1d(np.arange(table.shape[1]), targets)
    if np.intersect1d(inputs, targets).size:
        raise CLIError("a column cannot be both an input and a target")
    if inputs.size == 0:
        raise CLIError("no input columns are left once the targets are taken")
    for what, chosen in (("inputs", inputs), ("targets", targets)):
        if np.unique(chosen).size != chosen.size:
            raise CLIError(f"--{what} selects a column more than once")
    _check_finite(table, inputs, args.data, "input")
    _check_finite(table, targets, args.data, "target")
    if names is None:
        return table[:, inputs], table[:, targets], None, None
    chosen_names = [names[i] for i in np.concatenate([inputs, targets])]
    repeated = sorted({n for n in chosen_names if chosen_names.count(n) > 1})
    if repeated:
        raise CLIError(
            f"{args.data}: the header repeats the column name(s) {', '.join(repeated)}; "
            "the model stores its columns by name, so they must be distinct"
        )
    return (
        table[:, inputs],
        table[:, targets],
        [names[i] for i in inputs],
        [names[i] for i in targets],
    )


def _same_file(a: str | Path, b: str | Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def check_output_path(output: str, inputs: dict[str, str], kind: str) -> None:
    """Refuse an output path before any work: a folder, a missing or read-only
    folder, one of the command's inputs, or (``kind="model"``) an existing file
    that is not a model, (``kind="csv"``) an existing model file.

    Parameters
    ----------
    output : str
        The ``-o`` argument.
    inputs : dict
        Role ("training data", "model") -> path, files the command reads.
    kind : {"model", "csv"}
    """
    out = Path(output)
    if out.is_dir():
        raise CLIError(f"-o {output}: is a folder; give a file name")
    if out.exists() and not out.is_file():  # the atomic rename would replace a pipe by a file
        raise CLIError(
            f"-o {output}: not a regular file (a pipe or a device); leave out -o to write "
            "to stdout and redirect that"
        )
    folder = Path(os.path.realpath(out)).parent  # a symlink is written through
    if not folder.is_dir():
        raise CLIError(f"-o {output}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise CLIError(f"-o {output}: the folder {folder} is not writable")
    for role, path in inputs.items():
        if _same_file(out, path):
            raise CLIError(
                f"-o {output} is the {role} this command reads; refusing to overwrite it"
            )
    if kind == "model" and out.exists() and not is_model_file(out):
        raise CLIError(
            f"-o {output}: exists and is not a greedygp model file; refusing to replace it"
        )
    if kind == "csv" and is_model_file(out):
        raise CLIError(f"-o {output}: is a greedygp model file; refusing to overwrite it with CSV")


# ------------------------------------------------------------------ progress
class ProgressBars:
    """Renders :class:`greedygp.em.Progress` events as one tqdm bar per output.

    The bar itself is the estimators' ``verbose=True`` one; ``enabled=False``
    (``--quiet``) draws nothing.
    """

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self._bar = FitProgressBar("pt")

    def __call__(self, progress: Progress) -> None:
        if self.enabled:
            self._bar.show_progress(progress)

    def close(self) -> None:
        self._bar.close()


def _model_from_args(args: argparse.Namespace, callback=None) -> SparseGPRegressor:
    return SparseGPRegressor(
        n_active=args.n_active,
        criterion=args.criterion,
        batch_size=args.batch_size,
        n_em_iter=args.n_em_iter,
        em_schedule=args.em_schedule,
        optimize_max_samples=args.m_step_max_samples,
        blas_threads=args.blas_threads,
        random_state=args.seed,
        callback=callback,
    )


@contextlib.contextmanager
def _writing(output: str) -> Iterator[None]:
    """Around the write of ``-o output``: an ``OSError`` names ``output``.

    The file is written to a temporary file beside it and renamed; a failure (a
    full disk, a folder that refuses new files) named that temporary file, which
    the user never asked for.
    """
    try:
        yield
    except BrokenPipeError:
        raise
    except OSError as exc:
        raise OSError(exc.errno, f"cannot write it ({exc.strerror or exc})",
                      f"-o {output}") from exc


# ------------------------------------------------------------------ commands
def cmd_fit(args: argparse.Namespace) -> int:
    check_output_path(args.output, {"training data": args.data}, "model")
    X, Y, input_names, target_names = _inputs_and_targets(args)
    bars = ProgressBars(not args.quiet)
    model = _model_from_args(args, bars)
    start = time.perf_counter()
    try:
        model.fit(X, Y if Y.shape[1] > 1 else Y[:, 0])
    finally:
        bars.close()
    if input_names is not None:
        # as if fitted on a table with named columns: stored in the model file
        model.feature_names_in_ = np.asarray(input_names, dtype=object)
        model.target_names_ = np.asarray(target_names, dtype=object)
    # the progress bars are this command's, not the model's: a callback is a parameter
    # no model file holds, and greedygp.load would warn about it
    model.callback = None
    with _writing(args.output):
        model.save(args.output, include_variance=not args.mean_only)
    print(
        f"fitted {len(model.predictors_)} output(s) on {X.shape[0]} samples x {X.shape[1]} "
        f"inputs in {time.perf_counter() - start:.1f} s; wrote {args.output}"
    )
    labels = target_names or [f"output {j}" for j in range(Y.shape[1])]
    for name, active, hyp in zip(labels, model.active_set_, model.hyperparameters_, strict=True):
        print(
            f"  {name}: n_active={active.size}  noise_var={hyp['noise_var']:.4g}  "
            f"signal_var={hyp['signal_var']:.4g}"
        )
    return 0


def _prediction_inputs(args: argparse.Namespace, model) -> np.ndarray:
    """The test inputs (n, d), columns chosen by the model's input names where it has them."""
    if args.x_key:
        return _keyed_array(args, args.x_key, args.inputs, "inputs")
    table, names = read_table(args.data)
    fitted_names = [str(n) for n in getattr(model, "feature_names_in_", [])]
    if args.inputs:
        columns = select_columns(table, args.inputs, names, "inputs")
        if names is not None and fitted_names:
            selected = [names[i] for i in columns]
            if selected != fitted_names:
                raise CLIError(
                    f"--inputs selects the columns {selected}, but the model was fitted on "
                    f"{fitted_names} (in that order)"
                )
        return table[:, columns]
    if names is not None and fitted_names:
        missing = [n for n in fitted_names if n not in names]
        if missing:
            raise CLIError(
                f"{args.data}: no column named {', '.join(map(repr, missing))}; the model "
                f"was fitted on {fitted_names} (choose columns with --inputs)"
            )
        # only the model's own columns must be unambiguous ("note,note" beside them is not)
        repeated = sorted({n for n in fitted_names if names.count(n) > 1})
        if repeated:
            raise CLIError(
                f"{args.data}: the header has more than one column named "
                f"{', '.join(map(repr, repeated))}, an input of the model; choose the columns "
                "by index with --inputs"
            )
        return table[:, [names.index(n) for n in fitted_names]]
    return table


def cmd_predict(args: argparse.Namespace) -> int:
    if args.noisy and not args.std:
        raise CLIError("--noisy chooses the std columns' kind: give --std too")
    if args.output:
        check_output_path(args.output, {"model": args.model, "input data": args.data}, "csv")
    model = load(args.model)
    if getattr(model, "_prior_mean_required", False) and model.prior_mean is None:
        raise CLIError(
            f"{args.model}: the model was fitted with a prior mean, which the command line "
            "cannot supply; predict from Python with greedygp.load(path, prior_mean=f)"
        )
    if args.std and not all(p.has_variance for p in model.predictors_):
        # before the data are read; the library's message named neither file nor option
        raise CLIError(
            f"{args.model}: the model was saved mean-only (greedygp fit --mean-only, or "
            "save(include_variance=False)), without the factors --std needs; leave out --std"
        )
    X = _prediction_inputs(args, model)
    _check_finite(X, None, args.data, "input")
    if X.shape[1] != model.n_features_in_:
        raise CLIError(
            f"{args.data}: {X.shape[1]} input columns, but the model takes "
            f"{model.n_features_in_} (choose them with --inputs)"
        )
    k = len(model.predictors_)
    names = [str(t) for t in getattr(model, "target_names_", [])]
    # columns named after the targets where the model knows them
    means = names or [f"mean_{j}" for j in range(k)]
    stds = [f"{t}_std" for t in names] or [f"std_{j}" for j in range(k)]
    with warnings.catch_warnings():
        # the columns were matched by name above; X is a plain array now
        warnings.filterwarnings("ignore", message="X does not have valid feature names")
        if args.std:
            mean, std = model.predict(X, return_std=True, include_noise=args.noisy)
            out = np.hstack([mean.reshape(len(X), -1), std.reshape(len(X), -1)])
            header = means + stds
        else:
            out = np.asarray(model.predict(X)).reshape(len(X), -1)
            header = means
    chunks = _csv_chunks(out, header)
    if args.output:
        # complete or absent: a full disk never leaves a truncated CSV
        with _writing(args.output):
            write_atomically(args.output, "".join(chunks).encode())
        print(f"wrote {len(X)} predictions to {args.output}", file=sys.stderr)
    else:
        # one write per chunk, so that a reader that goes away is noticed
        for chunk in chunks:
            sys.stdout.write(chunk)
            sys.stdout.flush()
    return 0


def _csv_chunks(table: np.ndarray, header: list[str], rows: int = 4096):
    """The CSV text of ``table`` (n, k) with a header line, ``rows`` rows at a time."""
    yield ",".join(header) + "\n"
    for start in range(0, table.shape[0], rows):
        text = io.StringIO()
        np.savetxt(text, table[start : start + rows], delimiter=",", fmt="%.17g")
        yield text.getvalue()


#: the per-output metadata keys of the optimiser's outcome that ``info`` reports
#: (the estimators' attributes of these names with a trailing ``_``)
OPTIMIZER_KEYS = ("n_iter", "optimizer_status", "optimizer_message", "n_optimizer_runs",
                  "n_accepted_runs", "n_failed_evaluations")

_STATUS_WORDS = {0: "converged", 1: "stopped at its cap", 2: "ended abnormally"}


def cmd_info(args: argparse.Namespace) -> int:
    contents = read_model(args.model)
    meta = contents.metadata
    info: dict[str, Any] = {
        "file": str(args.model),
        "format_version": FORMAT_VERSION if contents.shared is None else SHARED_FORMAT_VERSION,
        "estimator": meta.get("estimator"),
        "library_version": meta.get("library_version"),
        "created": meta.get("created"),
        "n_features": contents.n_features,
        "n_outputs": len(contents.outputs),
        "kernel": contents.outputs[0].hyperparameters.kernel_name,
        "n_samples": meta.get("n_samples"),
        "variance_factors": contents.has_variance,
        "params": meta.get("params"),
        # the parameters "params" cannot hold exactly (arrays, NumPy scalars, random
        # generators), as Python writes them, and those the file does not hold
        "param_values": {
            key: _describe_parameter(value)
            for key, value in meta.get(PARAM_VALUES_KEY, {}).items()
        },
        "params_not_stored": meta.get(PARAMS_NOT_STORED_KEY, {}),
        "input_names": meta.get("feature_names") or None,
        "target_names": meta.get("target_names") or None,
        "prior_mean_required": meta.get("prior_mean_required", False) is True,
        "prior_mean_name": meta.get("prior_mean_name"),
        "outputs": [],
    }
    extra = meta.get("outputs") or [{} for _ in contents.outputs]
    for out, more in zip(contents.outputs, extra, strict=False):
        hyp = out.hyperparameters
        info["outputs"].append(
            {
                "n_active": out.n_active,
                "lengthscale": (hyp.lengthscale * contents.x_scale).tolist(),
                "signal_var": hyp.signal_var * out.y_scale**2,
                "noise_var": hyp.noise_var * out.y_scale**2,
                "negative_log_likelihood": more.get("negative_log_likelihood"),
                "nll_trace": more.get("nll_trace"),
                "fit_time_s": more.get("fit_time"),
                # how the hyperparameter optimisation ended (null: not in the file)
                **{key: more.get(key) for key in OPTIMIZER_KEYS},
            }
        )
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"{info['file']}: greedygp model file, format version {info['format_version']}")
    print(
        f"  estimator {info['estimator']} (greedygp {info['library_version']}), "
        f"created {info['created']}"
    )
    print(
        f"  {info['n_features']} inputs, {info['n_outputs']} output(s), kernel "
        f"{info['kernel']}, trained on {info['n_samples']} samples; variance factors: "
        f"{'yes' if info['variance_factors'] else 'no (mean only)'}"
    )
    if info["prior_mean_required"]:
        print(
            f"  prior mean required ({info['prior_mean_name']}): the file predicts the "
            "residual; add prior_mean(x) to the mean"
        )
    if info["input_names"]:
        print(f"  inputs: {', '.join(info['input_names'])}")
    if info["param_values"]:
        print("  parameters stored with their types: " + "; ".join(
            f"{key}={text}" for key, text in info["param_values"].items()))
    if info["params_not_stored"]:
        # the prior mean is the exception: load does not default it, it requires it again
        print(
            "  parameters not stored (greedygp.load sets them to their defaults): "
            + ", ".join(
                f"{key} (a {kind}; required again: greedygp.load(path, prior_mean=f))"
                if key == "prior_mean" and info["prior_mean_required"]
                else f"{key} (a {kind})"
                for key, kind in info["params_not_stored"].items()
            )
        )
    names = info["target_names"] or [None] * len(info["outputs"])
    for j, (out, name) in enumerate(zip(info["outputs"], names, strict=True)):
        nll = out["negative_log_likelihood"]
        label = f"output {j}" + (f" ({name})" if name else "")
        print(
            f"  {label}: n_active={out['n_active']}  signal_var={out['signal_var']:.4g}  "
            f"noise_var={out['noise_var']:.4g}" + (f"  NLL={nll:.6g}" if nll is not None else "")
        )
        print(f"    optimiser: {describe_optimizer_outcome(out)}")
    return 0


def _describe_parameter(encoded: Any) -> str:
    """A parameter's value from a model file's ``param_values``, as Python writes it."""
    value = decode_parameter(encoded)  # read_model has checked that it decodes
    if isinstance(value, np.random.Generator):
        return f"Generator({type(value.bit_generator).__name__}, its state at save)"
    if isinstance(value, np.random.RandomState):
        bits = value.get_state(legacy=False)["bit_generator"]
        return f"RandomState({bits}, its state at save)"
    with np.printoptions(threshold=20, precision=17):
        return repr(value)


def describe_optimizer_outcome(output: dict) -> str:
    """One line on how an output's hyperparameter optimisation ended, for ``info``.

    ``output`` holds the :data:`OPTIMIZER_KEYS` as a model file's per-output metadata
    does; a file written before they were recorded (any of them missing or ``null``)
    says so instead of guessing.

    For instance ``2 L-BFGS-B runs, 2 accepted, 0 failed evaluations; worst end:
    stopped at its cap (STOP: TOTAL NO. OF ITERATIONS REACHED LIMIT)``.
    """
    runs, accepted = output.get("n_optimizer_runs"), output.get("n_accepted_runs")
    failed, status = output.get("n_failed_evaluations"), output.get("optimizer_status")
    if runs is None or accepted is None or failed is None or status is None:
        return "not recorded (a file written before greedygp kept the optimiser's outcome)"
    if runs == 0:
        return "no run (the initial hyperparameters were kept as given)"
    how = _STATUS_WORDS.get(status, f"status {status}")
    message = output.get("optimizer_message") or ""
    line = (
        f"{runs} L-BFGS-B run{'s' if runs != 1 else ''}, {accepted} accepted, "
        f"{failed} failed evaluation{'s' if failed != 1 else ''}; worst end: {how}"
        + (f" ({message})" if message else "")
    )
    if accepted == 0:
        line += "; no run lowered the NLL: the start was kept"
    return line


def demo_data(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Built-in synthetic 'two-link arm' data: 6 inputs (q, qd, qdd of 2 joints), 2 torques.

    The torques follow a two-link arm's rigid-body dynamics (inertia, Coriolis,
    gravity) plus viscous and Coulomb friction and noise; inputs come from
    smooth random motions, so the data cluster the way real robot data do.
    """
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 60, 2 * n)
    freqs = rng.uniform(0.1, 0.8, (2, 3))
    phases = rng.uniform(0, 2 * np.pi, (2, 3))
    amps = rng.uniform(0.3, 1.0, (2, 3))
    q = np.sum(
        [amps[:, k, None] * np.sin(freqs[:, k, None] * t + phases[:, k, None]) for k in range(3)],
        axis=0,
    )
    qd = np.sum(
        [
            amps[:, k, None]
            * freqs[:, k, None]
            * np.cos(freqs[:, k, None] * t + phases[:, k, None])
            for k in range(3)
        ],
        axis=0,
    )
    qdd = np.sum(
        [
            -amps[:, k, None]
            * freqs[:, k, None] ** 2
            * np.sin(freqs[:, k, None] * t + phases[:, k, None])
            for k in range(3)
        ],
        axis=0,
    )
    q1, q2 = q
    m1, m2, l1, lc1, lc2, i1, i2, g = 1.0, 0.8, 0.5, 0.25, 0.2, 0.02, 0.015, 9.81
    c2 = np.cos(q2)
    h11 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + i1 + i2
    h12 = m2 * (lc2**2 + l1 * lc2 * c2) + i2
    h22 = m2 * lc2**2 + i2
    h = m2 * l1 * lc2 * np.sin(q2)
    g1 = (m1 * lc1 + m2 * l1) * g * np.cos(q1) + m2 * lc2 * g * np.cos(q1 + q2)
    g2 = m2 * lc2 * g * np.cos(q1 + q2)
    tau1 = h11 * qdd[0] + h12 * qdd[1] - h * qd[1] ** 2 - 2 * h * qd[0] * qd[1] + g1
    tau2 = h12 * qdd[0] + h22 * qdd[1] + h * qd[0] ** 2 + g2
    tau = np.vstack([tau1, tau2]) + 0.1 * qd + 0.2 * np.tanh(20 * qd)
    X = np.vstack([q, qd, qdd]).T
    Y = tau.T + 0.02 * rng.standard_normal(tau.T.shape)
    idx = rng.permutation(2 * n)
    return X[idx[:n]], Y[idx[:n]], X[idx[n:]], Y[idx[n:]]


def cmd_demo(args: argparse.Namespace) -> int:
    if args.n_active > args.n_samples:
        raise CLIError(
            f"--n-active {args.n_active} is more than --n-samples {args.n_samples}: "
            "the active set is drawn from the training samples"
        )
    X, Y, Xt, Yt = demo_data(args.n_samples, args.seed)
    print(
        f"greedygp {__version__} demo: synthetic two-link-arm inverse dynamics, "
        f"{X.shape[0]} training / {Xt.shape[0]} test samples, {X.shape[1]} inputs, "
        f"{Y.shape[1]} torques; n_active={args.n_active}, {args.n_em_iter} EM steps"
    )
    results = {}
    for criterion in ("me", "random"):
        bars = ProgressBars(not args.quiet)
        model = SparseGPRegressor(
            n_active=args.n_active,
            criterion=criterion,
            batch_size=args.batch_size,
            n_em_iter=args.n_em_iter,
            blas_threads=args.blas_threads,
            random_state=args.seed,
            callback=bars,
        )
        start = time.perf_counter()
        try:
            model.fit(X, Y)
        finally:
            bars.close()
        elapsed = time.perf_counter() - start
        prediction = np.asarray(model.predict(Xt)).reshape(Yt.shape)
        results[criterion] = (np.atleast_1d(nmse(Yt, prediction)), elapsed)
    print(f"{'output':<8}{'NMSE me':>12}{'NMSE random':>14}{'random/me':>11}")
    for j in range(Y.shape[1]):
        me, rnd = results["me"][0][j], results["random"][0][j]
        print(f"{'tau' + str(j + 1):<8}{me:>12.5f}{rnd:>14.5f}{rnd / me:>11.2f}")
    print(
        f"fit time: me {results['me'][1]:.1f} s, random {results['random'][1]:.1f} s "
        f"(ratio {results['me'][1] / results['random'][1]:.2f})"
    )
    return 0


# -------------------------------------------------------------------- parser
_DEBUG_HELP = "show the full traceback of an error"


def _add_model_options(
    parser: argparse.ArgumentParser, n_active: int, criterion: bool = True
) -> None:
    """The estimator options shared by ``fit`` and ``demo`` (group "model").

    ``criterion=False`` leaves ``--criterion`` out (``demo`` always compares ME with
    random selection).
    """
    g = parser.add_argument_group("model")
    g.add_argument(
        "--n-active",
        type=_int_at_least(1),
        default=n_active,
        metavar="M",
        help=f"active-set size m (default {n_active})",
    )
    if criterion:
        g.add_argument(
            "--criterion",
            choices=CRITERIA,
            default="me",
            help="selection criterion (default me: the paper's maximum error)",
        )
    g.add_argument(
        "--batch-size",
        type=_int_at_least(1),
        default=1,
        metavar="B",
        help="points inserted per block; 1 = the paper, 32 is much faster (default 1)",
    )
    g.add_argument(
        "--n-em-iter",
        type=_int_at_least(0),
        default=10,
        metavar="K",
        help="generalized-EM M-steps (default 10; 0 keeps initial values)",
    )
    g.add_argument("--seed", type=_int_at_least(0, _MAX_SEED), default=0,
                   help=f"random seed, 0 to {_MAX_SEED} (default 0)")
    g.add_argument(
        "--blas-threads",
        type=_int_at_least(1),
        default=None,
        metavar="T",
        help="limit BLAS threads during fitting (1 is fastest on a busy machine)",
    )
    g.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def _add_fit_command(sub, common: argparse.ArgumentParser) -> None:
    """``greedygp fit DATA -o MODEL``: columns, model options, EM schedule, file contents."""
    fit = sub.add_parser(
        "fit",
        parents=[common],
        help="fit a model to a CSV/NPY/NPZ/MAT table and save it",
        description="Fit one sparse GP per target column and write a model "
        "file (docs/model-format.md).",
    )
    fit.add_argument("data",
                     help="training data: .csv (optional header row), .npy, .npz or .mat")
    fit.add_argument("-o", "--output", required=True, help="model file to write")
    fit.add_argument("--targets", help="target columns: '-1', '21:28', '5,6' or header names")
    fit.add_argument(
        "--inputs",
        help="input columns (default: all non-target columns; with --x-key: of that array)",
    )
    fit.add_argument("--x-key", help="NPZ/MAT: array holding the inputs")
    fit.add_argument(
        "--y-key",
        help="NPZ/MAT: array holding the targets (the --x-key array: split by --targets)",
    )
    _add_model_options(fit, 1000)
    fit.add_argument(
        "--em-schedule",
        choices=("incremental", "restart"),
        default="incremental",
        help="M-steps interleaved with the growth (the paper) or restarted",
    )
    fit.add_argument(
        "--optimize-max-samples",
        "--m-step-max-samples",
        dest="m_step_max_samples",
        type=_int_at_least(1),
        default=None,
        metavar="N",
        help="evaluate each M-step on at most N rows (default: all rows)",
    )
    fit.add_argument(
        "--mean-only",
        action="store_true",
        help="store only what the mean needs (smaller file, no --std later)",
    )
    fit.set_defaults(func=cmd_fit)


def _add_predict_command(sub, common: argparse.ArgumentParser) -> None:
    """``greedygp predict MODEL DATA``: input columns, std columns, output file."""
    pred = sub.add_parser(
        "predict",
        parents=[common],
        help="predict with a saved model",
        description="Write predictions as CSV (stdout unless -o).",
    )
    pred.add_argument("model", help="model file written by 'greedygp fit' or save()")
    pred.add_argument("data", help="inputs: .csv, .npy, .npz or .mat")
    pred.add_argument(
        "--inputs", help="input columns (default: all columns; with --x-key: of that array)"
    )
    pred.add_argument("--x-key", help="NPZ/MAT: array holding the inputs")
    pred.add_argument("--std", action="store_true", help="also write predictive std columns")
    pred.add_argument("--noisy", action="store_true", help="with --std: std of a noisy observation")
    pred.add_argument("-o", "--output", help="CSV file to write (default: stdout)")
    pred.set_defaults(func=cmd_predict)


def _add_info_command(sub, common: argparse.ArgumentParser) -> None:
    """``greedygp info MODEL [--json]``."""
    info = sub.add_parser("info", help="describe a model file", parents=[common])
    info.add_argument("model")
    info.add_argument("--json", action="store_true", help="machine-readable output")
    info.set_defaults(func=cmd_info)


def _add_demo_command(sub, common: argparse.ArgumentParser) -> None:
    """``greedygp demo``: ME vs random on the built-in synthetic data."""
    demo = sub.add_parser(
        "demo",
        parents=[common],
        help="ME vs random on built-in synthetic robot data",
        description="Fits greedygp with the maximum-error and random criteria "
        "on built-in synthetic two-link-arm data and prints per-output NMSE.",
    )
    demo.add_argument("--n-samples", type=_int_at_least(2), default=4000,
                      help="training samples (4000; at least 2)")
    _add_model_options(demo, 50, criterion=False)
    demo.set_defaults(func=cmd_demo)


def build_parser() -> argparse.ArgumentParser:
    """The ``greedygp`` parser: ``--version``, ``--debug`` and the four commands."""
    parser = argparse.ArgumentParser(
        prog="greedygp",
        description="Sparse GP regression (DTC) with greedy maximum-error active-set selection "
        "and generalized-EM hyperparameters (Schreiter et al.).",
        epilog="Examples:\n"
        "  greedygp demo\n"
        "  greedygp fit train.csv --targets -1 -o model.ggp --n-active 500\n"
        "  greedygp fit sarcos.mat --x-key X_train --y-key Y_train -o sarcos.ggp\n"
        "  greedygp predict model.ggp test.csv --inputs 0:21 --std -o pred.csv\n"
        "  greedygp info model.ggp",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"greedygp {__version__}")
    parser.add_argument("--debug", action="store_true", help=_DEBUG_HELP)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    # --debug after the command too; SUPPRESS keeps the top-level value otherwise
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help=_DEBUG_HELP)
    for add_command in (_add_fit_command, _add_predict_command, _add_info_command,
                        _add_demo_command):
        add_command(sub, common)
    return parser


def _join_column_values(argv: list[str]) -> list[str]:
    """``--targets -2:`` -> ``--targets=-2:``, so that argparse takes the value as a value."""
    joined: list[str] = []
    i = 0
    while i < len(argv):
        if argv[i] in _COLUMN_OPTIONS and i + 1 < len(argv) and argv[i + 1].startswith("-"):
            joined.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            joined.append(argv[i])
            i += 1
    return joined


def _error(message: object, kind: str = "error") -> None:
    """One line on stderr (newlines inside a message would split it)."""
    print(f"greedygp: {kind}: {' '.join(str(message).split())}", file=sys.stderr)


def _show_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                  file: Any = None, line: str | None = None) -> None:
    """``warnings.showwarning`` for the command line: one ``greedygp: warning:`` line.

    Python's own format named a line of cli.py and echoed its source
    (``cli.py:284: UserWarning: ...`` and ``  model.fit(X, ...)``).
    """
    _error(message, "warning")


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status.

    Every failure is one line on stderr and a non-zero status: 2 for bad input
    (data, options, model files), 1 for a failure of the system (a full disk, an
    unwritable folder) or an internal error, 130 on Ctrl-C; a closed output pipe
    (``greedygp predict ... | head``) ends quietly with status 141. A warning of
    the library is one ``greedygp: warning: ...`` line. ``--debug`` shows the
    traceback (and Python's warning format) instead.
    """
    argv = _join_column_values(list(sys.argv[1:] if argv is None else argv))
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.debug:
        return args.func(args)
    with warnings.catch_warnings():  # restores showwarning on the way out
        warnings.showwarning = _show_warning
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    """``args.func(args)``, every failure as one line and an exit status (see :func:`main`)."""
    try:
        return args.func(args)
    except (CLIError, ModelFileError, ValueError, DatasetNotFoundError) as exc:
        _error(exc)
        return 2
    except BrokenPipeError:
        # the reader went away: nothing more to say, and nothing at exit either
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 141
    except OSError as exc:
        where = f"{exc.filename}: " if exc.filename else ""
        _error(f"{where}{exc.strerror or exc}")
        return 1
    except KeyboardInterrupt:
        _error("interrupted")
        return 130
    except Exception as exc:  # noqa: BLE001 - the last line of defence of a CLI
        _error(
            f"internal error: {type(exc).__name__}: {exc} (run with --debug for the traceback)"
        )
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
