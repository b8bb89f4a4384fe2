"""What checkpointed fits cost: the evaluation log's overhead and what a resume re-runs.

In one run, on one output of SARCOS (first rows of the training set; synthetic data
of the same shape if the files are absent):

1. **Log records** (:class:`greedygp.checkpoint.FileEvaluationLog`): seconds per
   appended record (one write, flush and fsync) and per replayed record (the scan
   when the log is opened plus the read), for a DTC record (``d + 2`` floats) and a
   FITC record with optimised pseudo-inputs (``m d + d + 2`` floats), over
   ``--records`` records; the FITC log is ``--records x 336 kB`` at m = 2000, d = 21.
2. **One FITC NLL + gradient** at ``--fitc-m`` on ``--fitc-n`` rows, the work one
   FITC record stands for, so that the log's cost is a ratio of it.
3. **A DTC fit** (``SparseGPRegressor``, ME, B = 1, ``--dtc-m`` active points,
   ``--n-em-iter`` M-steps on every one of ``--dtc-n`` rows, one BLAS thread) three
   ways: without a checkpoint (the baseline), with a new checkpoint (the logging
   overhead, as a ratio to the baseline) and refitted from the complete log (all
   evaluations replayed: what a resume re-runs, i.e. selection, rebuilds and the
   final state, as a share of the baseline fit).

Times are process CPU seconds (``time.process_time``) and wall seconds; on a loaded
machine read the CPU column and the ratios.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_checkpoint.py            # full
    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_checkpoint.py --quick    # < 3 min
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_description  # noqa: E402

import greedygp  # noqa: E402
from greedygp._optimize import Evaluation, argument_digest  # noqa: E402
from greedygp.checkpoint import FileEvaluationLog  # noqa: E402
from greedygp.fitc import fitc_nll_and_grad  # noqa: E402
from greedygp.kernels import Hyperparameters  # noqa: E402


def data(n: int, d: int = 21) -> tuple[np.ndarray, np.ndarray, str]:
    """The first ``n`` training rows of real SARCOS (torque 1), or synthetic ones."""
    try:
        from greedygp.datasets import load_sarcos

        ds = load_sarcos("real")
        return ds.X_train[:n], ds.Y_train[:n, 0], f"SARCOS real, first {n} rows, DoF 1"
    except (OSError, FileNotFoundError, ValueError):
        rng = np.random.default_rng(0)
        X = rng.standard_normal((n, d))
        y = np.sin(X @ rng.standard_normal(d) / np.sqrt(d)) + 0.1 * rng.standard_normal(n)
        return X, y, f"synthetic, {n} x {d}"


class Clock:
    """CPU and wall seconds since construction."""

    def __init__(self) -> None:
        self.cpu, self.wall = time.process_time(), time.perf_counter()

    def stop(self) -> tuple[float, float]:
        return time.process_time() - self.cpu, time.perf_counter() - self.wall


def time_log(directory: Path, n_floats: int, records: int) -> dict[str, float]:
    """Per-record append and replay seconds (CPU, wall) of a log of ``records`` records."""
    path = directory / f"log_{n_floats}.log"
    rng = np.random.default_rng(0)
    gradient = rng.standard_normal(n_floats)
    digests = [argument_digest(np.array([float(i)])) for i in range(records)]
    clock = Clock()
    with FileEvaluationLog(path, {"bench": n_floats}) as log:
        for digest in digests:
            log.append(digest, Evaluation(1.0, gradient, state={"work": "float64"}))
    append_cpu, append_wall = clock.stop()
    size = path.stat().st_size
    clock = Clock()
    with FileEvaluationLog(path, {"bench": n_floats}) as log:
        for digest in digests:
            if log.next(digest) is None:
                raise RuntimeError("the benchmark log did not replay")
    replay_cpu, replay_wall = clock.stop()
    path.unlink()
    return {"bytes": size / records, "append_cpu": append_cpu / records,
            "append_wall": append_wall / records, "replay_cpu": replay_cpu / records,
            "replay_wall": replay_wall / records, "total_replay_wall": replay_wall,
            "total_bytes": size}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--records", type=int, default=650, help="records per timed log")
    p.add_argument("--fitc-m", type=int, default=2000)
    p.add_argument("--fitc-n", type=int, default=4000, help="rows of the timed FITC evaluation")
    p.add_argument("--dtc-n", type=int, default=10000)
    p.add_argument("--dtc-m", type=int, default=500)
    p.add_argument("--n-em-iter", type=int, default=10)
    p.add_argument("--batch-size", type=int, default=1, help="DTC points inserted per block")
    p.add_argument("--skip-log", action="store_true", help="only part 3 (the DTC fit)")
    p.add_argument("--tmp", default=None, help="folder for the logs (default: the system's)")
    p.add_argument("--quick", action="store_true",
                   help="--records 200 --fitc-n 2500 --dtc-n 5000 --dtc-m 300 (< 3 min)")
    a = p.parse_args(argv)
    if a.quick:
        a.records, a.fitc_n, a.dtc_n, a.dtc_m = 200, 2500, 5000, 300
    print(machine_description(), flush=True)
    print(f"greedygp {greedygp.__version__}; clock: process CPU s and wall s", flush=True)
    work = Path(tempfile.mkdtemp(prefix="bench_checkpoint_", dir=a.tmp))
    try:
        X, y, source = data(max(a.fitc_n, a.dtc_n))
        if not a.skip_log:
            log_costs(a, work, X, y, source)
        dtc_resume_share(a, work, X[: a.dtc_n], y[: a.dtc_n], source)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def log_costs(a: argparse.Namespace, work: Path, X: np.ndarray, y: np.ndarray,
              source: str, d: int = 21) -> None:
    """Parts 1 and 2: the log's cost per record, and one FITC evaluation beside it."""
    print(f"\n1. log records ({a.records} per log, in {work})")
    print(f"{'record':>22} {'bytes':>9} {'append cpu':>11} {'append wall':>12} "
          f"{'replay cpu':>11} {'replay wall':>12}")
    logs = {}
    for name, n_floats in (("DTC d=21", d + 2), (f"FITC m={a.fitc_m} d=21",
                                                  a.fitc_m * d + d + 2)):
        r = time_log(work, n_floats, a.records)
        logs[name] = r
        print(f"{name:>22} {r['bytes']:9.0f} {1e3 * r['append_cpu']:9.2f}ms "
              f"{1e3 * r['append_wall']:10.2f}ms {1e3 * r['replay_cpu']:9.2f}ms "
              f"{1e3 * r['replay_wall']:10.2f}ms")
    fitc = logs[f"FITC m={a.fitc_m} d=21"]
    print(f"   the FITC log: {fitc['total_bytes'] / 1e6:.1f} MB, replayed in "
          f"{fitc['total_replay_wall']:.2f} s wall")

    Xs = (X - X.mean(0)) / X.std(0)
    ys = (y - y.mean()) / y.std()
    Xf, yf = Xs[: a.fitc_n], ys[: a.fitc_n]
    rng = np.random.default_rng(0)
    Z = Xf[rng.choice(a.fitc_n, size=min(a.fitc_m, a.fitc_n), replace=False)]
    hyp = Hyperparameters.from_values(np.full(d, np.sqrt(d)), 1.0, 0.01, d)
    clock = Clock()
    fitc_nll_and_grad(hyp, Z, Xf, yf)
    eval_cpu, eval_wall = clock.stop()
    print(f"\n2. one FITC NLL + gradient, m={Z.shape[0]}, n={a.fitc_n} ({source}): "
          f"{eval_cpu:.2f} s CPU, {eval_wall:.2f} s wall")
    print(f"   FITC record append / evaluation: {fitc['append_cpu'] / eval_cpu:.2e} (CPU), "
          f"{fitc['append_wall'] / eval_wall:.2e} (wall); replay / evaluation: "
          f"{fitc['replay_wall'] / eval_wall:.2e} (wall)")


