"""Threads: defaults against ``blas_threads=1``, and ``n_jobs`` for multi-output fits (issue 11).

Wall time of the same fit (real SARCOS, first ``--n`` training rows, ``--m``
active points, ``--em`` EM steps, ME) under:

* ``default``: every threading parameter at its default;
* ``blas1``: ``blas_threads=1``;
* ``jobs``: ``n_jobs=-1`` (for one output, the second core runs the M-steps' row shards);
* ``jobs-float32``: ``n_jobs=-1, dtype="float32"`` (not for the shared model);
* ``baseline-default`` / ``baseline-blas1`` / ``baseline-jobs``: the code of ``--baseline-src`` (a
  ``src/greedygp`` directory of another commit), same fits.

for one output and for all 7, with ``B = 1`` and ``B = 32``. ``--model shared`` fits
``multi_output="shared"`` instead (one fit for all outputs), ``--model fitc``
:class:`greedygp.FITCRegressor` with ``--fitc-steps`` evaluations (``B`` and ``--em``
do not apply). Configurations are
interleaved and repeated ``--repeats`` times; the median is reported.

    python benchmarks/bench_threads.py --baseline-src /tmp/h8_baseline/src/greedygp

Two probes behind the numbers (each instead of the fits above):

* ``--phases``: one NLL + gradient, a B = 32 selection and a rebuild on one and on
  two BLAS threads, at the ``(n, m)`` sizes of ``--phase-sizes`` (random 21-D data, a
  random active set; best of two per thread count): where the pool starts to pay
  (``greedygp._parallel.POOL_MIN_WORK``).
* ``--processes``: outputs 0 and 1 each alone, then both at once as two processes
  (``blas_threads=1`` each): how much two fits slow each other with no GIL shared.
* ``--gil``: throughput of the same call from two Python threads against one (one
  BLAS thread each), for a GEMM (numpy) and for scipy's f2py BLAS/LAPACK wrappers that
  the fit calls; a wrapper that holds the GIL stays near 1x, which caps ``n_jobs``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_description  # noqa: E402
from bench_roofline import load_package  # noqa: E402

import greedygp  # noqa: E402
from greedygp.datasets import load_sarcos  # noqa: E402


def phases(sizes: list[tuple[int, int]]) -> None:
    """``--phases``: seconds per phase on one and on two BLAS threads."""
    from threadpoolctl import threadpool_limits

    from greedygp import criteria, dtc, em, kernels

    rng = np.random.default_rng(0)
    d = 21
    for n, m in sizes:
        X = rng.normal(size=(n, d))
        y = np.sin(X[:, 0]) + 0.1 * rng.normal(size=n)
        hyp = kernels.Hyperparameters.from_values(np.sqrt(d), 1.0, 0.01, d)
        active = rng.choice(n, m, replace=False)
        best: dict[int, np.ndarray] = {}
        for threads in (1, 2, 1, 2):
            with threadpool_limits(threads, user_api="blas"):
                t0 = time.perf_counter()
                dtc.negative_log_likelihood(hyp.to_vector(), X, y, active)
                t1 = time.perf_counter()
                state = dtc.DTCState(X, y, hyp, m, track_u2=False)
                em.grow(state, criteria.Selector("me", rng=np.random.default_rng(1)), m, 32)
                t2 = time.perf_counter()
                em.rebuild(state, hyp)
                t3 = time.perf_counter()
            row = np.array([t1 - t0, t2 - t1, t3 - t2])
            best[threads] = np.minimum(best.get(threads, row), row)
        for threads, (nll, grow, rebuild) in best.items():
            print(f"n={n} m={m} threads={threads}: nll+grad {nll:.3f} s, grow B=32 {grow:.3f} s,"
                  f" rebuild {rebuild:.3f} s", flush=True)
        gain = best[1] / best[2]
        print(f"n={n} m={m} two threads / one: nll+grad {gain[0]:.2f}x, grow {gain[1]:.2f}x, "
              f"rebuild {gain[2]:.2f}x", flush=True)


def gil(seconds: float = 2.0) -> None:
    """``--gil``: calls per second from two Python threads over one (one BLAS thread)."""
    from concurrent.futures import ThreadPoolExecutor

    from scipy.linalg import blas, lapack, solve_triangular
    from threadpoolctl import threadpool_limits

    m, c = 600, 4096
    rng = np.random.default_rng(0)
    A = rng.random((m, m))
    spd = A @ A.T + m * np.eye(m)
    L = np.linalg.cholesky(spd)
    Lf, R = np.asfortranarray(L), rng.random((m, c))
    big = rng.random((1500, 1500))
    calls = {
        "numpy matmul [600,600] x [600,4096]": lambda: L @ R,
        "numpy matmul [1500,1500]^2": lambda: big @ big,
        "numpy exp [600,4096]": lambda: np.exp(R),
        "scipy solve_triangular": lambda: solve_triangular(L, R, lower=True),
        "scipy blas.dtrsm": lambda: blas.dtrsm(1.0, Lf, R, lower=1),
        "scipy blas.dsyrk": lambda: blas.dsyrk(1.0, R),
        "scipy lapack.dpotrf": lambda: lapack.dpotrf(spd),
    }

    def rate(call) -> float:
        count, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            call()
            count += 1
        return count / (time.perf_counter() - start)

    with threadpool_limits(1, user_api="blas"):
        for name, call in calls.items():
            one = rate(call)
            with ThreadPoolExecutor(2) as pool:
                two = sum(f.result() for f in [pool.submit(rate, call) for _ in range(2)])
            print(f"{name:38s} two threads / one: {two / one:.2f}x", flush=True)


_ONE_FIT = """
import sys, time, greedygp
from greedygp.datasets import load_sarcos
n, m, em, batch, j = (int(v) for v in sys.argv[1:])
data = load_sarcos("real")
start = time.perf_counter()
greedygp.SparseGPRegressor(n_active=m, batch_size=batch, n_em_iter=em, random_state=0,
                           blas_threads=1).fit(data.X_train[:n], data.Y_train[:n, j])
