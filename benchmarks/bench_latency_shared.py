"""Latency of the shared-kernel multi-output C predictor against independent outputs.

Fits ``SparseGPRegressor(multi_output="shared")`` (no EM, ``m`` active points, 7
outputs) on rows of the real SARCOS data (or, without it, a smooth 21-input problem),
saves it twice -- as a version-2 shared file and as the same 7 outputs in a version-1
file -- and times one call at a time in C (``csrc/bench/ggrt_bench_shared.c``,
compiled here with the flags ``setup.py`` uses): ``ggrt_shared_predict`` (G in float64
and float32) and, in the same run, ``ggrt_predict`` of the main library on the
version-1 file (the independent layout, 7 triangular factors). It also prints the
largest relative error of the C latent and noisy variances against
``model.predict(return_std=True)`` on 256 inputs.

Usage (from the repository root)::

    python benchmarks/bench_latency_shared.py --m 1000 --calls 20000
    python benchmarks/bench_latency_shared.py --m 1000 --calls 20000 --threads 2 --rt

``--threads N`` adds the mean+var rows through a worker pool of N threads
(``ggrt_shared_predict_pool`` / ``ggrt_predict_pool``, blocking and spinning hand-off,
results checked bit for bit against the one-thread rows, which stay the baseline in
the same run); ``--rt`` runs the C program under ``chrt -f 80`` (SCHED_FIFO, root).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_description  # noqa: E402

from greedygp import SparseGPRegressor  # noqa: E402

C_FLAGS = ["-std=c11", "-O3", "-ffp-contract=fast", "-fopenmp-simd", "-DGGRT_HAVE_OMP_SIMD=1",
           "-pthread"]


def training_data(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, str]:
    try:
        from greedygp.datasets import load_sarcos

        data = load_sarcos("real")
        rows = rng.choice(data.X_train.shape[0], size=min(n, data.X_train.shape[0]), replace=False)
        return data.X_train[rows], data.Y_train[rows], "SARCOS real (random rows)"
    except (FileNotFoundError, ValueError):
        X = rng.standard_normal((n, 21))
        Y = np.sin(X @ rng.standard_normal((21, 7)) / 3.0)
        return X, Y + 0.05 * rng.standard_normal(Y.shape), "synthetic"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--m", type=int, default=1000)
    parser.add_argument("--n", type=int, default=4000, help="training rows for the model")
    parser.add_argument("--calls", type=int, default=20000)
    parser.add_argument("--threads", type=int, default=1,
                        help="also time the mean+var rows through a pool of this many threads")
    parser.add_argument("--rt", action="store_true",
                        help="run the C timing under SCHED_FIFO priority 80 (chrt; root)")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(machine_description(), flush=True)
    X, Y, source = training_data(args.n, rng)
    model = SparseGPRegressor(
        n_active=args.m, n_em_iter=0, batch_size=64, multi_output="shared", random_state=0
    ).fit(X, Y)
    print(f"model: {source}, n = {X.shape[0]}, m = {model.n_active_[0]}, k = {Y.shape[1]}")
    Xq = X[rng.choice(X.shape[0], 256, replace=False)] + 0.01 * X.std(0) * rng.standard_normal(
        (256, X.shape[1])
    )
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        shared_path, independent_path = work / "shared.ggp", work / "independent.ggp"
        model.save(shared_path)
        section = model._shared_section
        model._shared_section = None  # the same outputs, as a version-1 file
        model.save(independent_path)
        model._shared_section = section
        inputs = work / "inputs.f64"
        inputs.write_bytes(np.ascontiguousarray(Xq, dtype="<f8").tobytes())
        cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or "cc"
        exe = work / "ggrt_bench_shared"
        src = ROOT / "csrc" / "src"
        sources = [src / "greedygp_rt.c", src / "greedygp_rt_shared.c", src / "ggrt_pool.c",
                   ROOT / "csrc" / "bench" / "ggrt_bench_shared.c"]  # fmt: skip
        include = ["-I", str(ROOT / "csrc" / "include")]
        subprocess.run(
            [cc, *C_FLAGS, *include, *map(str, sources), "-lm", "-o", str(exe)], check=True
        )
        version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout
        print(f"compiler: {version.splitlines()[0] if version else cc}; flags {' '.join(C_FLAGS)}")
        from greedygp.realtime import SharedRealtimePredictor

        mean, std = model.predict(Xq, return_std=True)
        noise = np.array([h["noise_var"] for h in model.hyperparameters_])
        for float32 in (False, True):
            rt = SharedRealtimePredictor(shared_path, float32=float32)
            err_latent = err_noisy = err_mean = 0.0
            for i, x in enumerate(Xq):
                mu, latent, noisy = rt.predict(x, variance=True)
                var = std[i] ** 2
                err_mean = max(err_mean, float(np.max(np.abs(mu - mean[i]) / np.abs(mean[i]))))
                err_latent = max(err_latent, float(np.max(np.abs(latent - var) / var)))
                err_noisy = max(
                    err_noisy, float(np.max(np.abs(noisy - var - noise) / (var + noise)))
                )
            rt.close()
            print(
                f"C vs Python (G {'float32' if float32 else 'float64'}): max relative error "
                f"mean {err_mean:.1e}, latent var {err_latent:.1e}, noisy var {err_noisy:.1e}"
            )
        prefix = ["chrt", "-f", "80"] if args.rt else []
        out = subprocess.run(
            [*prefix, str(exe), str(shared_path), str(independent_path), str(inputs),
             str(Xq.shape[0]), str(Xq.shape[1]), str(args.calls), str(args.threads)],
            check=True, capture_output=True, text=True,
        )  # fmt: skip
    print(f"C timing{' under SCHED_FIFO 80' if args.rt else ''}; load average at end: "
          f"{', '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print(f"{'microseconds per call':40s} {'calls':>8s} {'min':>9s} {'p50':>9s} {'p99':>9s} "
          f"{'max':>9s}")  # fmt: skip
    print(out.stdout, end="")


if __name__ == "__main__":
    main()
