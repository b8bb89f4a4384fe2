"""Accuracy of the C library's variance on fitted models: the studies of docs/realtime.md.

Fits a fixed, seeded set of models (:func:`model_specs`), saves each, loads it into the
C predictor (``greedygp.realtime.RealtimePredictor``) with the default precomputed
factor and with the exact solves (``solve_variance=True``), and compares the latent
variance at ``200 + m`` inputs (:func:`test_inputs`: 200 inputs around the data and the
``m`` active points) with

* the estimator's own ``predict(X, return_std=True)`` (NumPy/SciPy, double), and
* a long-double reference (:func:`long_double_reference`): the formula of
  ``docs/model-format.md`` on the *stored* model (its double active inputs,
  hyperparameters and Cholesky factors), with the kernel vector and both forward
  substitutions computed in ``numpy.longdouble`` (80-bit on x86-64).

Errors are in three units: of the prior ``y_scale^2 (sf2 + sn2)``; of ``eps cond(L)``
times the prior (``eps = 2.2e-16``, ``cond(L)`` the 2-norm condition number of the
stored ``chol_active``); and of the terms, ``y_scale^2 (sf2 + sn2 + sum_i |k_i (Q k)_i|)``
with ``Q k = L^-T (I - sn2 M^-1) L^-1 k`` (computed in long double), per input.

On the models of the "66" set (groups ``fitc-matern-1e3`` and ``factor-extra``) it also
prototypes the variance factor ``T`` (``sf2 - ||T k||^2`` is the latent variance) in
NumPy in five ways (:func:`factor_forms`), each ``T`` in double and ``||T k||^2``
evaluated in long double so that only the factor's construction counts:
``present`` (the C loader's form: ``L_M^-1`` by forward substitution against the
identity, ``P = I - sn2 L_M^-T L_M^-1``, ``P = R R^T`` by a reversed Cholesky,
``T^T = L^-T R`` by back substitution), ``no_inverse`` (``R = L_M^-T Rc`` with
``Rc Rc^T = L_M^T L_M - sn2 I``), ``potrs`` (``M^-1`` by a forward and a back
substitution), ``explicit_inverse`` (``T = R^T L^-1`` with an explicit ``L^-1``: the
loader before the fix of docs/realtime.md) and ``exact`` (``T`` in long double, rounded
to double: the limit of any stored double factor).

The model groups (every fit single-output, ``random_state`` and data seed fixed):

``fitc-matern-1e3`` (52)
    ``FITCRegressor(kernel="matern52", n_active=20, n_steps=200)``, 200 rows, model
    ``i`` = 0..51 with d = ``1 + i % 3`` and noise sd ``(1, 10, 30, 100)[i // 3 % 4]``,
    targets ``1e3 (sin(x w) + 0.5 cos(2 x_0)) + noise``, x ~ 1.5 N(0, 1), w ~ N(0, 1).
``sines`` (30)
    ``SparseGPRegressor(n_active=m, n_em_iter=2, m_step_iter=10)`` with the SE kernel on
    400 rows of ``10 sum_j sin(x_j)``, x ~ U(-3, 3), d = 1-2, noise sd 0, 1e-3 or 1e-2,
    m = 8, 12, 16, 22, 28: smooth, well-measured signals, the ill-conditioned fits.
``factor-extra`` (14)
    ``SparseGPRegressor`` (SE and Matern-5/2, m = 60 and 150, 2000 and 20 000 rows,
    ``n_em_iter=2``, hyperparameters on at most 2000 rows) and ``FITCRegressor`` (SE,
    m = 20 and 30, 2000 rows, d = 1-3) on ``sin(x w) + 0.5 cos(2 x_0)``, x ~ N(0, 1),
    noise sd 0.05 (0.01 for FITC).
``larger`` (21)
    ``SparseGPRegressor`` (SE and Matern-5/2, d = 3, 5, 8, m = 100, 200, 400) and
    ``FITCRegressor`` (SE d = 3 m = 100, Matern-5/2 d = 3 m = 100, SE d = 5 m = 50,
    ``n_steps=200``), 1500 rows of the same function, noise sd 0.01.

``m`` is ``n_active``; a ``SparseGPRegressor`` fit may keep fewer active points (the CSV's
``m`` column). Where ``I - sn2 M^-1`` is not numerically positive definite the C loader
keeps the exact solves for the default path too (``c_methods`` ``solves/solves``); the
summaries of the factor path leave those models out and list them.

The run prints the machine, the versions and the code version, one line per model,
and the summary of each study; it writes ``<out>.csv`` (one row per model) and
``<out>.json`` (machine, settings, summary, rows). With ``--quick`` it fits six models
(one to two of each group, under a minute); the full run is about 3 CPU minutes.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_c_variance_accuracy.py
    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_c_variance_accuracy.py --quick \\
        --out /tmp/c_variance_quick
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from scipy.linalg import cho_solve, cholesky, solve_triangular

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_description, machine_info  # noqa: E402
from _paper_common import code_version  # noqa: E402

EPS = float(np.finfo(np.float64).eps)
LD = np.longdouble
#: The groups whose models form the factor-form study (the doc's 66 models).
FACTOR_GROUPS = ("fitc-matern-1e3", "factor-extra")
#: ``--quick``: one or two models of each group.
QUICK = (
    "fitc-matern-1e3-00", "fitc-matern-1e3-01", "sines-d1-n1e-03-m28",
    "sines-d2-n0-m16", "factor-extra-fitc-se-m20-d2", "larger-dtc-se-d3-m100",
)
EPSCOND_KEYS = ("c_factor_vs_python", "c_solves_vs_python", "c_factor_vs_ref",
                "c_solves_vs_ref", "python_vs_ref")
FORMS = ("present", "no_inverse", "potrs", "explicit_inverse", "exact")


class ModelSpec(NamedTuple):
    """One model of the study: data, estimator and its settings.

    Attributes
    ----------
    name : str
        Unique name (the CSV's ``model`` column).
    group : str
        ``fitc-matern-1e3``, ``sines``, ``factor-extra`` or ``larger``.
    estimator : str
        ``"dtc"`` (:class:`greedygp.SparseGPRegressor`) or ``"fitc"``
        (:class:`greedygp.FITCRegressor`).
    kernel : str
        ``"se"`` or ``"matern52"``.
    data : str
        ``"smooth"`` (``sin(x w) + 0.5 cos(2 x_0)``, x ~ N(0, 1)), ``"smooth1e3"``
        (``1e3`` times it, x ~ 1.5 N(0, 1)) or ``"sines"`` (``10 sum_j sin(x_j)``,
        x ~ U(-3, 3)).
    d, n, m : int
        Input dimension, rows, ``n_active``.
    noise : float
        Standard deviation of the Gaussian noise added to the targets.
    seed : int
        Seed of the data and ``random_state`` of the estimator.
    params : dict
        Further estimator arguments.

    A :class:`typing.NamedTuple`, not a dataclass, so that the module also works when
    imported without a ``sys.modules`` entry (``tests/benchmark_scripts.py``).
    """

    name: str
    group: str
    estimator: str
    kernel: str
    data: str
    d: int
    n: int
    m: int
    noise: float
    seed: int
    params: dict


def model_specs() -> list[ModelSpec]:
    """The 117 models of the study, in a fixed order (see the module docstring).

    Returns
    -------
    list of ModelSpec
    """
    specs = []
    for i in range(52):  # FITC Matern-5/2, m = 20, targets of scale 1e3
        specs.append(ModelSpec(
            f"fitc-matern-1e3-{i:02d}", "fitc-matern-1e3", "fitc", "matern52", "smooth1e3",
            d=1 + i % 3, n=200, m=20, noise=(1.0, 10.0, 30.0, 100.0)[(i // 3) % 4], seed=i,
            params={"n_steps": 200}))
    seed = 100
    for d in (1, 2):  # SE on 10 sum sin(x_j): ill-conditioned, nearly noise-free fits
        for noise in (0.0, 1e-3, 1e-2):
            for m in (8, 12, 16, 22, 28):
                label = "0" if noise == 0 else f"{noise:.0e}"
                specs.append(ModelSpec(
                    f"sines-d{d}-n{label}-m{m}", "sines", "dtc", "se", "sines", d=d, n=400,
                    m=m, noise=noise, seed=seed,
                    params={"n_em_iter": 2, "m_step_iter": 10}))
                seed += 1
    seed = 200
    for kernel in ("se", "matern52"):
        for n in (2000, 20000):
            for m in (60, 150):
                specs.append(ModelSpec(
                    f"factor-extra-dtc-{kernel}-n{n}-m{m}", "factor-extra", "dtc", kernel,
                    "smooth", d=3, n=n, m=m, noise=0.05, seed=seed,
                    params={"n_em_iter": 2, "optimize_max_samples": 2000}))
                seed += 1
    for m in (20, 30):
        for d in (1, 2, 3):
            specs.append(ModelSpec(
                f"factor-extra-fitc-se-m{m}-d{d}", "factor-extra", "fitc", "se", "smooth",
                d=d, n=2000, m=m, noise=0.01, seed=seed, params={"n_steps": 200}))
            seed += 1
    seed = 300
    for kernel in ("se", "matern52"):
        for d in (3, 5, 8):
            for m in (100, 200, 400):
                specs.append(ModelSpec(
                    f"larger-dtc-{kernel}-d{d}-m{m}", "larger", "dtc", kernel, "smooth", d=d,
                    n=1500, m=m, noise=0.01, seed=seed, params={"n_em_iter": 2}))
                seed += 1
    for kernel, d, m in (("se", 3, 100), ("matern52", 3, 100), ("se", 5, 50)):
        specs.append(ModelSpec(
            f"larger-fitc-{kernel}-d{d}-m{m}", "larger", "fitc", kernel, "smooth", d=d,
            n=1500, m=m, noise=0.01, seed=seed, params={"n_steps": 200}))
        seed += 1
    assert len({s.name for s in specs}) == len(specs) == 117
    return specs


def make_data(spec: ModelSpec) -> tuple[np.ndarray, np.ndarray]:
    """The training rows of ``spec``: ``(X, y)`` from its generator and seed."""
    rng = np.random.default_rng(spec.seed)
    if spec.data == "sines":
        X = rng.uniform(-3.0, 3.0, size=(spec.n, spec.d))
        f = 10.0 * np.sin(X).sum(axis=1)
    else:
        scale = 1e3 if spec.data == "smooth1e3" else 1.0
        X = rng.standard_normal((spec.n, spec.d)) * (1.5 if spec.data == "smooth1e3" else 1.0)
        w = rng.standard_normal(spec.d)
        f = scale * (np.sin(X @ w) + 0.5 * np.cos(2.0 * X[:, 0]))
    return X, f + spec.noise * rng.standard_normal(spec.n)


def fit(spec: ModelSpec) -> tuple[Any, float, list[str]]:
    """Fit ``spec``'s estimator on its data (one BLAS thread).

    Returns
    -------
    estimator, CPU seconds of the fit, the distinct warning messages it raised
    """
    import greedygp

    X, y = make_data(spec)
    cls = greedygp.FITCRegressor if spec.estimator == "fitc" else greedygp.SparseGPRegressor
    est = cls(n_active=spec.m, kernel=spec.kernel, random_state=spec.seed, blas_threads=1,
              **spec.params)
    t0 = time.process_time()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        est.fit(X, y)
    messages = sorted({f"{w.category.__name__}: {str(w.message)[:80]}" for w in caught})
    return est, time.process_time() - t0, messages


def test_inputs(contents: Any, seed: int, n: int = 200) -> np.ndarray:
    """``n`` inputs ``x_mean + 1.5 x_scale N(0, 1)`` and the active points (raw units).

    Parameters
    ----------
    contents : ModelFileContents
        The saved model (one output).
    seed : int
        Seed of the random inputs.
    n : int
        Number of random inputs.

    Returns
    -------
    ndarray of shape (n + m, d)
    """
    rng = np.random.default_rng(seed)
    out = contents.outputs[0]
    Z = np.vstack([1.5 * rng.standard_normal((n, contents.n_features)), out.active_inputs])
    return contents.x_mean + contents.x_scale * Z


def _kernel_ld(contents: Any, X: np.ndarray) -> np.ndarray:
    """The kernel vectors ``k(x, active)`` of output 0 in long double, shape (n, m)."""
    out = contents.outputs[0]
    hyp = out.hyperparameters
    Z = (X.astype(LD) - contents.x_mean.astype(LD)) / contents.x_scale.astype(LD)
    diff = (Z[:, None, :] - out.active_inputs.astype(LD)[None]) / np.exp(
        hyp.log_lengthscale.astype(LD))
    r2 = np.sum(diff * diff, axis=-1)
    sf2 = np.exp(LD(hyp.log_signal_var))
    if hyp.kernel_name == "se":
        return sf2 * np.exp(-r2 / 2)
    if hyp.kernel_name == "matern52":
        s = np.sqrt(LD(5) * r2)
        return sf2 * (1 + s + s * s / 3) * np.exp(-s)
    raise ValueError(f"no long-double kernel for {hyp.kernel_name!r}")


def _forward_ld(L: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``L^-1 B`` in long double for a lower triangular ``L`` (row by row)."""
    L, B = L.astype(LD), np.array(B, dtype=LD)
    for i in range(L.shape[0]):
        B[i] = (B[i] - L[i, :i] @ B[:i]) / L[i, i]
    return B


def _backward_ld(L: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``L^-T B`` in long double for a lower triangular ``L``."""
    L, B = L.astype(LD), np.array(B, dtype=LD)
    for i in range(L.shape[0] - 1, -1, -1):
        B[i] = (B[i] - L[i + 1:, i] @ B[i + 1:]) / L[i, i]
    return B


def _cholesky_ld(A: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor of a symmetric ``A`` in long double (ValueError if not PD)."""
    A = np.array(A, dtype=LD)
    m = A.shape[0]
    F = np.zeros_like(A)
    for j in range(m):
        v = A[j, j] - F[j, :j] @ F[j, :j]
        if not v > 0:
            raise ValueError("not positive definite in long double")
        F[j, j] = np.sqrt(v)
        F[j + 1:, j] = (A[j + 1:, j] - F[j + 1:, :j] @ F[j, :j]) / F[j, j]
    return F


def long_double_reference(contents: Any, X: np.ndarray) -> dict[str, np.ndarray]:
    """The latent variance of the stored model in long double, and the size of its terms.

    Parameters
    ----------
    contents : ModelFileContents
        A one-output model with variance factors (SE or Matern-5/2).
    X : ndarray of shape (n, d)
        Raw inputs.

    Returns
    -------
    dict
        ``latent`` (raw units, clamped at 0 as the libraries do), ``terms``
        (``y_scale^2 (sf2 + sn2 + sum_i |k_i (Q k)_i|)``, raw units), ``terms_over_sf2``
        (``sum_i |k_i (Q k)_i| / sf2``) and ``K`` (the long-double kernel vectors), each
        per input.
    """
    out = contents.outputs[0]
    hyp = out.hyperparameters
    sf2, sn2 = np.exp(LD(hyp.log_signal_var)), np.exp(LD(hyp.log_noise_var))
    K = _kernel_ld(contents, X)
    W = _forward_ld(out.chol_active, K.T)
    U = _forward_ld(out.chol_m, W)
    latent = sf2 - np.sum(W * W, axis=0) + sn2 * np.sum(U * U, axis=0)
    Qk = _backward_ld(out.chol_active, W - sn2 * _backward_ld(out.chol_m, U))
    sum_terms = np.sum(np.abs(K.T * Qk), axis=0)
    ys2 = LD(out.y_scale) ** 2
    return {
        "latent": (ys2 * np.maximum(latent, 0)).astype(np.float64),
        "terms": (ys2 * (sf2 + sn2 + sum_terms)).astype(np.float64),
        "terms_over_sf2": (sum_terms / sf2).astype(np.float64),
        "K": K,
    }


def _reversed_cholesky(P: np.ndarray) -> np.ndarray:
    """Upper triangular ``R`` with ``R R^T = P`` (Cholesky of ``P`` in reversed order)."""
    return cholesky(P[::-1, ::-1], lower=True)[::-1, ::-1]


def factor_forms(contents: Any) -> dict[str, np.ndarray | None]:
    """The double variance factor ``T`` (``||T k||^2 = k^T Q k``) built five ways.

    Parameters
    ----------
    contents : ModelFileContents
        A one-output model with variance factors.

    Returns
    -------
    dict
        Form name (:data:`FORMS`) -> lower triangular ``T`` in float64, or None where
        that form's Cholesky factorisation failed.
    """
    out = contents.outputs[0]
    L, LM = out.chol_active, out.chol_m
    sn2 = float(out.hyperparameters.noise_var)
    m = L.shape[0]
    eye = np.eye(m)
    forms: dict[str, np.ndarray | None] = {}

    def from_r(R: np.ndarray) -> np.ndarray:  # T^T = L^-T R by back substitution
        return np.tril(solve_triangular(L.T, R, lower=False).T)

    def chol_or_none(P: np.ndarray) -> np.ndarray | None:
        try:
            return _reversed_cholesky(P)
        except np.linalg.LinAlgError:
            return None

    A = solve_triangular(LM, eye, lower=True)  # L_M^-1, forward substitution
    R_present = chol_or_none(eye - sn2 * (A.T @ A))
    forms["present"] = None if R_present is None else from_r(R_present)
    Rc = chol_or_none(LM.T @ LM - sn2 * eye)
    forms["no_inverse"] = (None if Rc is None
                           else from_r(solve_triangular(LM.T, Rc, lower=False)))
    Minv = cho_solve((LM, True), eye)
    R_potrs = chol_or_none(eye - sn2 * np.tril(Minv) - sn2 * np.tril(Minv, -1).T)
    forms["potrs"] = None if R_potrs is None else from_r(R_potrs)
    forms["explicit_inverse"] = (None if R_present is None
                                 else np.tril(R_present.T @ solve_triangular(L, eye, lower=True)))
    try:  # exact: every step in long double, T rounded to double once
        A_ld = _forward_ld(LM, np.eye(m, dtype=LD))
        P_ld = np.eye(m, dtype=LD) - LD(sn2) * (A_ld.T @ A_ld)
        R_ld = _cholesky_ld(P_ld[::-1, ::-1])[::-1, ::-1]
        forms["exact"] = np.tril(_backward_ld(L, R_ld).T).astype(np.float64)
    except ValueError:
        forms["exact"] = None
    return forms


def factor_variance(T: np.ndarray, contents: Any, K: np.ndarray) -> np.ndarray:
    """``y_scale^2 max(sf2 - ||T k||^2, 0)`` with the double ``T`` and the long-double
    kernel vectors ``K`` (n, m), evaluated in long double (raw units)."""
    out = contents.outputs[0]
    sf2 = np.exp(LD(out.hyperparameters.log_signal_var))
    Tk = T.astype(LD) @ K.T
    return (LD(out.y_scale) ** 2 * np.maximum(sf2 - np.sum(Tk * Tk, axis=0), 0)).astype(
        np.float64)


def measure(spec: ModelSpec, workdir: Path, prototype: bool) -> dict[str, Any]:
    """Fit, save and load ``spec``'s model and measure its variance errors.

    Parameters
    ----------
    spec : ModelSpec
    workdir : Path
        Where the model file is written.
    prototype : bool
        Also measure the factor forms of :func:`factor_forms`.

    Returns
    -------
    dict
        One CSV row: the model's settings, ``cond_L``, ``cond_LM``, the C variance
        methods, and the largest error over the inputs of each comparison, in units of
        the prior (``*_prior``), of ``eps cond(L)`` times the prior (``*_epscond``) and of
        the terms (``*_terms``); ``form_<name>_prior`` for the factor forms.
    """
    from greedygp.model_file import read_model
    from greedygp.realtime import RealtimePredictor

    est, fit_seconds, messages = fit(spec)
    path = workdir / f"{spec.name}.ggp"
    est.save(path)
    contents = read_model(path)
    out = contents.outputs[0]
    hyp = out.hyperparameters
    prior = out.y_scale**2 * (hyp.signal_var + hyp.noise_var)
    cond_l = float(np.linalg.cond(out.chol_active))
    X = test_inputs(contents, spec.seed)
    t0 = time.process_time()
    ref = long_double_reference(contents, X)
    _, std = est.predict(X, return_std=True)
    python = np.asarray(std, dtype=np.float64).reshape(-1) ** 2
    c, methods = {}, []
    for path_name, solve in (("factor", False), ("solves", True)):
        with RealtimePredictor.load(path, solve_variance=solve) as rt:
            methods.append(rt.variance_method[0])
            c[path_name] = rt.predict_batch(X, variance=True)[1][:, 0]
    row: dict[str, Any] = {
        "model": spec.name, "group": spec.group, "estimator": spec.estimator,
        "kernel": spec.kernel, "data": spec.data, "d": spec.d, "n": spec.n,
        "n_active": spec.m, "m": int(out.n_active), "noise": spec.noise, "seed": spec.seed,
        "n_inputs": len(X), "cond_L": cond_l, "cond_LM": float(np.linalg.cond(out.chol_m)),
        "sf2": float(hyp.signal_var), "sn2": float(hyp.noise_var), "y_scale": out.y_scale,
        "c_methods": "/".join(methods),
        "terms_over_sf2_max": float(ref["terms_over_sf2"].max()),
        "min_latent_over_prior": float(ref["latent"].min() / prior),
    }

    def put(label: str, got: np.ndarray, want: np.ndarray) -> None:
        diff = np.abs(got - want)
        row[f"{label}_prior"] = float(diff.max() / prior)
        row[f"{label}_epscond"] = float(diff.max() / prior / (EPS * cond_l))
        row[f"{label}_terms"] = float(np.max(diff / ref["terms"]))

    for path_name in ("factor", "solves"):
        put(f"c_{path_name}_vs_python", c[path_name], python)
        put(f"c_{path_name}_vs_ref", c[path_name], ref["latent"])
    put("python_vs_ref", python, ref["latent"])
    if prototype:
        for form, T in factor_forms(contents).items():
            row[f"form_{form}_prior"] = (
                float("nan") if T is None
                else float(np.abs(factor_variance(T, contents, ref["K"]) - ref["latent"]).max()
                           / prior))
    row["fit_seconds"] = round(fit_seconds, 3)
    row["measure_seconds"] = round(time.process_time() - t0, 3)
    row["warnings"] = " | ".join(messages)
    return row


def _max(rows: list[dict], key: str) -> dict[str, Any]:
    """The largest ``key`` over ``rows`` (NaN ignored), with its model and ``cond_L``."""
    values = [(r[key], r) for r in rows if np.isfinite(r.get(key, np.nan))]
    if not values:
        return {"max": None}
    value, r = max(values, key=lambda t: t[0])
    return {"max": value, "model": r["model"], "cond_L": r["cond_L"]}


def _median(rows: list[dict], key: str) -> float | None:
    values = [r[key] for r in rows if np.isfinite(r.get(key, np.nan))]
    return float(np.median(values)) if values else None


def summarize(rows: list[dict]) -> dict[str, Any]:
    """The numbers docs/realtime.md quotes, from the per-model rows.

    Parameters
    ----------
    rows : list of dict
        Rows of :func:`measure`.

    Returns
    -------
    dict
        ``all`` (every model: largest errors in units of ``eps cond(L)``, models above
        1e-12 of the prior, the largest error below ``cond(L)`` = 4.5e3, errors in units
        of the terms), ``fitc_matern`` (the default against the solve path on the
        ``fitc-matern-1e3`` group) and ``factor_forms`` (the factor-form study).
    """
    def worst_c(r: dict, versus: str, unit: str) -> float:
        return max(r[f"c_factor_vs_{versus}_{unit}"], r[f"c_solves_vs_{versus}_{unit}"])

    for r in rows:
        r["_c_vs_python_prior"] = worst_c(r, "python", "prior")
        r["_c_vs_ref_prior"] = worst_c(r, "ref", "prior")
    above = sorted((r for r in rows if r["_c_vs_python_prior"] > 1e-12),
                   key=lambda r: -r["_c_vs_python_prior"])
    well = [r for r in rows if r["cond_L"] < 4.5e3]
    keyed = [r for r in rows if r["cond_L"] >= 2250]  # where the bound is 2 eps cond(L)
    summary: dict[str, Any] = {"all": {
        "models": len(rows),
        "m_range": [min(r["m"] for r in rows), max(r["m"] for r in rows)],
        "cond_L_range": [min(r["cond_L"] for r in rows), max(r["cond_L"] for r in rows)],
        "terms_over_sf2_max": _max(rows, "terms_over_sf2_max"),
        **{f"{k}_epscond": _max(rows, f"{k}_epscond") for k in EPSCOND_KEYS},
        "cond_from_2250": {"models": len(keyed),
                           **{f"{k}_epscond": _max(keyed, f"{k}_epscond")
                              for k in EPSCOND_KEYS}},
        "c_factor_falls_back_to_solves": [r["model"] for r in rows
                                          if not r["c_methods"].startswith("factor")],
        "above_1e-12_c_vs_python": len(above),
        "above_1e-12_c_vs_ref": sum(r["_c_vs_ref_prior"] > 1e-12 for r in rows),
        "above_1e-12_python_vs_ref": sum(r["python_vs_ref_prior"] > 1e-12 for r in rows),
        "above_1e-12_models": [
            {"model": r["model"], "cond_L": r["cond_L"], "c_vs_python": r["_c_vs_python_prior"]}
            for r in above],
        "c_vs_python_prior": _max(rows, "_c_vs_python_prior"),
        "python_vs_ref_prior": _max(rows, "python_vs_ref_prior"),
        "cond_below_4.5e3": {"models": len(well),
                             "c_vs_python_prior": _max(well, "_c_vs_python_prior"),
                             "c_vs_ref_prior": _max(well, "_c_vs_ref_prior")},
        "c_solves_vs_ref_terms": _max(rows, "c_solves_vs_ref_terms"),
        "c_factor_vs_ref_terms": _max(rows, "c_factor_vs_ref_terms"),
    }}
    fitc_all = [r for r in rows if r["group"] == "fitc-matern-1e3"]
    # the default path is the factor only where the loader could build it (P positive
    # definite); elsewhere both paths are the solves and the comparison is empty
    fitc = [r for r in fitc_all if r["c_methods"].startswith("factor")]
    if fitc:
        for r in fitc:
            r["_factor_over_solves"] = (r["c_factor_vs_ref_prior"]
                                        / max(r["c_solves_vs_ref_prior"], 1e-300))
            r["_explicit_over_solves"] = (r.get("form_explicit_inverse_prior", np.nan)
                                          / max(r["c_solves_vs_ref_prior"], 1e-300))
        summary["fitc_matern"] = {
            "models": len(fitc_all), "with_factor": len(fitc),
            "cond_L_max": max(r["cond_L"] for r in fitc_all),
            "cond_L_max_with_factor": max(r["cond_L"] for r in fitc),
            "c_solves_vs_ref_prior_all": _max(fitc_all, "c_solves_vs_ref_prior"),
            "c_factor_vs_ref_prior": _max(fitc, "c_factor_vs_ref_prior"),
            "c_solves_vs_ref_prior": _max(fitc, "c_solves_vs_ref_prior"),
            "python_vs_ref_prior": _max(fitc, "python_vs_ref_prior"),
            "factor_over_solves": _max(fitc, "_factor_over_solves"),
            "explicit_inverse_prototype_prior": _max(fitc, "form_explicit_inverse_prior"),
            "explicit_inverse_over_solves": _max(fitc, "_explicit_over_solves"),
        }
    forms = [r for r in rows if r["group"] in FACTOR_GROUPS and "form_present_prior" in r]
    if forms:
        for r in forms:
            r["_no_inverse_over_present"] = (r["form_no_inverse_prior"]
                                             / max(r["form_present_prior"], 1e-300))
        with_factor = [r for r in forms if r["c_methods"].startswith("factor")]
        summary["factor_forms"] = {
            "models": len(forms),
            "m_range": [min(r["m"] for r in forms), max(r["m"] for r in forms)],
            "cond_LM_max": max(r["cond_LM"] for r in forms),
            **{f"form_{f}": {**_max(forms, f"form_{f}_prior"),
                             "median": _median(forms, f"form_{f}_prior"),
                             "failed": sum(not np.isfinite(r[f"form_{f}_prior"])
                                           for r in forms)} for f in FORMS},
            "no_inverse_over_present": _max(forms, "_no_inverse_over_present"),
            "c_factor_models": len(with_factor),
            "c_factor_vs_ref": {**_max(with_factor, "c_factor_vs_ref_prior"),
                                "median": _median(with_factor, "c_factor_vs_ref_prior")},
            "c_solves_vs_ref": {**_max(forms, "c_solves_vs_ref_prior"),
                                "median": _median(forms, "c_solves_vs_ref_prior")},
        }
        worst = _max(with_factor, "c_factor_vs_ref_prior").get("model")
        summary["factor_forms"]["present_form_on_c_factor_worst"] = next(
            (r["form_present_prior"] for r in forms if r["model"] == worst), None)
    for r in rows:
        for k in [k for k in r if k.startswith("_")]:
            del r[k]
    return summary


def _fmt(entry: Any) -> str:
    if isinstance(entry, float):
        return f"{entry:.3g}"
    if isinstance(entry, list):
        return "[" + ", ".join(_fmt(e) for e in entry) + "]"
    if isinstance(entry, dict) and "max" in entry:
        if entry["max"] is None:
            return "-"
        text = f"{entry['max']:.2g} ({entry['model']}, cond(L) {entry['cond_L']:.2g})"
        if entry.get("median") is not None:
            text += f", median {entry['median']:.2g}"
        return text + (f", Cholesky failed on {entry['failed']}" if entry.get("failed") else "")
    return str(entry)


def print_summary(summary: dict[str, Any]) -> None:
    """Print :func:`summarize`'s numbers, one per line, under the doc's three headings."""
    titles = {"all": "Study 1, every model (errors over eps cond(L) of the prior, or of the "
                     "prior, or of the terms)",
              "fitc_matern": "Study 2, FITC Matern-5/2, m = 20, targets of scale 1e3 (prior)",
              "factor_forms": "Study 3, factor forms (NumPy prototype, T in double, ||T k||^2 "
                              "in long double; against the long-double reference, prior)"}
    for part, title in titles.items():
        if part not in summary:
            continue
        print(f"\n{title}")
        for key, value in summary[part].items():
            if key == "above_1e-12_models":
                for v in value:
                    print(f"    {v['model']}: cond(L) {v['cond_L']:.2g}, "
                          f"C vs Python {v['c_vs_python']:.2g}")
                continue
            if isinstance(value, dict) and "max" not in value:
                for sub, v in value.items():
                    print(f"  {key} {sub}: {_fmt(v)}")
                continue
            print(f"  {key}: {_fmt(value)}")


def _finite(value: Any) -> Any:
    """``value`` with every NaN replaced by None and NumPy scalars by Python ones (JSON)."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return None if not np.isfinite(value) else float(value)
    if isinstance(value, np.integer):
        return int(value)
    return value


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the study; print and write the results.

    Parameters
    ----------
    argv : list of str, optional
        Command-line arguments (``None``: ``sys.argv[1:]``).

    Returns
    -------
    dict
        The results as written to ``<out>.json``: ``machine``, ``code_version``,
        ``settings``, ``summary``, ``rows``.
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/c_variance_accuracy",
                        help="path prefix of the results: <out>.csv and <out>.json")
    parser.add_argument("--quick", action="store_true",
                        help=f"only the {len(QUICK)} models of QUICK (under a minute)")
    parser.add_argument("--groups", nargs="*", default=None,
                        help="only these groups (fitc-matern-1e3 sines factor-extra larger)")
    parser.add_argument("--no-prototype", action="store_true",
                        help="skip the NumPy factor forms (study 3's prototype part)")
    args = parser.parse_args(argv)

    from greedygp.realtime import is_available

    if not is_available():
        raise SystemExit("the greedygp_rt C library is not built (pip install . with a C compiler)")
    specs = model_specs()
    if args.quick:
        specs = [s for s in specs if s.name in QUICK]
    if args.groups:
        specs = [s for s in specs if s.group in args.groups]
    info = machine_info()
    version = code_version()
    print(machine_description(info))
    print(f"code version {version}; long double: {np.finfo(LD).nmant + 1}-bit mantissa, "
          f"eps {float(np.finfo(LD).eps):.3g}; {len(specs)} models", flush=True)
    rows = []
    with tempfile.TemporaryDirectory(prefix="c_variance_") as tmp:
        for spec in specs:
            row = measure(spec, Path(tmp), prototype=not args.no_prototype
                          and spec.group in FACTOR_GROUPS)
            rows.append(row)
            c_py = max(row["c_factor_vs_python_prior"], row["c_solves_vs_python_prior"])
            print(f"{row['model']:<37} m {row['m']:>3} cond(L) {row['cond_L']:8.2g} "
                  f"C-Py {c_py:8.2g}"
                  f" C-ref f {row['c_factor_vs_ref_prior']:8.2g} s "
                  f"{row['c_solves_vs_ref_prior']:8.2g} Py-ref {row['python_vs_ref_prior']:8.2g}"
                  f" [{row['c_methods']}] fit {row['fit_seconds']:.1f} s", flush=True)
    summary = summarize(rows)
    print_summary(summary)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with Path(f"{out}.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)
    result = {"machine": info, "code_version": version,
              "settings": {"quick": args.quick, "groups": args.groups,
                           "prototype": not args.no_prototype,
                           "models": [s._asdict() for s in specs]},
              "summary": summary, "rows": rows}
    Path(f"{out}.json").write_text(json.dumps(_finite(result), indent=1))
    print(f"\nwrote {out}.csv and {out}.json")
    return result


if __name__ == "__main__":
    main()
