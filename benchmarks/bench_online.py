"""Online learning benchmarks (docs/online.md).

``latency``  the C update + predict (csrc/src/greedygp_rt_online.c) per control
             step, 7 outputs, d = 21, at m = 300 and m = 1000, with and without
             forgetting, published for concurrent readers (n_readers = 1) and
             exclusive (n_readers = 0, updated in place), on one thread and on one
             thread per output; and the Python partial_fit per row, for scale.
``sarcos``   SARCOS fed row by row after a fit on the first rows: greedygp's exact
             online update (C) against I-SSGPR (benchmarks/ssgpr.py) with the same
             hyperparameters; accuracy (nMSE on the test set) and update cost.
``growth``   what growth on a budget costs in accuracy against a batch refit with
             the same hyperparameters and final active-set size, on the same rows.

Every mode prints the machine and library versions first and writes a CSV.

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_online.py latency``

``latency --threads N`` (N >= 2) adds, for each configuration timed on one thread,
the same step through a worker pool of N threads (``ggrt_online_step_pool``,
blocking and spinning hand-off); the one-thread rows of the same run are the
baseline. ``--rt`` runs the driver under ``chrt -f 80`` (SCHED_FIFO; root), and the
pool's workers inherit that policy. ``--configs-only`` picks configurations by
index (default: all).
"""

from __future__ import annotations

import argparse
import csv
import shutil
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_description  # noqa: E402
from ssgpr import IncrementalSSGPR  # noqa: E402

import greedygp  # noqa: E402
from greedygp._linalg import jittered_cholesky, solve_lower, solve_upper_from_lower  # noqa: E402
from greedygp.datasets import nmse as _nmse  # noqa: E402
from greedygp.kernels import Hyperparameters  # noqa: E402
from greedygp.model_file import ModelFileContents, OutputPredictor, write_model  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# the flags setup.py compiles the library with (portable: no -march=native)
C_FLAGS = ["-std=c11", "-O3", "-ffp-contract=fast", "-fopenmp-simd", "-DGGRT_HAVE_OMP_SIMD=1",
           "-pthread"]


def build_driver(out_dir: Path, extra: list[str] | None = None) -> Path:
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        raise SystemExit("no C compiler found")
    exe = out_dir / "online_driver"
    subprocess.run(
        [
            compiler,
            *C_FLAGS,
            *(extra or []),
            f"-I{ROOT / 'csrc' / 'include'}",
            "-o",
            str(exe),
            str(ROOT / "csrc" / "tests" / "test_online_driver.c"),
            str(ROOT / "csrc" / "src" / "greedygp_rt_online.c"),
            str(ROOT / "csrc" / "src" / "greedygp_rt.c"),
            str(ROOT / "csrc" / "src" / "ggrt_pool.c"),
            "-lm",
            "-lpthread",
        ],
        check=True,
    )
    return exe


def synthetic_model(path: Path, m: int, d: int = 21, k: int = 7, seed: int = 0) -> None:
    """A model file with the structure of a fitted one: ``L = chol(K_I)``, ``L_M`` from
    ``2 m`` random rows, ``a`` from their targets (the values do not affect timing)."""
    rng = np.random.default_rng(seed)
    outputs = []
    for _ in range(k):
        hyp = Hyperparameters.from_values(np.full(d, 0.8 * np.sqrt(d)), 1.0, 0.01, d)
        kernel = hyp.kernel()
        X_I = rng.normal(size=(m, d))
        L, _ = jittered_cholesky(kernel.evaluate(X_I, X_I))
        X = rng.normal(size=(2 * m, d))
        V = solve_lower(L, kernel.evaluate(X_I, X))
        L_M, _ = jittered_cholesky(hyp.noise_var * np.eye(m) + V @ V.T)
        b = solve_lower(L_M, V @ rng.normal(size=2 * m))
        alpha = solve_upper_from_lower(L, solve_upper_from_lower(L_M, b))
        outputs.append(OutputPredictor(hyp, X_I, alpha, L, L_M, 0.0, 1.0))
    write_model(path, ModelFileContents(np.zeros(d), np.ones(d), outputs, {}))


