"""Cost and accuracy of the SE-ARD kernel's close-pair repair (issue 9, defect 4), and
the cost of the Matern kernels against SE (``--compare-kernels``).

Times ``SquaredExponentialARD.evaluate_scaled`` (GEMM bulk + exact differences
for the pairs where the GEMM formula can be inaccurate) against the plain GEMM
formula it replaced, in the same run, at n = 20,000 test rows, m = 1,000 active
points, d = 21, for standardised length scales from the default sqrt(d) down to
EM's lower bound 1e-3; and reports both formulas' worst relative error against
exact differences in long double on a 2,000-row subset.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_kernel.py [--repeat 5]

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
import time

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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=20000)
    parser.add_argument("--m", type=int, default=1000)
    parser.add_argument("--d", type=int, default=21)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--compare-kernels", action="store_true",
                        help="time SE, Matern-5/2 and Matern-3/2 against each other")
    args = parser.parse_args()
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
