"""Fit time and test NMSE of every selection criterion, B = 1 vs. B = 32 (issue 2).

On the real SARCOS data (n = 13,922, d = 21; first DoF by default) for
m = 200 ... 2000, every criterion and batch sizes 1 and 32, this prints one row
per (m, B, criterion): fit time, its ratio to ``random`` at the same m and B
(measured in the same run), test NMSE on the published split and on the
de-duplicated test rows, and for B = 32 the speed-up over B = 1 and the NMSE change.

Two modes:

* ``--n-em-iter 0`` (default): fixed hyperparameters, learned once per DoF
  beforehand, so the numbers isolate active-set selection (DESIGN §2's measurement);
* ``--n-em-iter 10``: the full fit with generalized EM, as a user would run it.

Fit times are recorded as wall time and as process CPU time; the ratios use CPU
time, which on a shared machine run with ``OPENBLAS_NUM_THREADS=1`` is barely
disturbed by other jobs (wall time is, badly).

Regenerate the table in docs/benchmarks.md::

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_criteria.py --out results/bench_criteria
    python benchmarks/bench_criteria.py --n-em-iter 10 --m 1000 --out results/bench_criteria_em
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import time
from pathlib import Path

import numpy as np
from _common import machine_description
from tqdm import tqdm

import greedygp
from greedygp.datasets import deduplicate_test, load_sarcos, nmse


def learn_hyperparameters(X, y, seed: int) -> dict:
    """Hyperparameters from a quick EM on a random active set (m = 300, B = 50)."""
    model = greedygp.SparseGPRegressor(
        n_active=300,
        criterion="random",
        batch_size=50,
        n_em_iter=8,
        m_step_iter=10,
        random_state=seed,
    ).fit(X, y)
    return {k: np.asarray(v).tolist() for k, v in model.hyperparameters_[0].items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", choices=("real", "sl"), default="real")
    parser.add_argument("--dof", type=int, default=0, help="output column (default 0)")
    parser.add_argument("--m", default="200,500,1000,2000", help="active-set sizes")
    parser.add_argument("--batch", default="1,32", help="batch sizes")
    parser.add_argument("--criteria", default="random,me,ig,cs,variance,sb")
    parser.add_argument("--n-em-iter", type=int, default=0)
    parser.add_argument("--max-train", type=int, default=None, help="subsample training rows")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/bench_criteria")
    parser.add_argument("--hyperparameters", help="JSON of fixed hyperparameters to reuse")
    parser.add_argument("--from-csv", help="only print the table of an earlier (partial) run")
    args = parser.parse_args()
    if args.from_csv:
        with open(args.from_csv, newline="") as handle:
            rows = [
                {k: (float(v) if k not in ("criterion",) else v) for k, v in row.items()}
                for row in csv.DictReader(handle)
            ]
        for row in rows:
            row["m"], row["batch_size"] = int(row["m"]), int(row["batch_size"])
        report(rows, Path(args.out))
        return

    print(machine_description())
    ds = load_sarcos(args.data)
    if args.max_train:
        ds = ds.subsample_train(args.max_train, seed=args.seed)
    X, y = ds.X_train, ds.Y_train[:, args.dof]
    Xt, yt = ds.X_test, ds.Y_test[:, args.dof]
    Xd, yd = deduplicate_test(X, Xt, yt)
    print(
        f"data: {ds.name} DoF {args.dof + 1}: {X.shape[0]} train x {X.shape[1]}, "
        f"{Xt.shape[0]} test ({Xd.shape[0]} not in the training set)"
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fixed = {}
    if args.n_em_iter == 0 and args.hyperparameters:
        hyp = json.loads(Path(args.hyperparameters).read_text())
        fixed = {
            "lengthscale": np.array(hyp["lengthscale"]),
            "signal_var": hyp["signal_var"],
            "noise_var": hyp["noise_var"],
        }
        print(f"fixed hyperparameters from {args.hyperparameters}")
    elif args.n_em_iter == 0:
        start = time.perf_counter()
        hyp = learn_hyperparameters(X, y, args.seed)
        fixed = {
            "lengthscale": np.array(hyp["lengthscale"]),
            "signal_var": hyp["signal_var"],
            "noise_var": hyp["noise_var"],
        }
        print(
            f"fixed hyperparameters learned in {time.perf_counter() - start:.1f} s "
            f"(random m=300, 8 EM steps): signal_var={hyp['signal_var']:.4g}, "
            f"noise_var={hyp['noise_var']:.4g}"
        )
        (out / "hyperparameters.json").write_text(json.dumps(hyp, indent=1))

    sizes = [int(v) for v in args.m.split(",")]
    batches = [int(v) for v in args.batch.split(",")]
    criteria = args.criteria.split(",")
    runs = [(m, b, c) for m in sizes for b in batches for c in criteria]
    rows = []
    partial = out / "results_partial.csv"
    for m, b, criterion in tqdm(runs, desc="fits", unit="fit"):
        model = greedygp.SparseGPRegressor(
            n_active=m,
            criterion=criterion,
            batch_size=b,
            n_em_iter=args.n_em_iter,
            random_state=args.seed,
            **fixed,
        )
        start, start_cpu = time.perf_counter(), time.process_time()
        model.fit(X, y)
        elapsed = time.perf_counter() - start
        cpu = time.process_time() - start_cpu
        rows.append(
            {
                "m": m,
                "batch_size": b,
                "criterion": criterion,
                "fit_time_s": elapsed,
                "cpu_time_s": cpu,
                "nmse": nmse(yt, model.predict(Xt)),
                "nmse_dedup": nmse(yd, model.predict(Xd)),
                "n_active": int(model.active_set_[0].size),
            }
        )
        # keep what has been measured if the run is cut short
        with partial.open("a" if len(rows) > 1 else "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            if len(rows) == 1:
                writer.writeheader()
            writer.writerow(rows[-1])
        tqdm.write(f"m={m} B={b} {criterion}: {elapsed:.2f} s, NMSE {rows[-1]['nmse']:.5f}")

    report(rows, out)
    print("load average at end: " + ", ".join(f"{v:.2f}" for v in os.getloadavg()))
    print(f"\nwrote {out / 'results.csv'}")


def report(rows: list[dict], out: Path) -> None:
    """Print the table with ratios and the issue's targets; write results.csv.

    Ratios use the process CPU time when it was recorded: on a shared machine with
    ``OPENBLAS_NUM_THREADS=1`` it is far less disturbed by other jobs than wall time.
    """
    key = "cpu_time_s" if "cpu_time_s" in rows[0] else "fit_time_s"
    print(f"times below: {key}")
    sizes = sorted({r["m"] for r in rows})
    batches = sorted({r["batch_size"] for r in rows})

    def find(m, b, c):
        return next(
            (r for r in rows if (r["m"], r["batch_size"], r["criterion"]) == (m, b, c)), None
        )

    header = (
        f"{'m':>5} {'B':>3} {'criterion':<9} {'time s':>8} {'/random':>8} {'NMSE':>9} "
        f"{'NMSE dedup':>10} {'B32 speedup':>11} {'dNMSE vs B1':>11}"
    )
    print("\n" + header)
    for r in rows:
        base = find(r["m"], r["batch_size"], "random")
        r["time_vs_random"] = r[key] / base[key] if base else float("nan")
        single = find(r["m"], 1, r["criterion"]) if r["batch_size"] != 1 else None
        r["speedup_vs_b1"] = single[key] / r[key] if single else float("nan")
        r["nmse_change_vs_b1"] = r["nmse"] / single["nmse"] - 1 if single else float("nan")
        print(
            f"{r['m']:>5} {r['batch_size']:>3} {r['criterion']:<9} {r[key]:>8.2f} "
            f"{r['time_vs_random']:>8.2f} {r['nmse']:>9.5f} {r['nmse_dedup']:>10.5f} "
            f"{r['speedup_vs_b1']:>11.2f} {r['nmse_change_vs_b1']:>+11.1%}"
        )
    with (out / "results.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)

    print("\ntargets (issue 2):")
    for m in sizes:
        for b in batches:
            me, rnd, sb = find(m, b, "me"), find(m, b, "random"), find(m, b, "sb")
            if me and rnd:
                print(f"  m={m} B={b}: me/random time {me[key] / rnd[key]:.2f} (target <= 1.15)")
            if me and sb:
                print(f"  m={m} B={b}: sb/me time {sb[key] / me[key]:.1f} (target >= 10)")
        me1, me32 = find(m, 1, "me"), find(m, 32, "me")
        if me1 and me32:
            print(
                f"  m={m}: me B=32 speed-up {me1[key] / me32[key]:.1f}x "
                f"(target >= 4 at m=1000), NMSE {me32['nmse'] / me1['nmse'] - 1:+.1%} "
                "(target within 2%)"
            )


if __name__ == "__main__":
    main()