def run_latency(args: argparse.Namespace) -> None:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        driver = build_driver(tmp_path, args.cflags.split() if args.cflags else None)
        for m in args.m:
            model = tmp_path / f"m{m}.ggp"
            synthetic_model(model, m)
            # (forgetting, threads, readers): readers = 0 is the exclusive mode (in place)
            configs = [(1.0, 0, 1), (1.0, 0, 0), (0.999, 0, 1), (0.999, 0, 0), (1.0, 7, 1),
                       (0.999, 7, 1)]
            chosen = ([configs[i] for i in args.configs_only] if args.configs_only
                      else configs[: args.configs])
            prefix = ["chrt", "-f", "80"] if args.rt else []
            for lam, threads, readers in chosen:
                # (pool threads, hand-off): the one-thread step first, as the baseline
                pools = [(0, "block")]
                if args.threads >= 2 and threads == 0:
                    pools += [(args.threads, "block"), (args.threads, "spin")]
                for pool_threads, hand_off in pools:
                    out = subprocess.run(
                        [*prefix, str(driver), "bench", str(model), repr(lam), str(args.n),
                         str(threads), str(readers), str(pool_threads), hand_off],
                        check=True,
                        capture_output=True,
                        text=True,
                    ).stdout.split()
                    row = dict(zip(out[::2], out[1::2], strict=True))
                    print(" ".join(f"{key}={value}" for key, value in row.items()), flush=True)
                    rows.append(row)
            if args.no_python:
                continue
            # Python partial_fit per row, one output, for scale
            loaded = greedygp.load(model)
            loaded.predictors_, loaded.active_set_ = loaded.predictors_[:1], loaded.active_set_[:1]
            loaded._y_2d = False
            X = np.random.default_rng(1).normal(size=(20, 21))
            y = np.zeros(20)
            start = time.perf_counter()
            for i in range(20):
                loaded.partial_fit(X[i : i + 1], y[i : i + 1])
            per_row = (time.perf_counter() - start) / 20
            print(f"python partial_fit one output m={m}: {1e3 * per_row:.2f} ms per row")
    _write_csv(args.out, rows)


def _write_csv(path: str | None, rows: list[dict]) -> None:
    if not path or not rows:
        return
    keys = list(dict.fromkeys(key for row in rows for key in row))
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {path}")


def _write_rows(path: Path, X: np.ndarray, Y: np.ndarray) -> None:
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", X.shape[0]))
        f.write(np.ascontiguousarray(np.column_stack([X, Y]), dtype="<f8").tobytes())


