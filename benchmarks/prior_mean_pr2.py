"""Semi-parametric inverse dynamics on the simulated PR2: the GP with the nominal
rigid-body model as its prior mean (``prior_mean=``) against the plain GP.

Nguyen-Tuong & Peters (2010) put the GP on the residual of a rigid-body model.
This script collects training and test motions on the simulated arm
(``examples/pr2``: friction, armature, damping and a counterbalance that the
nominal model, with 10% mass errors, does not have), fits ``SparseGPRegressor``
on all seven torques with and without ``prior_mean = nominal rigid body``, and
prints the test NMSE per joint of: the nominal model alone, the plain GP and the
semi-parametric GP, against the measured torques (the PR2's sensing model) and
against the true inverse dynamics (the simulator's applied torque). A second test
set of faster motions (``--fast-scale``: the same random motions played faster)
shows what the prior mean is for: away from the training data the plain GP
reverts to the mean torque, the semi-parametric one to the rigid-body model.

Run (about 5 CPU-minutes at the defaults)::

    OPENBLAS_NUM_THREADS=1 .venv/bin/python -m benchmarks.prior_mean_pr2 \
        --out docs/prior_mean_pr2.csv
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import time
from pathlib import Path

import numpy as np

import greedygp
from examples.pr2.arm import build_arm, nominal_arm
from examples.pr2.collect import collect
from examples.pr2.learn import nominal_predict
from examples.pr2.sensing import SensingModel
from greedygp._machine import machine_info
from greedygp.datasets import nmse


def _commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n-train", type=int, default=20_000)
    parser.add_argument("--n-test", type=int, default=5_000)
    parser.add_argument("--n-active", type=int, default=300)
    parser.add_argument("--n-em-iter", type=int, default=5)
    parser.add_argument("--optimize-max-samples", "--m-step-max-samples",
                        dest="m_step_max_samples", type=int, default=5_000)
    parser.add_argument("--fast-scale", type=float, default=1.5,
                        help="episode-length divisor of the faster test motions")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="CSV of the NMSE table")
    args = parser.parse_args(argv)

    arm = build_arm()
    nominal = nominal_arm(arm)
    sensing = SensingModel()
    t0 = time.perf_counter()
    train = collect(arm, args.n_train, seed=args.seed, sensing=sensing, progress=False)
    tests = {
        "same motions": collect(arm, args.n_test, seed=args.seed + 1, sensing=sensing,
                                progress=False),
        f"{args.fast_scale:g}x faster": collect(
            arm, args.n_test, seed=args.seed + 2, sensing=sensing, progress=False,
            episode_s=10.0 / args.fast_scale,
        ),
    }
    collect_s = time.perf_counter() - t0

    def rigid_body(X: np.ndarray) -> np.ndarray:
        return nominal_predict(nominal, X)

    X, Y = train.inputs("measured"), train.targets("measured")
    models, fit_s = {}, {}
    for name, prior in (("GP", None), ("GP + rigid-body prior mean", rigid_body)):
        t0 = time.perf_counter()
        models[name] = greedygp.SparseGPRegressor(
            n_active=args.n_active,
            batch_size=16,
            n_em_iter=args.n_em_iter,
            optimize_max_samples=args.m_step_max_samples,
            blas_threads=1,
            random_state=args.seed,
            prior_mean=prior,
        ).fit(X, Y)
        fit_s[name] = time.perf_counter() - t0

    rows = []
    for test_name, test in tests.items():
        Xt = test.inputs("measured")
        predictions = {"nominal rigid body": rigid_body(Xt)}
        predictions.update({name: model.predict(Xt) for name, model in models.items()})
        for reference in ("measured", "truth"):
            target = test.targets(reference)
            for method, pred in predictions.items():
                scores = nmse(target, pred)
                rows.append({"test": test_name, "against": reference, "method": method,
                             **{f"j{j + 1}": float(v) for j, v in enumerate(scores)},
                             "mean": float(np.mean(scores))})

    print(json.dumps({
        "machine": machine_info(("numpy", "scipy", "mujoco", "greedygp")), "commit": _commit(),
        "config": vars(args) | {"out": str(args.out)},
        "collect_s": round(collect_s, 1), "fit_s": {k: round(v, 1) for k, v in fit_s.items()},
        "n_active_": {k: m.n_active_.tolist() for k, m in models.items()},
    }, indent=1))
    header = ["test", "against", "method", *[f"j{j}" for j in range(1, 8)], "mean"]
    print(" | ".join(header))
    for row in rows:
        print(" | ".join(f"{row[h]:.4f}" if isinstance(row[h], float) else row[h]
                         for h in header))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with args.out.open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=header)
            writer.writeheader()
            writer.writerows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
