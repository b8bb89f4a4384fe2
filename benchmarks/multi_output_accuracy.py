"""Shared-kernel multi-output model against independent models: accuracy and fit time.

For each data set, fits ``SparseGPRegressor(multi_output="independent")`` (7 models)
and ``multi_output="shared"`` (one model for the 7 outputs) with the same settings,
and reports the test NMSE per DoF (published split, and for SARCOS also the test rows
that are not training rows) and the fit's CPU seconds (``time.process_time`` on one
BLAS thread, so that a loaded machine changes the numbers little). Each (data set,
model) result is written to ``OUT/<name>-<model>.json`` as soon as it is done, and
a rerun skips the ones already there (resume after an interruption).

With ``--cost M`` it instead times, on real SARCOS (all rows, fixed hyperparameters,
one BLAS thread, CPU seconds), the two kernels of a fit for ``m = M`` active points:
one NLL + gradient evaluation and the greedy growth to ``M`` (blocks of 32), for one
output (:mod:`greedygp.dtc`) and for the shared model of all 7 outputs, and prints
their ratio (the target: a 7-output fit at most 2x one output).

Usage::

    OPENBLAS_NUM_THREADS=1 python benchmarks/multi_output_accuracy.py \\
        --m 500 --out results/multi_output [--datasets sarcos-real sarcos-sl ...]
    OPENBLAS_NUM_THREADS=1 python benchmarks/multi_output_accuracy.py --cost 500
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_description  # noqa: E402

from greedygp import SparseGPRegressor  # noqa: E402
from greedygp.datasets import (  # noqa: E402
    Dataset,
    deduplicate_test,
    load_barrett,
    load_sarcos,
    nmse,
)

PR2_DIR = Path(__file__).resolve().parents[1] / "results" / "pr2-measured-100k"


def load_pr2(n_train: int = 20000, n_test: int = 5000) -> Dataset:
    """The simulated PR2 arm's measured rows (examples/pr2, ``--train-on measured``).

    Inputs ``[q, qd, qdd]`` (21), targets the 7 joint torques, from
    ``results/pr2-measured-100k/data_{train,test}.npz`` (written by
    ``python -m examples.pr2.run``); random rows (seed 0) to keep the run short.
    """
    rng = np.random.default_rng(0)
    parts = []
    for split, size in (("train", n_train), ("test", n_test)):
        with np.load(PR2_DIR / f"data_{split}.npz") as f:
            X = np.hstack([f["q_meas"], f["qd_meas"], f["qdd_meas"]])
            Y = np.asarray(f["tau_meas"])
        rows = rng.choice(X.shape[0], size=min(size, X.shape[0]), replace=False)
        parts += [X[rows], Y[rows]]
    return Dataset(f"pr2-measured-{n_train // 1000}k", *parts, str(PR2_DIR))


LOADERS = {
    "sarcos-real": lambda: load_sarcos("real"),
    "sarcos-sl": lambda: load_sarcos("sl"),
    "barrett-real": lambda: load_barrett("real"),
    "barrett-sl": lambda: load_barrett("sl"),
    "pr2": load_pr2,
}


def run_one(name: str, mode: str, args: argparse.Namespace) -> dict:
    data = LOADERS[name]()
    model = SparseGPRegressor(
        n_active=args.m,
        batch_size=args.batch_size,
        n_em_iter=args.em,
        optimize_max_samples=args.m_step_rows,
        multi_output=mode,
        blas_threads=1,
        random_state=args.seed,
    )
    cpu0, wall0 = time.process_time(), time.perf_counter()
    model.fit(data.X_train, data.Y_train)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    result = {
        "dataset": name,
        "model": mode,
        "m": args.m,
        "batch_size": args.batch_size,
        "n_em_iter": args.em,
        "m_step_max_samples": args.m_step_rows,
        "seed": args.seed,
        "fit_cpu_s": cpu,
        "fit_wall_s": wall,
        "n_active": model.n_active_.tolist(),
        "nmse": np.atleast_1d(nmse(data.Y_test, model.predict(data.X_test))).tolist(),
    }
    if name.startswith("sarcos"):
        Xt, Yt = deduplicate_test(data.X_train, data.X_test, data.Y_test)
        result["nmse_unseen"] = np.atleast_1d(nmse(Yt, model.predict(Xt))).tolist()
        result["n_unseen"] = int(Xt.shape[0])
    return result


def cost(m: int, repeats: int = 3) -> None:
    """CPU seconds of one output's NLL + gradient and growth against the shared model's."""
    from greedygp import criteria, dtc, em, multi_output
    from greedygp.kernels import Hyperparameters

    data = load_sarcos("real")
    X = (data.X_train - data.X_train.mean(0)) / data.X_train.std(0)
    Y = (data.Y_train - data.Y_train.mean(0)) / data.Y_train.std(0)
    n, d = X.shape
    k = Y.shape[1]
    ell = np.full(d, np.log(np.sqrt(d)))
    single = Hyperparameters(ell, 0.0, np.log(0.1))
    shared = multi_output.SharedHyperparameters(ell, np.zeros(k), np.full(k, np.log(0.1)))
    active = np.random.default_rng(0).choice(n, size=m, replace=False)

    def best(fn) -> float:
        times = []
        for _ in range(repeats):
            t0 = time.process_time()
            fn()
            times.append(time.process_time() - t0)
        return min(times)

    rng = np.random.default_rng(0)
    rows = [
        ("NLL + gradient", best(lambda: dtc.negative_log_likelihood(
            single.to_vector(), X, Y[:, 0], active)),
         best(lambda: multi_output.negative_log_likelihood(shared.to_vector(), X, Y, active))),
        ("growth to m (B = 32, ME)", best(lambda: em.grow(
            dtc.DTCState(X, Y[:, 0], single, m, track_u2=False),
            criteria.Selector("me", rng=rng), m, 32)),
         best(lambda: _grow_shared(multi_output.SharedDTCState(X, Y, shared, m), m, rng))),
    ]  # fmt: skip
    print(f"SARCOS real, n = {n}, d = {d}, k = {k}, m = {m}; CPU seconds, best of {repeats}")
    for name, one, all_k in rows:
        print(f"{name:26s} one output {one:7.2f} s   shared {k} outputs {all_k:7.2f} s   "
              f"ratio {all_k / one:5.2f}")  # fmt: skip


def _grow_shared(state, m: int, rng: np.random.Generator) -> None:
    from greedygp.multi_output import select_block

    while state.m < m:
        block = select_block(state, "me", min(32, m - state.m), rng)
        if block.size == 0:
            return
        state.insert(block)


def table(out: Path) -> None:
    """The results under ``out`` as a markdown table (docs/multi_output.md)."""
    results = [json.loads(p.read_text()) for p in sorted(out.glob("*.json"))]
    order = {name: i for i, name in enumerate(LOADERS)}
    results.sort(key=lambda r: (order[r["dataset"]], r["model"] != "independent", r["m"]))
    print("| data | model | m | fit CPU s | mean NMSE | unseen | NMSE per DoF 1-7 |")
    print("|---|---|---:|---:|---:|---:|---|")
    for r in results:
        unseen = f"{np.mean(r['nmse_unseen']):.4f}" if "nmse_unseen" in r else "-"
        per_dof = " ".join(f"{v:.4f}" for v in r["nmse"])
        print(f"| {r['dataset']} | {r['model']} | {r['m']} | {r['fit_cpu_s']:.1f} | "
              f"{np.mean(r['nmse']):.4f} | {unseen} | {per_dof} |")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", nargs="+", default=list(LOADERS), choices=list(LOADERS))
    parser.add_argument("--m", type=int, default=500)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--em", type=int, default=10)
    parser.add_argument("--m-step-rows", type=int, default=5000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/multi_output")
    parser.add_argument("--cost", type=int, default=None, metavar="M")
    parser.add_argument(
        "--modes", nargs="+", default=["independent", "shared"], choices=["independent", "shared"]
    )
    parser.add_argument("--table", action="store_true", help="print the results as markdown")
    args = parser.parse_args()
    if args.table:
        table(Path(args.out))
        return
    if args.cost is not None:
        print(machine_description(), flush=True)
        with threadpool_limits(limits=1, user_api="blas"):
            cost(args.cost)
        return
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(machine_description(), flush=True)
    for name in args.datasets:
        for mode in args.modes:
            path = out / f"{name}-{mode}-m{args.m}.json"
            if path.exists():
                result = json.loads(path.read_text())
            else:
                with threadpool_limits(limits=1, user_api="blas"):
                    result = run_one(name, mode, args)
                path.write_text(json.dumps(result, indent=1))
            print(
                f"{name:13s} {mode:11s} m={args.m} cpu={result['fit_cpu_s']:8.1f}s "
                f"mean NMSE={np.mean(result['nmse']):.4f} "
                + " ".join(f"{v:.4f}" for v in result["nmse"]),
                flush=True,
            )


if __name__ == "__main__":
    main()
