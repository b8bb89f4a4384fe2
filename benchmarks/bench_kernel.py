"""Cost and accuracy of the SE-ARD kernel's close-pair repair (issue 9, defect 4), and
the cost of the Matern kernels against SE (``--compare-kernels``).

Times ``SquaredExponentialARD.evaluate_scaled`` (GEMM bulk + exact differences
for the pairs where the GEMM formula can be inaccurate) against the plain GEMM
formula it replaced, in the same run, at n = 20,000 test rows, m = 1,000 active
points, d = 21, for standardised length scales from the default sqrt(d) down to
EM's lower bound 1e-3; and reports both formulas' worst relative error against
exact differences in long double on a 2,000-row subset.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_kernel.py [--repeat 5]

``--baseline-src DIR`` (a ``src/greedygp`` of another commit) instead times, per kernel
and dtype, ``evaluate_scaled`` and ``evaluate_scaled_with_derivative`` of that code and
of the current one on an ``[m, 8192]`` block, interleaved, in CPU ns per entry::

    git worktree add /tmp/q_base 3c33553
    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_kernel.py --baseline-src /tmp/q_base/src/greedygp

``--compare-kernels`` instead times, per kernel, ``evaluate_scaled``,
``evaluate_scaled_with_derivative`` and one DTC NLL + gradient
(:func:`greedygp.dtc.negative_log_likelihood`) in CPU seconds, interleaved, and prints
each as a ratio to SE's in the same run::

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_kernel.py --compare-kernels \
        --n 8192 --m 500 --repeat 3
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from greedygp.dtc import negative_log_likelihood
from greedygp.kernels import KERNELS, Hyperparameters, SquaredExponentialARD


def gemm_only(kernel: SquaredExponentialARD, Z1: np.ndarray, Z2: np.ndarray) -> np.ndarray:
    """The formula used before the repair: one GEMM, clipped at 0."""
    sq1 = np.einsum("ij,ij->i", Z1, Z1)
    sq2 = np.einsum("ij,ij->i", Z2, Z2)
    d2 = Z1 @ Z2.T
    d2 *= -2.0
    d2 += sq1[:, None]
    d2 += sq2[None, :]
    np.maximum(d2, 0.0, out=d2)
    d2 *= -0.5
    np.exp(d2, out=d2)
    d2 *= kernel.signal_var
    return d2


def reference(kernel: SquaredExponentialARD, Z1: np.ndarray, Z2: np.ndarray) -> np.ndarray:
    """Exact differences and exp in long double."""
    A = Z1.astype(np.longdouble)
    B = Z2.astype(np.longdouble)
    d2 = np.empty((A.shape[0], B.shape[0]), dtype=np.longdouble)
    for i in range(A.shape[0]):
        diff = A[i] - B
        d2[i] = np.einsum("ij,ij->i", diff, diff)
    return np.longdouble(kernel.signal_var) * np.exp(-d2 / 2)


def interleaved(old, new, repeat: int) -> tuple[float, float]:
    """Best-of-``repeat`` seconds of each, alternating so that load changes hit both."""
    times: dict[int, list[float]] = {0: [], 1: []}
    for _ in range(repeat):
        for which, fn in enumerate((old, new)):
            start = time.perf_counter()
            fn()
            times[which].append(time.perf_counter() - start)
    return min(times[0]), min(times[1])


def compare_kernels(X: np.ndarray, active: np.ndarray, repeat: int) -> None:
    """CPU seconds (best of ``repeat``, kernels interleaved) and ratios to SE."""
    n, d = X.shape
    y = np.sin(X[:, 0]) + 0.1 * X[:, 1]
    rng = np.random.default_rng(1)
    active_rows = rng.choice(n, active.shape[0], replace=False)
    tasks = {
        "evaluate_scaled": lambda k: k.evaluate_scaled(k.scale(X), k.scale(active)),
        "with_derivative": lambda k: k.evaluate_scaled_with_derivative(
            k.scale(X), k.scale(active)),
        "DTC NLL + grad": lambda k: negative_log_likelihood(
            Hyperparameters.from_values(math.sqrt(d), 1.0, 0.01, d, k.name).to_vector(),
            X, y, active_rows, kernel_name=k.name),
    }
    kernels = {name: cls(np.full(d, math.log(math.sqrt(d))), 0.0) for name, cls in KERNELS.items()}
    print(f"{'task':>16} " + " ".join(f"{name + ' s':>12} {'/ se':>6}" for name in kernels))
    for task, fn in tasks.items():
        best = {name: math.inf for name in kernels}
        for _ in range(repeat):
            for name, kernel in kernels.items():
                start = time.process_time()
                fn(kernel)
                best[name] = min(best[name], time.process_time() - start)
        print(f"{task:>16} " + " ".join(
            f"{best[name]:12.4f} {best[name] / best['se']:6.2f}" for name in kernels))


def against_baseline(source: Path, m: int, d: int, repeat: int) -> None:
    """CPU ns per entry of the kernel evaluations, baseline code against current."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _common import gemm_rate, load_package

    base = load_package(source.resolve(), "greedygp_kernel_baseline", ("kernels",)).kernels
    import greedygp.kernels as current

    rng = np.random.default_rng(0)
    columns = 8192
    X1, X2 = rng.standard_normal((m, d)), rng.standard_normal((columns, d))
    clock = time.process_time
    rate = gemm_rate(np.float64, m, clock)
    print(f"baseline from {source}; block [{m}, {columns}], CPU ns per entry, best of {repeat}")
    print(f"GEMM rate [m, m] x [m, 8192] float64: {rate:.1f} GFLOP/s "
          f"(1 unit n m^2 / rate = {m / rate:.1f} ns per entry)")
    print(f"{'kernel':>9} {'dtype':>8} {'task':>16} {'baseline':>9} {'current':>9} {'speed-up':>9}")
    for name in current.KERNELS:
        for dtype in (np.float64, np.float32):
            kernels = [
                module.KERNELS[name](np.full(d, math.log(math.sqrt(d))), 0.3)
                for module in (base, current)
            ]
            Z1 = kernels[1].scale(X1).astype(dtype)
            Z2 = kernels[1].scale(X2).astype(dtype)
            for task in ("evaluate_scaled", "evaluate_scaled_with_derivative"):
                best = [math.inf, math.inf]
                for _ in range(repeat):
                    for which, kernel in enumerate(kernels):
                        start = clock()
                        getattr(kernel, task)(Z1, Z2)
                        best[which] = min(best[which], clock() - start)
                ns = [1e9 * b / (m * columns) for b in best]
                label = "with_derivative" if task.endswith("derivative") else "evaluate"
                print(f"{name:>9} {np.dtype(dtype).name:>8} {label:>16} {ns[0]:9.2f} "
                      f"{ns[1]:9.2f} {ns[0] / ns[1]:8.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=20000)
    parser.add_argument("--m", type=int, default=1000)
    parser.add_argument("--d", type=int, default=21)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--compare-kernels", action="store_true",
                        help="time SE, Matern-5/2 and Matern-3/2 against each other")
    parser.add_argument("--baseline-src", type=Path, default=None,
                        help="time this greedygp source tree's kernels against the current")
    args = parser.parse_args()
    if args.baseline_src is not None:
        against_baseline(args.baseline_src, args.m, args.d, args.repeat)
        return
    rng = np.random.default_rng(0)
    n, m, d = args.n, args.m, args.d
    # robot-like data: smooth trajectories, so test rows lie close to active points
    t = np.linspace(0, 200, n)
    freqs = rng.uniform(0.05, 1.0, d)
    X = np.sin(np.outer(t, freqs) + rng.uniform(0, 2 * np.pi, d))
    X += 0.01 * rng.standard_normal(X.shape)
    X = (X - X.mean(axis=0)) / X.std(axis=0)
    active = X[rng.choice(n, m, replace=False)]
    machine = platform.processor() or platform.machine()
    print(
        f"machine: {machine}, {os.cpu_count()} CPUs, python {platform.python_version()}, "
        f"numpy {np.__version__}; n={n} m={m} d={d}, best of {args.repeat} (interleaved)"
    )
    if args.compare_kernels:
        compare_kernels(X, active, args.repeat)
        return
    print(
        f"{'ell':>8} {'gemm s':>9} {'repaired s':>11} {'ratio':>7} {'pairs fixed':>12} "
        f"{'err gemm':>10} {'err new':>10}"
    )
    for ell in (math.sqrt(d), 1.0, 0.3, 0.1, 1e-3):
        kernel = SquaredExponentialARD(np.full(d, math.log(ell)), 0.0)
        Z1, Z2 = kernel.scale(X), kernel.scale(active)
        t_old, t_new = interleaved(
            lambda k=kernel, a=Z1, b=Z2: gemm_only(k, a, b),
            lambda k=kernel, a=Z1, b=Z2: k.evaluate_scaled(a, b),
            args.repeat,
        )
        old, new = gemm_only(kernel, Z1, Z2), kernel.evaluate_scaled(Z1, Z2)
        fixed = int(np.count_nonzero(old != new))
        sub = slice(0, 2000)
        ref = reference(kernel, Z1[sub], Z2)
        scale = np.maximum(ref, np.longdouble(1e-20) * kernel.signal_var)
        err_old = float(np.max(np.abs(old[sub] - ref) / scale))
        err_new = float(np.max(np.abs(new[sub] - ref) / scale))
        print(
            f"{ell:8.3g} {t_old:9.4f} {t_new:11.4f} {t_new / t_old:7.3f} {fixed:12d} "
            f"{err_old:10.2e} {err_new:10.2e}"
        )


if __name__ == "__main__":
    main()
