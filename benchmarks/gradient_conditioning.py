"""Accuracy of the DTC NLL gradient on the ill-conditioned active sets ME picks.

The ``4 n m^2`` gradient (:func:`greedygp.dtc.negative_log_likelihood`) forms
``W_mn = A^-1 K_{I,.} - a alpha^T`` and ``W_mm = K_I^-1 - sn2 A^-1 - a a^T``, whose
terms grow as ``1 / lambda_min(K_I)`` and cancel; so its rounding error grows with
``cond(K_I)`` (an audit measured ``3e-6`` of ``max |g|`` at ``cond = 1e4`` and ``1.3e-3``
at ``2.6e10`` on small synthetic sets). This script measures it where it matters: it fits
``SparseGPRegressor`` (ME, blocks of 32, 3 EM steps on a 3,000-row subset) on one
DoF of a robot data set, then compares ``log_marginal_likelihood(theta,
eval_gradient=True)`` on all rows with central differences of the NLL value, at the
fitted ``theta`` and at ``theta + 0.1`` (where the gradient is far from 0), with two
step sizes (the value's own rounding limits the differences' accuracy).

    OPENBLAS_NUM_THREADS=1 python benchmarks/gradient_conditioning.py --m 1000
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_description  # noqa: E402

from greedygp import SparseGPRegressor  # noqa: E402
from greedygp.datasets import load_barrett, load_sarcos  # noqa: E402


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", default="sarcos-real",
                        choices=["sarcos-real", "sarcos-sl", "barrett-real", "barrett-sl"])
    parser.add_argument("--dof", type=int, default=0)
    parser.add_argument("--m", type=int, nargs="+", default=[1000])
    parser.add_argument("--steps", type=float, nargs="+", default=[1e-4, 1e-5])
    args = parser.parse_args(argv)
    print(machine_description())
    collection, kind = args.data.split("-")
    ds = (load_sarcos if collection == "sarcos" else load_barrett)(kind)
    X, y = ds.X_train, ds.Y_train[:, args.dof]
    print(f"{args.data} DoF {args.dof + 1}: n = {X.shape[0]}, d = {X.shape[1]}")
    for m in args.m:
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            est = SparseGPRegressor(n_active=m, batch_size=32, n_em_iter=3,
                                    optimize_max_samples=3000, random_state=0).fit(X, y)
        active = est.active_set_[0]
        hyp = est.predictors_[0].hyperparameters
        Z = est._train_data[0]
        eig = np.linalg.eigvalsh(hyp.kernel().evaluate(Z[active], Z[active]))
        print(f"\nm = {active.size} (fit {time.perf_counter() - start:.0f} s): eigenvalues of "
              f"K_I in [{eig[0]:.2e}, {eig[-1]:.2e}], cond {eig[-1] / eig[0]:.1e}")
        print(f"{'theta':>12} {'h':>7} {'max|g|':>10} {'max|g-fd|':>10} {'/ max|g|':>9} "
              f"{'worst rel':>9}")
        for shift in (0.0, 0.1):
            theta = est.theta_ + shift
            _, grad = est.log_marginal_likelihood(theta, eval_gradient=True)
            for h in args.steps:
                fd = np.array([
                    (est.log_marginal_likelihood(theta + h * e)
                     - est.log_marginal_likelihood(theta - h * e)) / (2 * h)
                    for e in np.eye(theta.size)
                ])
                err = np.abs(grad - fd)
                worst = np.max(err / np.maximum(np.abs(fd), 1e-300))
                label = "fitted" if shift == 0 else f"fitted+{shift}"
                print(f"{label:>12} {h:7.0e} {np.abs(grad).max():10.3e} {err.max():10.3e} "
                      f"{err.max() / np.abs(grad).max():9.1e} {worst:9.1e}")


if __name__ == "__main__":
    main()
