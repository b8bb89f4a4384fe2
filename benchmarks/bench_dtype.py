"""float32 against float64: NMSE and fit time on the robot data sets (issue 11, item 3).

``--em`` (the measurement that matters): for every data set, DoF and ``m``, the
full fit (10 EM steps, M-steps on every row, blocks of ``--batch``) in float64 and
in float32, interleaved, one BLAS thread; ``dtype`` changes only the M-steps.
Without ``--em``: hyperparameters learned once in float64 (``--hyp-m`` active
points, 5 EM steps), then the active set grown with them fixed in both precisions
(which, selection being float64 in both, checks that nothing else changes). NMSE
is on the published test rows. Rows are appended to ``--out`` as they finish; a
rerun skips rows already there.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_dtype.py --em --datasets sarcos-real,\\
        barrett-real --m 1000 --out results/bench_dtype.csv
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_description  # noqa: E402

import greedygp  # noqa: E402
from greedygp.datasets import load_barrett, load_sarcos, nmse  # noqa: E402

LOADERS = {
    "sarcos-real": lambda: load_sarcos("real"),
    "sarcos-sl": lambda: load_sarcos("sl"),
    "barrett-real": lambda: load_barrett("real"),
    "barrett-sl": lambda: load_barrett("sl"),
}
FIELDS = ["dataset", "dof", "m", "mode", "dtype", "cpu_s", "wall_s", "nmse", "n_active"]


def done_rows(path: Path) -> set[tuple]:
    if not path.exists():
        return set()
    with path.open() as f:
        return {(r["dataset"], r["dof"], r["m"], r["mode"], r["dtype"]) for r in csv.DictReader(f)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--datasets", default="sarcos-real")
    parser.add_argument("--dofs", default="0,1,2,3,4,5,6")
    parser.add_argument("--m", default="1000,2000")
    parser.add_argument("--hyp-m", type=int, default=300)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--em", action="store_true", help="full fits with 10 EM steps")
    parser.add_argument("--out", type=Path, default=Path("results/bench_dtype.csv"))
    args = parser.parse_args(argv)
    print(machine_description(), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    done = done_rows(args.out)
    new_file = not args.out.exists()
    mode = "em" if args.em else "fixed"
    with args.out.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=FIELDS)
        if new_file:
            writer.writeheader()
        for name in args.datasets.split(","):
            data = LOADERS[name]()
            for dof in [int(v) for v in args.dofs.split(",")]:
                y, yt = data.Y_train[:, dof], data.Y_test[:, dof]
                hyp = None
                for m in [int(v) for v in args.m.split(",")]:
                    for dtype in ("float64", "float32"):
                        key = (name, str(dof), str(m), mode, dtype)
                        if key in done:
                            continue
                        if not args.em and hyp is None:
                            hyp = (
                                greedygp.SparseGPRegressor(
                                    n_active=args.hyp_m,
                                    batch_size=32,
                                    n_em_iter=5,
                                    random_state=0,
                                    blas_threads=1,
                                )
                                .fit(data.X_train, y)
                                .hyperparameters_[0]
                            )
                        params = dict(
                            n_active=m,
                            batch_size=args.batch,
                            random_state=0,
                            blas_threads=1,
                            dtype=dtype,
                        )
                        if not args.em:
                            params.update(n_em_iter=0, **hyp)
                        model = greedygp.SparseGPRegressor(**params)
                        cpu, wall = time.process_time(), time.perf_counter()
                        model.fit(data.X_train, y)
                        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
                        row = dict(
                            dataset=name,
                            dof=dof,
                            m=m,
                            mode=mode,
                            dtype=dtype,
                            cpu_s=f"{cpu:.2f}",
                            wall_s=f"{wall:.2f}",
                            nmse=f"{nmse(yt, model.predict(data.X_test)):.6g}",
                            n_active=int(model.n_active_[0]),
                        )
                        writer.writerow(row)
                        f.flush()
                        print(row, flush=True)


if __name__ == "__main__":
    main()
