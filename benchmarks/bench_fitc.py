"""FITC NLL + gradient at the paper's size: time per evaluation, roofline ratio, projection.

In one run: the GEMM rate (``[m, m] x [m, 8192]``, fp64 and fp32, the BLAS threads
in force), then one :func:`greedygp.fitc.fitc_nll_and_grad` per code and dtype on
the same data, with the pseudo-inputs at a random subset of the rows and fixed
hyperparameters (``ell = sqrt(d)`` input standard deviations, ``sf2 = 1``,
``sn2 = 0.01`` on standardized data). Each time is reported

* against the issue's bound ``3 n m^2`` and against FITC's own count ``6 n m^2``
  (``src/greedygp/fitc.py``, docs/benchmarks.md "FITC"), as
  ``ratio = time / (flops / GEMM rate)`` with the GEMM rate of that dtype;
* as the wall time that ``--steps`` evaluations (the paper's 650 per DoF) would
  take, i.e. ``steps x time``; the fit's final conditioning pass is one more
  ``2 n m^2`` and is not counted.

``--baseline-src DIR`` (repeatable; a ``src/greedygp`` directory of another commit,
e.g. from ``git worktree add /tmp/i_base 64c513b``) times that code too, in the same
run and on the same arrays. ``--fit-steps K`` also times a whole
``FITCRegressor(n_steps=K).fit`` on one output in each dtype (current code).

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_fitc.py --data sarcos-real --m 2000 \\
        --dtype both --clock cpu --baseline-src /tmp/i_base/src/greedygp
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import sys
import time
import warnings
from pathlib import Path
from types import ModuleType

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import gemm_rate, load_package, machine_description  # noqa: E402

import greedygp  # noqa: E402
from greedygp.estimator import FITCRegressor  # noqa: E402


def load_data(name: str, n: int, d: int, dof: int) -> tuple[np.ndarray, np.ndarray]:
    """Standardized ``X`` [n, d], ``y`` [n]: a SARCOS/Barrett training set or synthetic."""
    if name == "synthetic":
        rng = np.random.default_rng(0)
        X = rng.standard_normal((n, d))
        y = np.sin(X @ rng.standard_normal(d) / np.sqrt(d)) + 0.1 * rng.standard_normal(n)
    else:
        from greedygp import datasets

        kind = name.split("-", 1)[1]
        loader = datasets.load_sarcos if name.startswith("sarcos") else datasets.load_barrett
        data = loader(kind)
        X, y = data.X_train, data.Y_train[:, dof]
        if n:
            X, y = X[:n], y[:n]
    X = (X - X.mean(0)) / X.std(0)
    y = (y - y.mean()) / y.std()
    return np.ascontiguousarray(X), np.ascontiguousarray(y)


def one_evaluation(pkg: ModuleType, X, y, Z, dtype: str, clock) -> tuple[float, float, np.ndarray]:
    """Seconds, NLL and the gradient ``[theta (d + 2), Z (m d)]`` of one evaluation."""
    d = X.shape[1]
    hyp = pkg.kernels.Hyperparameters.from_values(np.sqrt(d), 1.0, 0.01, d)
    extra = {} if dtype == "float64" else {"dtype": dtype}
    gc.collect()
    start = clock()
    nll, g_theta, g_Z = pkg.fitc.fitc_nll_and_grad(hyp, Z, X, y, **extra)
    return clock() - start, float(nll), np.concatenate([g_theta, np.ravel(g_Z)])


@contextlib.contextmanager
def float32_guard_off():
    """FITC's float32 fallback (``precision_for_factor``) disabled inside the block."""
    rule = greedygp.fitc.precision_for_factor
    greedygp.fitc.precision_for_factor = lambda work, factor, signal_var: np.dtype(work)
    try:
        yield
    finally:
        greedygp.fitc.precision_for_factor = rule


