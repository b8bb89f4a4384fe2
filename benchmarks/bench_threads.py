"""Threads: defaults against ``blas_threads=1``, and ``n_jobs`` for multi-output fits (issue 11).

Wall time of the same fit (real SARCOS, first ``--n`` training rows, ``--m``
active points, ``--em`` EM steps, ME) under:

* ``default``: every threading parameter at its default;
* ``blas1``: ``blas_threads=1``;
* ``jobs``: ``n_jobs=-1`` (7 outputs only);
* ``baseline-default`` / ``baseline-blas1``: the code of ``--baseline-src`` (a
  ``src/greedygp`` directory of another commit), same fits.

for one output and for all 7, with ``B = 1`` and ``B = 32``. Configurations are
interleaved and repeated ``--repeats`` times; the median is reported.

    python benchmarks/bench_threads.py --baseline-src /tmp/h8_baseline/src/greedygp
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_description  # noqa: E402
from bench_roofline import load_package  # noqa: E402

import greedygp  # noqa: E402
from greedygp.datasets import load_sarcos  # noqa: E402


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--n", type=int, default=6000)
    parser.add_argument("--m", type=int, default=300)
    parser.add_argument("--em", type=int, default=3)
    parser.add_argument("--batch", default="1,32")
    parser.add_argument("--outputs", default="1,7")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--baseline-src", type=Path, default=None)
    args = parser.parse_args(argv)
    print(machine_description(), flush=True)
    data = load_sarcos("real")
    X, Y = data.X_train[: args.n], data.Y_train[: args.n]
    base = None
    if args.baseline_src is not None:
        base = load_package(args.baseline_src.resolve(), "greedygp_baseline")
    print(f"n={args.n} m={args.m} n_em_iter={args.em}, median of {args.repeats}")
    print(f"{'outputs':>7} {'B':>3} {'config':>17} {'wall s':>8} {'vs blas1':>8}")
    for k in [int(v) for v in args.outputs.split(",")]:
        for batch in [int(v) for v in args.batch.split(",")]:
            common = dict(n_active=args.m, batch_size=batch, n_em_iter=args.em, random_state=0)
            configs = {
                "default": (greedygp.SparseGPRegressor, {}),
                "blas1": (greedygp.SparseGPRegressor, {"blas_threads": 1}),
            }
            if k > 1:
                configs["jobs"] = (greedygp.SparseGPRegressor, {"n_jobs": -1})
            if base is not None:
                configs["baseline-default"] = (base.SparseGPRegressor, {})
                configs["baseline-blas1"] = (base.SparseGPRegressor, {"blas_threads": 1})
            times: dict[str, list[float]] = {name: [] for name in configs}
            for _ in range(args.repeats):
                for name, (cls, extra) in configs.items():
                    start = time.perf_counter()
                    cls(**common, **extra).fit(X, Y[:, :k] if k > 1 else Y[:, 0])
                    times[name].append(time.perf_counter() - start)
            ref = statistics.median(times["blas1"])
            for name, values in times.items():
                med = statistics.median(values)
                print(f"{k:>7} {batch:>3} {name:>17} {med:8.2f} {med / ref:8.2f}", flush=True)


if __name__ == "__main__":
    main()
