"""SE-ARD against Matern-5/2-ARD (``kernel=``) on robot inverse dynamics: test NMSE per joint.

Friction makes joint torques less smooth functions of (q, dq, ddq) than the SE
kernel assumes; Matern-5/2 (twice differentiable) allows sharper bends. This script
fits :class:`greedygp.SparseGPRegressor` with each kernel on the same data, the same
seed and the same settings, one joint at a time, and records the test NMSE:

* ``sarcos-real``, ``sarcos-sl``: the IAS SARCOS splits (``../shared/data``), all 7
  joints; NMSE on the whole test set and on the test rows whose inputs are not
  training inputs (``Dataset.deduplicated``, docs/results.md);
* ``pr2-wrist``: the simulated PR2 of ``examples/pr2`` (Coulomb friction, armature,
  damping, sensing noise), the three wrist joints (forearm roll, wrist flex, wrist
  roll), trained on measured torques; NMSE against the measured and against the
  true torques of a fresh set of motions (``benchmarks/prior_mean_pr2.py``'s data);
* ``pr2-wrist-rb``: the same, with the nominal rigid-body model as ``prior_mean``
  (docs/prior_mean.md), so that the GP models the residual: mostly friction.

Each (data set, kernel, joint) is one line of ``--out`` (JSON lines), written when
it finishes; a rerun skips the lines already there, so the script resumes. Several
processes may work on one ``--out`` at once: each claims a fit by creating
``--out`` + ``.claims/<data>-<kernel>-<joint>`` first (delete that folder after an
interrupted run). ``--summary`` prints the Markdown table from one or more files.

Run (the docs/kernels.md configuration, one BLAS thread)::

    OPENBLAS_NUM_THREADS=1 nice -n 10 .venv/bin/python -m benchmarks.kernels_nmse \\
        --out results/kernels_nmse.jsonl
    .venv/bin/python -m benchmarks.kernels_nmse --out results/kernels_nmse.jsonl --summary
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import greedygp
from greedygp.datasets import load_sarcos, nmse

ROOT = Path(__file__).resolve().parents[1]
PR2_WRIST = (4, 5, 6)  # forearm_roll, wrist_flex, wrist_roll (examples/pr2/arm.py ARM_JOINTS)


def _commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True,
            cwd=ROOT,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _machine() -> str:
    return f"{platform.machine()} {os.cpu_count()} cores, {platform.platform()}"


def sarcos_tasks(kind: str):
    """(joint, X, y, tests, None) for the 7 SARCOS joints; tests: name -> (X_test, y_test)."""
    ds = load_sarcos(kind)
    dedup = ds.deduplicated()
    for j in range(ds.Y_train.shape[1]):
        tests = {"test": (ds.X_test, ds.Y_test[:, j]),
                 "test-dedup": (dedup.X_test, dedup.Y_test[:, j])}
        yield j, ds.X_train, ds.Y_train[:, j], tests, None


def _pr2_data(out: Path, n_train: int, n_test: int, seed: int) -> dict[str, dict]:
    """The PR2 train and test sets, each collected once and kept beside ``out``.

    A process collects each set it can claim and writes its ``.npz``; then it waits
    for both files, so that parallel workers fit the same data.
    """
    from examples.pr2.arm import build_arm
    from examples.pr2.collect import collect
    from examples.pr2.sensing import SensingModel

    paths = {}
    for role, n, motions in (("train", n_train, seed), ("test", n_test, seed + 1)):
        path = paths[role] = out.with_name(f"{out.stem}_pr2_{role}_{n}_{seed}.npz")
        if not path.exists() and _claim(out, "collect", role, n):
            data = collect(build_arm(), n, seed=motions, sensing=SensingModel(), progress=False)
            np.savez(path.with_suffix(".tmp.npz"), X=data.inputs("measured"),
                     Y=data.targets("measured"), Y_truth=data.targets("truth"))
            os.replace(path.with_suffix(".tmp.npz"), path)
    loaded = {}
    for role, path in paths.items():
        while not path.exists():
            time.sleep(10)
        with np.load(path) as stored:
            loaded[role] = {k: stored[k] for k in stored.files}
    return loaded


def pr2_tasks(out: Path, n_train: int, n_test: int, seed: int, rigid_body_prior: bool):
    """(joint, X, y, tests, prior_mean) for the PR2 wrist joints (examples/pr2's simulator)."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from examples.pr2.arm import build_arm, nominal_arm
    from examples.pr2.learn import nominal_predict

    data = _pr2_data(out, n_train, n_test, seed)
    train, test = data["train"], data["test"]
    nominal = nominal_arm(build_arm())
    for j in PR2_WRIST:

        def prior_mean(X: np.ndarray, j: int = j) -> np.ndarray:
            return nominal_predict(nominal, X)[:, j]

        tests = {"measured": (test["X"], test["Y"][:, j]),
                 "truth": (test["X"], test["Y_truth"][:, j])}
        yield j, train["X"], train["Y"][:, j], tests, (prior_mean if rigid_body_prior else None)


def fit_one(kernel: str, X: np.ndarray, y: np.ndarray, prior_mean, args: argparse.Namespace
            ) -> dict:
    start = time.process_time()
    model = greedygp.SparseGPRegressor(
        n_active=args.n_active,
        batch_size=args.batch_size,
        n_em_iter=args.n_em_iter,
        optimize_max_samples=args.optimize_max_samples,
        kernel=kernel,
        blas_threads=1,
        random_state=args.seed,
        prior_mean=prior_mean,
    ).fit(X, y)
    cpu_s = time.process_time() - start
    return {"model": model, "cpu_s": cpu_s}


def _finished(path: Path) -> set[tuple[str, str, int]]:
    if not path.exists():
        return set()
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return {(row["data"], row["kernel"], row["joint"]) for row in rows}


def _claim(out: Path, data: str, kernel: str, joint: int) -> bool:
    """Create this fit's claim file; False if another process has it."""
    claims = out.with_name(out.name + ".claims")
    claims.mkdir(parents=True, exist_ok=True)
    try:
        (claims / f"{data}-{kernel}-{joint}").open("x").close()
    except FileExistsError:
        return False
    return True


def run(args: argparse.Namespace) -> None:
    done = _finished(args.out)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    config = {k: v for k, v in vars(args).items() if k not in ("out", "summary", "datasets")}
    for data in args.datasets:
        if all((data, k, j) in done for k in args.kernels
               for j in (PR2_WRIST if data.startswith("pr2") else range(7))):
            continue
        if data.startswith("pr2"):
            tasks = pr2_tasks(args.out, args.pr2_n_train, args.pr2_n_test, args.seed,
                              data == "pr2-wrist-rb")
        else:
            tasks = sarcos_tasks(data.removeprefix("sarcos-"))
        for joint, X, y, tests, prior_mean in tasks:
            for kernel in args.kernels:
                if (data, kernel, joint) in _finished(args.out) or not _claim(
                        args.out, data, kernel, joint):
                    continue
                fitted = fit_one(kernel, X, y, prior_mean, args)
                model = fitted["model"]
                hyp = model.hyperparameters_[0]
                row = {
                    "data": data, "kernel": kernel, "joint": joint,
                    "n_train": int(X.shape[0]),
                    "nmse": {name: float(nmse(yt, model.predict(Xt)))
                             for name, (Xt, yt) in tests.items()},
                    "n_test": {name: int(Xt.shape[0]) for name, (Xt, _) in tests.items()},
                    "lml": float(model.log_marginal_likelihood_value_),
                    "n_active_": int(model.n_active_[0]),
                    "lengthscale": [float(v) for v in hyp["lengthscale"]],
                    "signal_var": float(hyp["signal_var"]),
                    "noise_var": float(hyp["noise_var"]),
                    "cpu_s": round(fitted["cpu_s"], 1),
                    "config": config, "commit": _commit(), "machine": _machine(),
                    "numpy": np.__version__, "greedygp": greedygp.__version__,
                }
                with args.out.open("a") as handle:
                    handle.write(json.dumps(row) + "\n")
                print(f"{data} {kernel} joint {joint + 1}: "
                      + ", ".join(f"{k} {v:.4f}" for k, v in row["nmse"].items())
                      + f" ({row['cpu_s']} CPU s)", flush=True)


def summary(paths: list[Path]) -> None:
    rows = [json.loads(line) for path in paths for line in path.read_text().splitlines()]
    by_key = {(r["data"], r["kernel"], r["joint"]): r for r in rows}
    datasets = list(dict.fromkeys(r["data"] for r in rows))
    kernels = list(dict.fromkeys(r["kernel"] for r in rows))
    first = rows[0]
    print(f"commit(s): {sorted({r['commit'] for r in rows})}; machine: {first['machine']}; "
          f"numpy {first['numpy']}; config: {json.dumps(first['config'])}")
    print()
    for data in datasets:
        # the joints every kernel has finished
        joints = sorted(set.intersection(*[
            {r["joint"] for r in rows if r["data"] == data and r["kernel"] == k}
            for k in kernels]))
        if not joints:
            continue
        tests = list(next(r for r in rows if r["data"] == data)["nmse"])
        print(f"**{data}** (n_train = {next(r for r in rows if r['data'] == data)['n_train']})")
        print()
        head = ["test set", "kernel", *[f"j{j + 1}" for j in joints], "mean", "LML sum",
                "CPU s"]
        print("| " + " | ".join(head) + " |")
        print("|" + "---|" * len(head))
        for test in tests:
            for kernel in kernels:
                got = [by_key.get((data, kernel, j)) for j in joints]
                if any(g is None for g in got):
                    continue
                values = [g["nmse"][test] for g in got]
                cells = [test, kernel, *[f"{v:.4f}" for v in values], f"{np.mean(values):.4f}",
                         f"{sum(g['lml'] for g in got):.0f}",
                         f"{sum(g['cpu_s'] for g in got):.0f}"]
                print("| " + " | ".join(cells) + " |")
            if len(kernels) == 2:
                base, other = kernels
                ratios = [by_key[(data, other, j)]["nmse"][test]
                          / by_key[(data, base, j)]["nmse"][test] for j in joints]
                lml = sum(by_key[(data, other, j)]["lml"] - by_key[(data, base, j)]["lml"]
                          for j in joints)
                print("| " + " | ".join([test, f"{other} / {base}",
                                         *[f"{v:.3f}" for v in ratios],
                                         f"{np.exp(np.mean(np.log(ratios))):.3f} (geo.)",
                                         f"{lml:+.0f}", ""]) + " |")
        print()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--datasets", nargs="+",
                        default=["pr2-wrist-rb", "pr2-wrist", "sarcos-real", "sarcos-sl"],
                        choices=["sarcos-real", "sarcos-sl", "pr2-wrist", "pr2-wrist-rb"])
    parser.add_argument("--kernels", nargs="+", default=["se", "matern52"])
    parser.add_argument("--n-active", type=int, default=500)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--n-em-iter", type=int, default=5)
    parser.add_argument("--optimize-max-samples", type=int, default=5000,
                        help="rows per M-step (active points plus a random subset)")
    parser.add_argument("--pr2-n-train", type=int, default=20_000)
    parser.add_argument("--pr2-n-test", type=int, default=5_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "kernels_nmse.jsonl")
    parser.add_argument("--summary", nargs="*", type=Path, default=None,
                        help="print the table of --out and these files, and stop")
    args = parser.parse_args(argv)
    if args.summary is not None:
        summary([args.out, *args.summary])
    else:
        run(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