def conditioning_table(X, y, ms: list[int], lengthscales: list[float]) -> None:
    """float32 against float64 by the smallest Cholesky pivot of ``K_mm`` (guard off)."""
    from greedygp.fitc import KMM_JITTER

    n, d = X.shape
    rng = np.random.default_rng(1)
    print(f"\n{'m':>5} {'ell':>6} {'p_min/sf2':>10} {'NLL rel':>8} {'dtheta':>8} {'dZ':>8}")
    with float32_guard_off():
        for m in ms:
            Z = X[np.sort(rng.choice(n, size=m, replace=False))]
            for ell in lengthscales:
                hyp = greedygp.kernels.Hyperparameters.from_values(ell, 1.0, 0.01, d)
                K_mm = hyp.kernel().evaluate(Z, Z) + KMM_JITTER * np.eye(m)
                p_min = float(np.min(np.diag(np.linalg.cholesky(K_mm))) ** 2)
                f64 = greedygp.fitc.fitc_nll_and_grad(hyp, Z, X, y)
                f32 = greedygp.fitc.fitc_nll_and_grad(hyp, Z, X, y, dtype="float32")
                rel = abs(f32[0] - f64[0]) / abs(f64[0])
                dt = np.max(np.abs(f32[1] - f64[1])) / np.max(np.abs(f64[1]))
                dz = np.max(np.abs(f32[2] - f64[2])) / np.max(np.abs(f64[2]))
                print(f"{m:>5} {ell:6.2f} {p_min:10.1e} {rel:8.1e} {dt:8.1e} {dz:8.1e}", flush=True)
    print("  (float32 with the guard off against float64; deviations max |g32 - g64| / max |g64|)")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--data",
        default="synthetic",
        help="synthetic, sarcos-real, sarcos-sl, barrett-real, barrett-sl",
    )
    parser.add_argument("--n", type=int, default=0, help="rows (0: all rows of a data set)")
    parser.add_argument("--d", type=int, default=21, help="inputs of synthetic data")
    parser.add_argument("--dof", type=int, default=0, help="output column of a data set")
    parser.add_argument("--m", default="2000", help="comma-separated pseudo-input counts")
    parser.add_argument("--dtype", default="both", help="float64, float32 or both")
    parser.add_argument("--baseline-src", type=Path, action="append", default=[])
    parser.add_argument("--repeats", type=int, default=1, help="evaluations per entry (best)")
    parser.add_argument("--steps", type=int, default=650, help="evaluations to project")
    parser.add_argument("--fit-steps", type=int, default=0, help="also time a whole fit")
    parser.add_argument("--clock", choices=("wall", "cpu"), default="cpu")
    parser.add_argument(
        "--conditioning",
        action="store_true",
        help="only the float32-vs-float64 table over --m and ell in {sqrt(d), 1}",
    )
    parser.add_argument(
        "--float32-unguarded",
        action="store_true",
        help="also time float32 with its conditioning guard off (fitc.precision_for_factor)",
    )
    args = parser.parse_args(argv)
    if args.data == "synthetic" and not args.n:
        args.n = 13922
    dtypes = ["float64", "float32"] if args.dtype == "both" else [args.dtype]
    clock = time.perf_counter if args.clock == "wall" else time.process_time

    print(machine_description())
    print(f"greedygp (current) from {Path(greedygp.__file__).parent}")
    impls: list[tuple[str, ModuleType, str]] = []
    for i, src in enumerate(args.baseline_src):
        pkg = load_package(src.resolve(), f"greedygp_baseline{i}", ("fitc", "kernels"))
        print(f"baseline{i} from {src}")
        impls.append((f"baseline{i}", pkg, "float64"))
    impls += [("current", greedygp, dt) for dt in dtypes]
    if args.float32_unguarded:
        impls.append(("unguarded", greedygp, "float32"))
    X, y = load_data(args.data, args.n, args.d, args.dof)
    n, d = X.shape
    print(f"data: {args.data} (dof {args.dof}), n = {n}, d = {d}; clock: {args.clock}")
    if args.conditioning:
        conditioning_table(X, y, [int(v) for v in args.m.split(",")], [np.sqrt(d), 1.0])
        return

    ms = [int(v) for v in args.m.split(",")]
    rates = {dt: gemm_rate(np.dtype(dt).type, max(ms), clock) for dt in ("float64", "float32")}
    print(f"GEMM rate [m, m] x [m, 8192]: {rates['float64']:.1f} GFLOP/s fp64, "
          f"{rates['float32']:.1f} fp32")
    print(
        f"\n{'m':>5} {'code':>10} {'dtype':>8} {'s/eval':>8} {'GFLOP/s':>8} "
        f"{'vs 3nm2':>8} {'vs 6nm2':>8} {'proj. h':>8} {'NLL':>14} {'grad dev':>9}"
    )
    rng = np.random.default_rng(1)
    for m in ms:
        Z = X[np.sort(rng.choice(n, size=m, replace=False))]
        times: dict[tuple[str, str], float] = {}
        reference: np.ndarray | None = None
        for label, pkg, dt in sorted(impls, key=lambda i: (i[0], i[2]) != ("current", "float64")):
            guard = float32_guard_off() if label == "unguarded" else contextlib.nullcontext()
            with guard, warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", RuntimeWarning)
                runs = [one_evaluation(pkg, X, y, Z, dt, clock) for _ in range(args.repeats)]
            for w in caught:
                print(f"  ({label} {dt}: {w.message})")
            sec, nll, grad = min(runs, key=lambda r: r[0])
            if reference is None:
                reference = grad  # current float64 runs first
            # max |g - g_ref| / max |g_ref| against the current float64 gradient
            deviation = float(np.max(np.abs(grad - reference)) / np.max(np.abs(reference)))
            times[(label, dt)] = sec
            rate = rates[dt] * 1e9
            bound3, count6 = 3.0 * n * m * m, 6.0 * n * m * m
            print(
                f"{m:>5} {label:>10} {dt:>8} {sec:8.2f} {count6 / sec / 1e9:8.1f} "
                f"{sec / (bound3 / rate):8.2f} {sec / (count6 / rate):8.2f} "
                f"{args.steps * sec / 3600:8.2f} {nll:14.6f} {deviation:9.1e}",
                flush=True,
            )
        ref = times.get(("current", "float64"))
        for (label, dt), sec in times.items():
            if ref is None or (label, dt) == ("current", "float64"):
                continue
            if label in ("current", "unguarded"):
                print(f"  m={m}: speed-up of {label} {dt} over current float64: {ref / sec:.2f}x")
            else:
                print(f"  m={m}: speed-up of current float64 over {label}: {sec / ref:.2f}x")
    print(
        "  (GFLOP/s on the 6 n m^2 count; proj. h = --steps evaluations, one DoF; grad dev ="
        " max |g - g_current64| / max |g_current64|)"
    )

    if args.fit_steps:
        m = ms[0]
        print(f"\nwhole fit: FITCRegressor(n_active={m}, n_steps={args.fit_steps}), one output")
        fit_times = {}
        for dt in dtypes:
            gc.collect()
            est = FITCRegressor(n_active=m, n_steps=args.fit_steps, dtype=dt, random_state=0)
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", RuntimeWarning)
                start = clock()
                est.fit(X, y)
                fit_times[dt] = clock() - start
            for w in caught:
                print(f"  ({dt} fit: {w.message})")
            print(
                f"  {dt}: {fit_times[dt]:.1f} s, {est.n_iter_[0]} evaluations, "
                f"best NLL {min(est.nll_trace_[0]):.6g}",
                flush=True,
            )
        if len(fit_times) == 2:
            print(f"  float32 speed-up: {fit_times['float64'] / fit_times['float32']:.2f}x")


if __name__ == "__main__":
    main()
