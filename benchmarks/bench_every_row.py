"""Cost of M-steps on every row (issue 11, item 4): one DTC NLL + gradient at the paper's sizes.

Times one evaluation of :func:`greedygp.dtc.negative_log_likelihood` (process CPU
seconds, one BLAS thread) for

* SARCOS size: real SARCOS DoF 1 (n = 13,922, d = 21), an active set of ``m``
  grown by ME at fixed hyperparameters;
* PR2 size: synthetic 21-D data with n = 517,783 rows and a random active set
  (the cost does not depend on which points are active),

in float64 and float32, plus the GEMM rate of the same run, and prints the
projection of a paper run from those numbers (see docs/benchmarks.md,
"Every-row M-steps"): the incremental schedule's ``T`` M-steps run at
``m_t = t m / T`` and an evaluation costs ``~ m_t^2``, so the M-steps of a fit cost
``evals_per_m_step * sum_t (t / T)^2 * t_eval(m)``.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_every_row.py --evals-per-m-step 6
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_description  # noqa: E402
from bench_roofline import gemm_rate, synthetic  # noqa: E402

from greedygp import criteria, dtc, em  # noqa: E402
from greedygp.kernels import Hyperparameters  # noqa: E402


def time_nll(X, y, active, hyp, dtype: str) -> float:
    start = time.process_time()
    dtc.negative_log_likelihood(hyp.to_vector(), X, y, active, dtype=dtype)
    return time.process_time() - start


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sarcos-m", type=int, default=2000)
    parser.add_argument("--pr2-n", type=int, default=517_783)
    parser.add_argument("--pr2-m", type=int, default=1000)
    parser.add_argument("--n-em-iter", type=int, default=10)
    parser.add_argument("--evals-per-m-step", type=float, default=6.0)
    parser.add_argument("--skip", default="", help="comma-separated: sarcos, pr2, float64")
    args = parser.parse_args(argv)
    skip = set(args.skip.split(","))
    print(machine_description())
    dtypes = [dt for dt in ("float32", "float64") if dt not in skip]
    T = args.n_em_iter
    schedule = sum((t / T) ** 2 for t in range(1, T + 1))
    print(f"incremental schedule factor sum_t (t/T)^2 = {schedule:.3f} (T = {T})")
    cases = []
    if "sarcos" not in skip:
        from greedygp.datasets import load_sarcos

        ds = load_sarcos("real")
        X = (ds.X_train - ds.X_train.mean(0)) / ds.X_train.std(0)
        y0 = ds.Y_train[:, 0]
        y = (y0 - y0.mean()) / y0.std()
        d = X.shape[1]
        hyp = Hyperparameters.from_values(np.sqrt(d), 1.0, 0.01, d)
        state = dtc.DTCState(X, y, hyp, args.sarcos_m, track_u2=False)
        em.grow(state, criteria.Selector("me", rng=np.random.default_rng(0)), args.sarcos_m, 32)
        cases.append(("SARCOS real", X, y, state.active_set.copy(), hyp))
        del state
    if "pr2" not in skip:
        X, y = synthetic(args.pr2_n, 21)
        hyp = Hyperparameters.from_values(np.sqrt(21), 1.0, 0.01, 21)
        active = np.random.default_rng(0).choice(args.pr2_n, args.pr2_m, replace=False)
        cases.append(("PR2 size (synthetic)", X, y, active, hyp))
    for name, X, y, active, hyp in cases:
        n, m = X.shape[0], active.size
        for dt in dtypes:
            rate = gemm_rate(np.dtype(dt).type, m, time.process_time)
            sec = time_nll(X, y, active, hyp, dt)
            m_steps = args.evals_per_m_step * schedule * sec
            print(
                f"{name}: n={n} m={m} {dt}: one NLL + gradient {sec:.1f} CPU s "
                f"({4 * n * m * m / sec / 1e9:.1f} GFLOP/s on 4 n m^2; GEMM {rate:.1f}); "
                f"{T} incremental M-steps x {args.evals_per_m_step:g} evaluations: "
                f"{m_steps:.0f} CPU s = {m_steps / 60:.1f} min per output",
                flush=True,
            )


if __name__ == "__main__":
    main()