def run_sarcos(args: argparse.Namespace) -> None:
    from greedygp.datasets import load_sarcos

    data = load_sarcos("real")
    X, Y, Xt, Yt = data.X_train, data.Y_train, data.X_test, data.Y_test
    n0, n_stream = args.n_initial, min(args.n_stream, X.shape[0] - args.n_initial)
    model = greedygp.SparseGPRegressor(
        n_active=args.m, n_em_iter=args.em, optimize_max_samples=2000, random_state=0
    ).fit(X[:n0], Y[:n0])
    rows = []
    base = _nmse(Yt, model.predict(Xt))
    rows.append({"method": f"greedygp m={args.m}, fit on {n0} rows, no update", "nmse": base})
    X_stream, Y_stream = X[n0 : n0 + n_stream], Y[n0 : n0 + n_stream]
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        driver = build_driver(tmp_path)
        start_path, rows_path, out_path = (tmp_path / name for name in ("a", "r", "b"))
        model.save(start_path)
        _write_rows(rows_path, X_stream, Y_stream)
        start = time.perf_counter()
        subprocess.run(
            [str(driver), "replay", str(start_path), str(rows_path), str(out_path), "1.0"],
            check=True,
        )
        c_time = (time.perf_counter() - start) / n_stream
        updated = greedygp.load(out_path)
        rows.append(
            {
                "method": f"greedygp m={args.m}, C update row by row (exact)",
                "nmse": _nmse(Yt, updated.predict(Xt)),
                "update_us_per_row": 1e6 * c_time,
            }
        )
    if args.refit:
        # the batch reference: same m and hyperparameters, ME selection on every row seen
        hyper = model.hyperparameters_
        X_all, Y_all = X[: n0 + n_stream], Y[: n0 + n_stream]
        start = time.perf_counter()
        refits = [
            greedygp.SparseGPRegressor(
                n_active=args.m,
                n_em_iter=0,
                lengthscale=hyper[j]["lengthscale"],
                signal_var=hyper[j]["signal_var"],
                noise_var=hyper[j]["noise_var"],
                random_state=0,
            ).fit(X_all, Y_all[:, j])
            for j in range(Y.shape[1])
        ]
        refit = greedygp.stack_outputs(refits)
        rows.append(
            {
                "method": f"greedygp m={args.m}, batch refit on all rows (ME, same hyp.)",
                "nmse": _nmse(Yt, refit.predict(Xt)),
                "refit_seconds": time.perf_counter() - start,
            }
        )
    # I-SSGPR with each output's greedygp hyperparameters, standardised like greedygp
    Z0 = (X[:n0] - model.x_mean_) / model.x_scale_
    Zs = (X_stream - model.x_mean_) / model.x_scale_
    Zt = (Xt - model.x_mean_) / model.x_scale_
    for D in args.frequencies:
        preds, total, preds_batch = [], 0.0, []
        for j, out in enumerate(model.predictors_):
            hyp = out.hyperparameters
            peer = IncrementalSSGPR(hyp.lengthscale, hyp.signal_var, hyp.noise_var, D, seed=j)
            y0 = (Y[:n0, j] - out.y_mean) / out.y_scale
            ys = (Y_stream[:, j] - out.y_mean) / out.y_scale
            peer.fit_batch(Z0, y0)
            start = time.perf_counter()
            for i in range(n_stream):
                peer.update(Zs[i], float(ys[i]))
            total += time.perf_counter() - start
            preds.append(out.y_mean + out.y_scale * peer.predict(Zt))
            batch = IncrementalSSGPR(hyp.lengthscale, hyp.signal_var, hyp.noise_var, D, seed=j)
            batch.fit_batch(np.vstack([Z0, Zs]), np.concatenate([y0, ys]))
            preds_batch.append(out.y_mean + out.y_scale * batch.predict(Zt))
        rows.append(
            {
                "method": f"I-SSGPR D={D} ({2 * D} features), row by row (numpy)",
                "nmse": _nmse(Yt, np.column_stack(preds)),
                "update_us_per_row": 1e6 * total / n_stream,
            }
        )
        rows.append(
            {
                "method": f"I-SSGPR D={D}, batch on the same rows (check)",
                "nmse": _nmse(Yt, np.column_stack(preds_batch)),
            }
        )
    table = []
    for row in rows:
        nmse = row["nmse"]
        line = {
            "method": row["method"],
            "mean_nmse": f"{float(np.mean(nmse)):.5f}",
            **{f"nmse_j{j + 1}": f"{v:.5f}" for j, v in enumerate(nmse)},
            "update_us_per_row": f"{row.get('update_us_per_row', float('nan')):.1f}",
            "refit_seconds": f"{row.get('refit_seconds', float('nan')):.1f}",
            "n_initial": n0,
            "n_stream": n_stream,
        }
        print(line["method"], "mean nMSE", line["mean_nmse"], "us/row", line["update_us_per_row"])
        table.append(line)
    _write_csv(args.out, table)