def dtc_resume_share(a: argparse.Namespace, work: Path, X: np.ndarray, y: np.ndarray,
                     source: str) -> None:
    """Part 3: a DTC fit without, with and replayed from a checkpoint."""
    kwargs = dict(n_active=a.dtc_m, n_em_iter=a.n_em_iter, batch_size=a.batch_size,
                  random_state=0, blas_threads=1)
    print(f"\n3. DTC fit, ME, B={a.batch_size}, m={a.dtc_m}, {a.n_em_iter} EM on all "
          f"{X.shape[0]} rows ({source})")
    clock = Clock()
    base = greedygp.SparseGPRegressor(**kwargs).fit(X, y)
    base_cpu, base_wall = clock.stop()
    clock = Clock()
    logged = greedygp.SparseGPRegressor(checkpoint=work / "dtc", **kwargs).fit(X, y)
    log_cpu, log_wall = clock.stop()
    clock = Clock()
    replayed = greedygp.SparseGPRegressor(checkpoint=work / "dtc", **kwargs).fit(X, y)
    replay_cpu, replay_wall = clock.stop()
    same = all(np.array_equal(m.predict(X[:500]), base.predict(X[:500]))
               for m in (logged, replayed))
    stats = replayed.checkpoint_stats_[0]
    print(f"{'':>26} {'CPU s':>8} {'wall s':>8} {'CPU ratio':>10}")
    for name, cpu, wall in (("no checkpoint (baseline)", base_cpu, base_wall),
                            ("new checkpoint", log_cpu, log_wall),
                            ("refit from complete log", replay_cpu, replay_wall)):
        print(f"{name:>26} {cpu:8.2f} {wall:8.2f} {cpu / base_cpu:10.3f}")
    print(f"   {stats['replayed']} evaluations replayed, {stats['evaluated']} computed; "
          f"predictions equal to the baseline's: {same}")
    print(f"   selection, rebuilds and final state (what a resume re-runs): "
          f"{100 * replay_cpu / base_cpu:.1f} % of the fit's CPU time")


if __name__ == "__main__":
    main()
