"""How fit time and memory grow with n (synthetic 21-D data, fixed hyperparameters).

For n = 10^5 ... 10^6 (``--n``), m = 1000 (``--m``) and ``batch_size`` 32, this
fits ``SparseGPRegressor(criterion="me", n_em_iter=0)`` with fixed hyperparameters
and prints the selection time, the time per inserted point, the peak resident
memory of the process and the size of ``V`` (``m * n`` doubles), plus one M-step
(the streamed NLL and gradient) timed at the final active set, so that users can
budget the full EM fit: roughly ``n_em_iter * m_step_iter * 1.3`` evaluations at
growing m.

    python benchmarks/bench_scaling.py --n 100000,300000,1000000
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np
from _common import machine_description

import greedygp
from greedygp.dtc import negative_log_likelihood


def synthetic(n: int, d: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A smooth 21-D regression problem: a sum of random ridge functions plus noise."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, d))
    W = rng.standard_normal((d, 8)) / np.sqrt(d)
    y = np.sin(X @ W).sum(axis=1) + 0.05 * rng.standard_normal(n)
    return X, y


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", default="100000,300000,1000000")
    parser.add_argument("--m", type=int, default=1000)
    parser.add_argument("--d", type=int, default=21)
    parser.add_argument("--batch-size", type=int, default=32)
    args = parser.parse_args()
    print(machine_description())
    print(
        f"\n{'n':>9} {'select s':>9} {'ms/point':>9} {'1 NLL+grad s':>13} "
        f"{'V GB':>6} {'peak RSS GB':>12}"
    )
    for n in (int(v) for v in args.n.split(",")):
        X, y = synthetic(n, args.d)
        model = greedygp.SparseGPRegressor(
            n_active=args.m,
            batch_size=args.batch_size,
            n_em_iter=0,
            lengthscale=np.sqrt(args.d),
            signal_var=float(np.var(y)),
            noise_var=0.01,
        )
        start = time.perf_counter()
        model.fit(X, y)
        select = time.perf_counter() - start
        Z = (X - model.x_mean_) / model.x_scale_
        theta = model.predictors_[0].hyperparameters.to_vector()
        y_std = (y - y.mean()) / y.std()
        start = time.perf_counter()
        negative_log_likelihood(theta, Z, y_std, model.active_set_[0])
        nll_time = time.perf_counter() - start
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        print(
            f"{n:>9} {select:>9.1f} {1e3 * select / args.m:>9.2f} {nll_time:>13.1f} "
            f"{8 * args.m * n / 1e9:>6.2f} {peak:>12.2f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
