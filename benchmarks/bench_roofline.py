"""Roofline of the learning engine: each step's time against its flop bound (issue 11).

In one run: the GEMM rate (fp64 and fp32, one BLAS thread and all of them), then,
at fixed hyperparameters on synthetic 21-D data, for every ``(n, m)`` case:

* ``select``: growing the active set to ``m`` by ME with blocks of ``B`` (32);
* ``rebuild``: the same active set rebuilt (as after an accepted M-step);
* ``dtc_nll_grad``: one DTC NLL + gradient (the M-step's objective);
* ``fitc_nll_grad``: one FITC NLL + gradient with the active points as pseudo-inputs.

Each step's flop bound (docs/benchmarks.md, "Roofline") is ``3 n m^2`` (plus
``O(n m d)`` terms that are not counted). A step is reported as the GFLOP/s it
achieves on that bound and as ``ratio = time / (bound / GEMM rate)``, the GEMM
rate (column ``GEMM``, GFLOP/s) measured with the same thread count and dtype
just before and just after each code's steps (their mean), so that the load of
other jobs, which drifts during a run, is in both; 1.0 is the machine's limit.
``--substeps`` instead times the sub-steps of one DTC chunk in units of
``m^2 c / GEMM rate``.

``--baseline-src DIR`` (a ``src/greedygp`` directory of another commit, e.g. from
``git worktree add /tmp/h8_baseline 64c513b``; may be given several times) times
that code too, interleaved with the current code in the same run. Nothing is
cached between them.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_roofline.py --n 50000 --m 1000,2000 \
        --baseline-src /tmp/h8_baseline/src/greedygp
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time
from pathlib import Path
from types import ModuleType

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import gemm_rate, load_package, machine_description  # noqa: E402

import greedygp  # noqa: E402

STEPS = ("select", "rebuild", "dtc_nll_grad", "fitc_nll_grad")


def synthetic(n: int, d: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A smooth 21-D regression problem, standardised: X [n, d], y [n]."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, d))
    w = rng.standard_normal((d, 4)) / np.sqrt(d)
    y = np.sin(X @ w).sum(axis=1) + 0.1 * rng.standard_normal(n)
    return X, (y - y.mean()) / y.std()


def time_steps(
    pkg: ModuleType, X, y, m: int, batch: int, dtype: str, steps, clock, repeat: int = 1
) -> dict:
    """Seconds per step for package ``pkg`` (fixed hyperparameters, ME, blocks of ``batch``).

    float32 applies to the two NLL + gradient steps only (as in the estimator);
    selection and rebuild are then not repeated. The NLL + gradient steps are the
    best of ``repeat`` evaluations.
    """
    d = X.shape[1]
    hyp = pkg.kernels.Hyperparameters.from_values(np.sqrt(d), 1.0, 0.01, d)
    extra = {} if dtype == "float64" else {"dtype": dtype}
    out: dict[str, float] = {}
    state = pkg.dtc.DTCState(X, y, hyp, m)
    if hasattr(state, "track_u2"):
        state.track_u2 = False  # as fit_dtc does for ME
    selector = pkg.criteria.Selector("me", rng=np.random.default_rng(1))
    start = clock()
    pkg.em.grow(state, selector, m, batch)
    out["select"] = clock() - start
    active = state.active_set.copy()
    if "rebuild" in steps:
        start = clock()
        pkg.em.rebuild(state, hyp)
        out["rebuild"] = clock() - start
    del state
    gc.collect()
    evaluations = {
        "dtc_nll_grad": lambda: pkg.dtc.negative_log_likelihood(
            hyp.to_vector(), X, y, active, **extra
        ),
        "fitc_nll_grad": lambda: pkg.fitc.fitc_nll_and_grad(hyp, X[active], X, y, **extra),
    }
    for step, evaluate in evaluations.items():
        if step not in steps:
            continue
        best = np.inf
        for _ in range(repeat):
            start = clock()
            evaluate()
            best = min(best, clock() - start)
            gc.collect()
        out[step] = best
    if dtype != "float64":
        out.pop("select", None)
        out.pop("rebuild", None)
    return {k: v for k, v in out.items() if k in steps}


def substeps(pkg: ModuleType, m: int, d: int, clock, rate: float, repeat: int = 3) -> dict:
    """Seconds of each sub-step of one DTC NLL + gradient chunk ``[m, 8192]``, in units.

    The unit is ``m^2 c / GEMM rate`` (``c = 8192`` columns), so the ``4 n m^2`` flops of
    the stable formulation are 4 units at the GEMM rate: kernel ``K_c``, ``V_c = L^-1
    K_c``, ``V_c V_c^T`` (SYRK), ``W_c = A^-1 K_c - a alpha^T`` (GEMM, 2 units of flops)
    and the contraction of ``W_c * K_c`` (:meth:`RankOneContraction.add_weights`).
    """
    rng = np.random.default_rng(0)
    columns = 8192
    kernel = pkg.kernels.SquaredExponentialARD(np.full(d, np.log(np.sqrt(d))), 0.0)
    Z_I = kernel.scale(rng.standard_normal((m, d)))
    Z_c = kernel.scale(rng.standard_normal((columns, d)))
    G = rng.standard_normal((m, m))
    L = np.linalg.cholesky(G @ G.T / m + np.eye(m))
    A_inv = G @ G.T / m
    a, alpha = rng.standard_normal(m), rng.standard_normal(columns)
    K = kernel.evaluate_scaled(Z_I, Z_c)
    V = pkg._linalg.solve_lower(L, K)
    W = pkg.dtc._weights_minus_rank_one(A_inv, K, a, alpha)

    def contraction() -> None:
        pkg.dtc.RankOneContraction(m, d).add_weights(W.copy(), K, K, Z_c)

    tasks = {
        "kernel": lambda: kernel.evaluate_scaled(Z_I, Z_c),
        "solve": lambda: pkg._linalg.solve_lower(L, K),
        "syrk": lambda: V @ V.T,
        "W gemm": lambda: pkg.dtc._weights_minus_rank_one(A_inv, K, a, alpha),
        "contraction": contraction,
        "copy [m, c]": lambda: W.copy(),
    }
    unit = m * m * columns / (rate * 1e9)
    out = {}
    for name, task in tasks.items():
        best = np.inf
        for _ in range(repeat):
            start = clock()
            task()
            best = min(best, clock() - start)
        out[name] = best / unit
    out["contraction"] -= out.pop("copy [m, c]")  # the copy keeps W for the next repeat
    return out


def interleaved_nll(impls, X, y, m: int, rounds: int, clock) -> None:
    """The NLL + gradient steps of every code, alternated ``rounds`` times on one active set.

    Each evaluation is preceded by a GEMM-rate measurement, and its ratio uses that
    rate, so that a change of the other jobs' load hits every code alike; printed
    are the best time and the best ratio of each code and step.
    """
    n, d = X.shape
    rng = np.random.default_rng(2)
    active = rng.choice(n, m, replace=False)  # random: the cost does not depend on which
    hyp = greedygp.kernels.Hyperparameters.from_values(np.sqrt(d), 1.0, 0.01, d)
    bound = 3.0 * n * m * m
    best: dict[tuple[str, str, str], list[float]] = {}
    for _ in range(rounds):
        for label, pkg, dt in impls:
            h = pkg.kernels.Hyperparameters.from_values(np.sqrt(d), 1.0, 0.01, d)
            extra = {} if dt == "float64" else {"dtype": dt}
            tasks = {
                "dtc_nll_grad": lambda pkg=pkg, extra=extra: pkg.dtc.negative_log_likelihood(
                    hyp.to_vector(), X, y, active, **extra
                ),
                "fitc_nll_grad": lambda pkg=pkg, h=h, extra=extra: pkg.fitc.fitc_nll_and_grad(
                    h, X[active], X, y, **extra
                ),
            }
            for step, task in tasks.items():
                rate = gemm_rate(np.float32 if dt == "float32" else np.float64, m, clock)
                start = clock()
                task()
                sec = clock() - start
                gc.collect()
                entry = best.setdefault((label, dt, step), [np.inf, np.inf, 0.0])
                ratio = sec / (bound / (rate * 1e9))
                if ratio < entry[1]:
                    entry[1], entry[2] = ratio, rate
                entry[0] = min(entry[0], sec)
    print(f"\nNLL + gradient, {rounds} interleaved rounds, random active set, n={n} m={m}")
    print(f"{'code':>9} {'dtype':>8} {'step':>14} {'best s':>8} {'best ratio':>10} {'GEMM':>6}")
    for (label, dt, step), (sec, ratio, rate) in best.items():
        print(f"{label:>9} {dt:>8} {step:>14} {sec:8.2f} {ratio:10.2f} {rate:6.1f}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--n", default="50000", help="comma-separated n (e.g. 50000,517783)")
    parser.add_argument("--m", default="1000,2000", help="comma-separated m")
    parser.add_argument("--d", type=int, default=21)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--threads", default="1", help="comma-separated BLAS threads ('all')")
    parser.add_argument("--steps", default=",".join(STEPS))
    parser.add_argument("--dtype", default="float64", help="float64, float32 or both")
    parser.add_argument("--baseline-src", type=Path, action="append", default=[])
    parser.add_argument(
        "--clock",
        choices=("wall", "cpu"),
        default="wall",
        help="cpu: process CPU time (with one BLAS thread, robust to other jobs' load)",
    )
    parser.add_argument(
        "--max-v-gb", type=float, default=4.5, help="skip cases whose V exceeds this (fp64 GB)"
    )
    parser.add_argument(
        "--repeat", type=int, default=1, help="NLL + gradient steps: best of this many"
    )
    parser.add_argument(
        "--interleaved",
        type=int,
        default=0,
        metavar="ROUNDS",
        help="only the NLL + gradient steps, all codes alternated ROUNDS times",
    )
    parser.add_argument(
        "--substeps",
        action="store_true",
        help="only the sub-steps of one DTC chunk [m, 8192], in units of m^2 c / GEMM rate",
    )
    args = parser.parse_args(argv)
    ns = [int(v) for v in args.n.split(",")]
    ms = [int(v) for v in args.m.split(",")]
    steps = tuple(s for s in args.steps.split(",") if s)
    threads = [os.cpu_count() or 1 if t == "all" else int(t) for t in args.threads.split(",")]
    dtypes = ["float64", "float32"] if args.dtype == "both" else [args.dtype]

    print(machine_description())
    print(f"greedygp (current) from {Path(greedygp.__file__).parent}")
    impls: list[tuple[str, ModuleType, str]] = []
    for index, source in enumerate(args.baseline_src):
        label = f"base{index}" if len(args.baseline_src) > 1 else "baseline"
        base = load_package(source.resolve(), f"greedygp_{label}")
        print(f"{label} from {source}")
        impls.append((label, base, "float64"))
    impls += [("current", greedygp, dt) for dt in dtypes]

    clock = time.perf_counter if args.clock == "wall" else time.process_time
    print(f"clock: {args.clock}")
    rates = {}
    for t in threads:
        with threadpool_limits(limits=t, user_api="blas"):
            for dt in (np.float64, np.float32):
                rates[(t, np.dtype(dt).name)] = gemm_rate(dt, max(ms), clock)
    print("\nGEMM rate [m, m] x [m, 8192], GFLOP/s")
    for (t, dt), r in rates.items():
        print(f"  {dt:8s} threads={t:2d}  {r:7.1f}")

    if args.substeps:
        print(
            "\nsub-steps of one DTC NLL + gradient chunk [m, 8192], float64, units of "
            "m^2 c / GEMM rate (the 4 n m^2 flops are 4 units at the GEMM rate)"
        )
        for m in ms:
            with threadpool_limits(limits=threads[0], user_api="blas"):
                results = [
                    (label, substeps(pkg, m, args.d, clock, rates[(threads[0], "float64")]))
                    for label, pkg, dt in impls
                    if dt == "float64"
                ]
            names = list(results[0][1])
            print(
                f"{'m':>5} {'code':>9} "
                + " ".join(f"{name:>11}" for name in names)
                + f" {'sum':>6}"
            )
            for label, units in results:
                print(
                    f"{m:>5} {label:>9} "
                    + " ".join(f"{units[k]:11.2f}" for k in names)
                    + f" {sum(units.values()):6.2f}"
                )
        return

    if args.interleaved:
        with threadpool_limits(limits=threads[0], user_api="blas"):
            for n in ns:
                X, y = synthetic(n, args.d)
                for m in ms:
                    interleaved_nll(impls, X, y, m, args.interleaved, clock)
        return

    header = (
        f"\n{'n':>7} {'m':>5} {'thr':>3} {'code':>9} {'dtype':>8} {'step':>14} "
        f"{'s':>8} {'GFLOP/s':>8} {'ratio':>6} {'GEMM':>6}"
    )
    print(header)
    rows = []
    for n in ns:
        X, y = synthetic(n, args.d)
        for m in ms:
            if 8.0 * m * n / 1e9 > args.max_v_gb:
                print(f"{n:>7} {m:>5}  skipped: V would be {8 * m * n / 1e9:.1f} GB (--max-v-gb)")
                continue
            for t in threads:
                with threadpool_limits(limits=t, user_api="blas"):
                    for label, pkg, dt in impls:
                        gemm_type = np.float32 if dt == "float32" else np.float64
                        rate_before = gemm_rate(gemm_type, m, clock)
                        times = time_steps(pkg, X, y, m, args.batch, dt, steps, clock, args.repeat)
                        # the GEMM rate next to the steps: other jobs' load drifts during a run
                        rate = 0.5 * (rate_before + gemm_rate(gemm_type, m, clock))
                        for step, sec in times.items():
                            bound = 3.0 * n * m * m
                            ratio = sec / (bound / (rate * 1e9))
                            rows.append((n, m, t, label, dt, step, sec, bound / sec / 1e9, ratio))
                            print(
                                f"{n:>7} {m:>5} {t:>3} {label:>9} {dt:>8} {step:>14} "
                                f"{sec:8.2f} {bound / sec / 1e9:8.1f} {ratio:6.2f} {rate:6.1f}",
                                flush=True,
                            )
                        gc.collect()
    for label in sorted({r[3] for r in rows} - {"current"}):
        print(f"\nspeed-up of the current code over {label} (same n, m, threads, step)")
        base = {(r[0], r[1], r[2], r[5]): r[6] for r in rows if r[3] == label}
        for r in rows:
            key = (r[0], r[1], r[2], r[5])
            if r[3] == "current" and key in base:
                print(f"  n={r[0]} m={r[1]} thr={r[2]} {r[4]} {r[5]}: {base[key] / r[6]:.2f}x")


if __name__ == "__main__":
    main()