def run_growth(args: argparse.Namespace) -> None:
    from greedygp.datasets import load_sarcos

    data = load_sarcos("real")
    X, Y, Xt, Yt = data.X_train, data.Y_train, data.X_test, data.Y_test
    joints = args.joints
    Y, Yt = Y[:, joints], Yt[:, joints]
    n0, n_stream = args.n_initial, args.n_stream
    initial = greedygp.SparseGPRegressor(
        n_active=args.m, n_em_iter=args.em, optimize_max_samples=2000, random_state=0
    ).fit(X[:n0], Y[:n0])
    X_all, Y_all = X[: n0 + n_stream], Y[: n0 + n_stream]
    table = []

    def record(name: str, model, seconds: float) -> None:
        nmse = _nmse(Yt, model.predict(Xt).reshape(len(Yt), -1))
        sizes = [out.n_active for out in model.predictors_]
        table.append(
            {
                "method": name,
                "mean_nmse": f"{float(np.mean(nmse)):.5f}",
                **{f"nmse_joint{j + 1}": f"{v:.5f}" for j, v in zip(joints, nmse, strict=True)},
                "active": "/".join(map(str, sizes)),
                "seconds": f"{seconds:.1f}",
            }
        )
        print(table[-1], flush=True)

    record(f"fit on {n0} rows, m={args.m}", initial, 0.0)
    grown = initial
    for name, params in [
        ("online, fixed set", {}),
        (
            f"online, growth to {args.max_active}",
            {"max_active": args.max_active, "growth_error": args.growth_error},
        ),
    ]:
        model = _copy(initial)
        model.set_params(**params)
        start = time.perf_counter()
        for i in range(n0, n0 + n_stream):
            model.partial_fit(X[i : i + 1], Y[i : i + 1])
        record(name, model, time.perf_counter() - start)
        if params:
            grown = model
    # batch refit on the same rows: same hyperparameters, the grown size, ME selection
    hyper = initial.hyperparameters_
    sizes = [out.n_active for out in grown.predictors_]
    start = time.perf_counter()
    refits = [
        greedygp.SparseGPRegressor(
            n_active=sizes[j],
            n_em_iter=0,
            lengthscale=hyper[j]["lengthscale"],
            signal_var=hyper[j]["signal_var"],
            noise_var=hyper[j]["noise_var"],
            random_state=0,
        ).fit(X_all, Y_all[:, j])
        for j in range(len(joints))
    ]
    stacked = greedygp.stack_outputs(refits) if len(refits) > 1 else refits[0]
    record(f"batch refit, grown size, ME, n={n0 + n_stream}", stacked, time.perf_counter() - start)
    _write_csv(args.out, table)


def _copy(model):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "m.ggp"
        model.save(path)
        copy = greedygp.load(path)
    copy._online_b = [b.copy() for b in model._online_b]
    return copy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="mode", required=True)
    lat = sub.add_parser("latency")
    lat.add_argument("--m", type=int, nargs="+", default=[300, 1000])
    lat.add_argument("--n", type=int, default=2000, help="timed control steps")
    lat.add_argument("--cflags", default="", help="extra compiler flags, e.g. -march=native")
    lat.add_argument(
        "--configs",
        type=int,
        default=4,
        help="how many of: one thread (published, then exclusive), the same with "
        "forgetting, 7 threads, 7 threads with forgetting",
    )
    lat.add_argument("--threads", type=int, default=1,
                     help="also time each one-thread configuration through a pool of this "
                     "many threads (ggrt_online_step_pool)")
    lat.add_argument("--configs-only", type=int, nargs="+", default=None,
                     help="configuration indices (0: published, 1: exclusive, 2/3: the same "
                     "with forgetting 0.999, 4/5: one thread per output)")
    lat.add_argument("--rt", action="store_true",
                     help="run the driver under SCHED_FIFO priority 80 (chrt; root)")
    lat.add_argument("--no-python", action="store_true", help="skip the partial_fit timing")
    lat.add_argument("--out", default=None)
    sar = sub.add_parser("sarcos")
    sar.add_argument("--m", type=int, default=300)
    sar.add_argument("--em", type=int, default=3)
    sar.add_argument("--n-initial", type=int, default=2000)
    sar.add_argument("--n-stream", type=int, default=42484)
    sar.add_argument("--frequencies", type=int, nargs="*", default=[150])
    sar.add_argument("--refit", action="store_true", help="also the batch refit reference")
    sar.add_argument("--out", default=None)
    gro = sub.add_parser("growth")
    gro.add_argument("--m", type=int, default=50)
    gro.add_argument("--max-active", type=int, default=150)
    gro.add_argument("--growth-error", type=float, default=2.0)
    gro.add_argument("--em", type=int, default=3)
    gro.add_argument("--n-initial", type=int, default=1000)
    gro.add_argument("--n-stream", type=int, default=4000)
    gro.add_argument("--joints", type=int, nargs="+", default=[0])
    gro.add_argument("--out", default=None)
    args = parser.parse_args()
    print(machine_description(), flush=True)
    {"latency": run_latency, "sarcos": run_sarcos, "growth": run_growth}[args.mode](args)


if __name__ == "__main__":
    main()