print(f"output {j}: {time.perf_counter() - start:.2f} s", flush=True)
"""


def processes(n: int, m: int, em: int, batch: int) -> None:
    """``--processes``: outputs 0 and 1 alone, then as two processes at the same time."""
    import subprocess

    def run(outputs: list[int]) -> tuple[float, list[str]]:
        start = time.perf_counter()
        children = [
            subprocess.Popen([sys.executable, "-c", _ONE_FIT, str(n), str(m), str(em),
                              str(batch), str(j)], stdout=subprocess.PIPE, text=True)
            for j in outputs
        ]
        lines = [child.communicate()[0].strip() for child in children]
        return time.perf_counter() - start, lines

    print(f"n={n} m={m} n_em_iter={em} B={batch}, blas_threads=1 per process", flush=True)
    for label, outputs in [("alone", [0]), ("alone", [1]), ("two processes", [0, 1])]:
        wall, lines = run(outputs)
        print(f"{label}: wall {wall:.2f} s; {'; '.join(lines)}", flush=True)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--n", type=int, default=6000)
    parser.add_argument("--m", type=int, default=300)
    parser.add_argument("--em", type=int, default=3)
    parser.add_argument("--batch", default="1,32")
    parser.add_argument("--outputs", default="1,7")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--baseline-src", type=Path, default=None)
    parser.add_argument("--model", choices=("dtc", "shared", "fitc"), default="dtc")
    parser.add_argument("--fitc-steps", type=int, default=30)
    parser.add_argument("--configs", default=None,
                        help="comma-separated subset of the configurations (default: all)")
    parser.add_argument("--phases", action="store_true",
                        help="time the phases on one and two BLAS threads instead")
    parser.add_argument("--phase-sizes", default="6000x300,20000x1000,100000x1000",
                        help="n x m sizes for --phases")
    parser.add_argument("--processes", action="store_true",
                        help="two fits as two processes against each alone instead")
    parser.add_argument("--gil", action="store_true",
                        help="calls from two Python threads against one instead")
    args = parser.parse_args(argv)
    print(machine_description(), flush=True)
    if args.phases:
        phases([tuple(int(v) for v in size.split("x")) for size in args.phase_sizes.split(",")])
        return
    if args.gil:
        gil()
        return
    if args.processes:
        processes(args.n, args.m, args.em, int(args.batch.split(",")[-1]))
        return
    data = load_sarcos("real")
    X, Y = data.X_train[: args.n], data.Y_train[: args.n]
    base = None
    if args.baseline_src is not None:
        base = load_package(args.baseline_src.resolve(), "greedygp_baseline")
    print(f"model {args.model}: n={args.n} m={args.m} n_em_iter={args.em} "
          f"fitc_steps={args.fitc_steps}, median of {args.repeats}")
    print(f"{'outputs':>7} {'B':>3} {'config':>17} {'wall s':>8} {'vs blas1':>8}")
    for k in [int(v) for v in args.outputs.split(",")]:
        for batch in [int(v) for v in args.batch.split(",")]:
            common: dict = dict(n_active=args.m, random_state=0)
            name = "FITCRegressor" if args.model == "fitc" else "SparseGPRegressor"
            if args.model == "fitc":
                common["n_steps"] = args.fitc_steps
            else:
                common.update(batch_size=batch, n_em_iter=args.em)
            if args.model == "shared":
                common["multi_output"] = "shared"
            current = getattr(greedygp, name)
            configs = {
                "default": (current, {}),
                "blas1": (current, {"blas_threads": 1}),
                "jobs": (current, {"n_jobs": -1}),
            }
            if args.model != "shared":  # the shared model is float64 only
                configs["jobs-float32"] = (current, {"n_jobs": -1, "dtype": "float32"})
            if base is not None:
                baseline = getattr(base, name)
                configs["baseline-default"] = (baseline, {})
                configs["baseline-blas1"] = (baseline, {"blas_threads": 1})
                configs["baseline-jobs"] = (baseline, {"n_jobs": -1})
            if args.configs is not None:
                wanted = set(args.configs.split(",")) | {"blas1"}  # blas1 is the reference
                configs = {name: c for name, c in configs.items() if name in wanted}
            times: dict[str, list[float]] = {name: [] for name in configs}
            predictions: dict[str, object] = {}
            for _ in range(args.repeats):
                for name, (cls, extra) in configs.items():
                    start = time.perf_counter()
                    model = cls(**common, **extra).fit(X, Y[:, :k] if k > 1 else Y[:, 0])
                    times[name].append(time.perf_counter() - start)
                    predictions[name] = model.predict(data.X_test)
                    print(f"  [{name}: {times[name][-1]:.2f} s]", file=sys.stderr, flush=True)
            ref = statistics.median(times["blas1"])
            truth = data.Y_test[:, :k]
            for name, values in times.items():
                med = statistics.median(values)
                same = (predictions[name] == predictions["blas1"]).all()
                guess = np.asarray(predictions[name]).reshape(truth.shape)
                nmse = float(np.mean(((truth - guess) ** 2).mean(axis=0) / truth.var(axis=0)))
                print(f"{k:>7} {batch:>3} {name:>17} {med:8.2f} {med / ref:8.2f}"
                      f"  mean NMSE {nmse:.6f}  predictions == blas1's: {bool(same)}",
                      flush=True)


if __name__ == "__main__":
    main()
