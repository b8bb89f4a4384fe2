"""Single-input prediction latency: the C predictor against the Python library.

For 7 outputs, d = 21 and m = 200, 1000, 2000 active points (a random model with
real SE-ARD Cholesky factors, saved in the greedygp model format), this times one
call at a time:

- ``C mean`` / ``C mean+var``: ``ggrt_predict`` from C (``csrc/bench/ggrt_bench.c``,
  compiled here with the flags ``setup.py`` uses), as a C/C++ controller sees it;
  ``C mean+var (solves)`` loads with ``GGRT_LOAD_SOLVE_VARIANCE`` (two triangular
  solves per output instead of the precomputed factor), ``C mean+var (compact)`` with
  ``GGRT_LOAD_COMPACT_VARIANCE`` (the factor in 6 bytes per entry instead of 8; the
  ``C mean+var`` row, timed in the same run, is the default 8-byte layout);
- ``ctypes mean`` / ``ctypes mean+var``: ``greedygp.realtime.RealtimePredictor.predict``
  from Python, as the robot example's control loop sees it;
- ``Python predict`` / ``Python predict std``: ``greedygp.load(path).predict(x[None])``
  (``return_std=True``), the Python library.

For the compact layout it also prints the largest relative error of the latent and
the noisy variance against ``greedygp.load(path).predict(X, return_std=True)`` on 256
of the inputs (the target is 1e-5).

It prints the machine, the versions, the number of calls of every row, and min,
median, p99 and max in microseconds (min: the cost without interference from other
processes; the tails include every preemption on a shared machine). Nothing is
hard-coded: every number is measured in this run. Run from the repository root::

    python benchmarks/bench_latency.py                 # full run, several minutes
    python benchmarks/bench_latency.py --quick         # smoke run, ~1 minute
    python benchmarks/bench_latency.py --json results/latency.json
    sudo python benchmarks/bench_latency.py --rt   # plus C rows under SCHED_FIFO, and
                                                   # in a periodic 1 kHz loop
    python benchmarks/bench_latency.py --m 1000 --threads 2   # plus pooled C rows

``--threads N`` (N >= 2) adds C rows through a worker pool of N threads
(``ggrt_predict_pool``, ``csrc/include/greedygp_rt_pool.h``) with the blocking and the
spinning hand-off (and, with ``--rt``, both under SCHED_FIFO); the one-thread rows of
the same run are the baseline. ``ggrt_bench`` checks that the pooled results equal
``ggrt_predict``'s bit for bit, and the script prints the largest relative variance
error of ``RealtimePredictor.load(path, n_threads=N)`` against the Python library.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import machine_description  # noqa: E402

D, K = 21, 7
C_FLAGS = ["-std=c11", "-O3", "-ffp-contract=fast", "-fopenmp-simd", "-DGGRT_HAVE_OMP_SIMD=1",
           "-pthread"]


def build_c_bench(workdir: Path) -> tuple[Path, str]:
    """Compile csrc/bench/ggrt_bench.c with the library; returns (binary, compiler)."""
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or "cc"
    exe = workdir / "ggrt_bench"
    cmd = [cc, *C_FLAGS, "-I", str(ROOT / "csrc" / "include"),
           str(ROOT / "csrc" / "src" / "greedygp_rt.c"), str(ROOT / "csrc" / "src" / "ggrt_pool.c"),
           str(ROOT / "csrc" / "bench" / "ggrt_bench.c"), "-lm", "-o", str(exe)]
    subprocess.run(cmd, check=True)
    version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout
    return exe, version.splitlines()[0] if version else cc


def make_model(m: int, rng: np.random.Generator):
    """A random 7-output model with real SE-ARD factors, like a fitted one.

    Active inputs are standard normal, length scales around sqrt(d), ``L`` is the
    Cholesky factor of ``K_I + 1e-6 sf2 I`` and ``L_M`` that of ``sn2 I + V V^T`` for a
    random ``V`` with 2m columns.
    """
    from greedygp.kernels import Hyperparameters
    from greedygp.model_file import ModelFileContents, OutputPredictor

    outputs = []
    for _ in range(K):
        hyp = Hyperparameters(np.log(np.sqrt(D)) + rng.normal(0, 0.3, D),
                              float(rng.normal(0, 0.3)), float(rng.uniform(-5, -2)))
        active = rng.normal(size=(m, D))
        ell = np.exp(hyp.log_lengthscale)
        sq = np.sum((active / ell) ** 2, axis=1)
        d2 = np.maximum(sq[:, None] + sq[None, :] - 2 * (active / ell) @ (active / ell).T, 0)
        sf2 = np.exp(hyp.log_signal_var)
        L = np.linalg.cholesky(sf2 * np.exp(-0.5 * d2) + 1e-6 * sf2 * np.eye(m))
        V = 0.3 * rng.normal(size=(m, 2 * m))
        LM = np.linalg.cholesky(np.exp(hyp.log_noise_var) * np.eye(m) + V @ V.T)
        outputs.append(OutputPredictor(hyp, active, rng.normal(size=m), L, LM,
                                       y_mean=float(rng.normal()), y_scale=1.5))
    meta = {"library": "greedygp", "estimator": "SparseGPRegressor", "y_2d": True,
            "params": {"n_active": m}, "note": "random model for bench_latency"}
    return ModelFileContents(np.zeros(D), np.ones(D), outputs, meta)


def compact_accuracy(path: Path, est, X: np.ndarray) -> dict:
    """Largest relative error of the compact layout's variances against Python's."""
    from greedygp.realtime import RealtimePredictor

    with RealtimePredictor.load(path, compact_variance=True) as rt:
        assert set(rt.variance_method) == {"compact"}, rt.variance_method
        _, latent, noisy = rt.predict_batch(X, variance=True)
    _, std = est.predict(X, return_std=True)
    _, noisy_std = est.predict(X, return_std=True, include_noise=True)
    std, noisy_std = std.reshape(latent.shape), noisy_std.reshape(noisy.shape)
    return {"latent_rel_err": float(np.max(np.abs(latent - std**2) / std**2)),
            "noisy_rel_err": float(np.max(np.abs(noisy - noisy_std**2) / noisy_std**2))}


def pooled_accuracy(path: Path, est, X: np.ndarray, n_threads: int) -> dict:
    """Largest relative variance error of the pooled predictor against Python's."""
    from greedygp.realtime import RealtimePredictor

    with RealtimePredictor.load(path, n_threads=n_threads) as rt:
        latent = np.array([rt.predict(x, variance=True)[1] for x in X])
    _, std = est.predict(X, return_std=True)
    std = std.reshape(latent.shape)
    return {"latent_rel_err": float(np.max(np.abs(latent - std**2) / std**2))}


def stats(times_us: np.ndarray) -> dict:
    return {"calls": int(times_us.size), "min_us": float(times_us.min()),
            "median_us": float(np.median(times_us)),
            "p99_us": float(np.percentile(times_us, 99)), "max_us": float(times_us.max())}


def time_python(fn, X: np.ndarray, n_calls: int) -> dict:
    """Time ``fn(x)`` one call at a time over the rows of X (cycled)."""
    for i in range(min(50, n_calls)):
        fn(X[i % len(X)])
    t = np.empty(n_calls)
    clock = time.perf_counter_ns
    for i in range(n_calls):
        x = X[i % len(X)]
        t0 = clock()
        fn(x)
        t[i] = clock() - t0
    return stats(t * 1e-3)


def run_c(exe: Path, model: Path, inputs: Path, n_mean: int, n_var: int, var_seconds: float,
          solves: bool = False, prefix: tuple[str, ...] = (), period_us: float = 0.0,
          compact: bool = False, threads: int = 1, spin: bool = False) -> list:
    cmd = [*prefix, str(exe), str(model), str(inputs), str(n_mean), str(n_var), str(var_seconds)]
    if solves:
        cmd.append("solves")
    elif compact:
        cmd.append("compact")
    env = dict(os.environ)
    if period_us > 0:
        env["GGRT_BENCH_PERIOD_US"] = str(period_us)
    env["GGRT_BENCH_THREADS"] = str(threads)
    env["GGRT_BENCH_SPIN"] = "1" if spin else "0"
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
    return [json.loads(line) for line in out.splitlines() if line.strip()]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--m", type=int, nargs="+", default=[200, 1000, 2000])
    parser.add_argument("--calls", type=int, default=100_000,
                        help="C calls per row (mean, and mean+var where it fits the budget)")
    parser.add_argument("--var-seconds", type=float, default=60.0,
                        help="time budget of the C mean+var row (fewer calls at large m; the "
                        "solves row gets half)")
    parser.add_argument("--py-calls", type=int, default=2000, help="Python predict calls")
    parser.add_argument("--quick", action="store_true", help="smoke run: few calls")
    parser.add_argument("--rt", action="store_true",
                        help="also time the C rows under SCHED_FIFO priority 80 (chrt -f 80; "
                        "needs root or CAP_SYS_NICE), as a real-time controller thread runs")
    parser.add_argument("--threads", type=int, default=1,
                        help="also time C rows through a worker pool of this many threads "
                        "(the one-thread rows are the baseline)")
    parser.add_argument("--skip-layouts", action="store_true",
                        help="leave out the solves and compact rows (a shorter run)")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args(argv)
    if args.quick:
        args.calls, args.var_seconds, args.py_calls = 5000, 3.0, 200

    import greedygp
    from greedygp.model_file import write_model
    from greedygp.realtime import RealtimePredictor, c_version, is_available

    if not is_available():
        print("greedygp.realtime C library not built: pip install . first", file=sys.stderr)
        return 1
    rng = np.random.default_rng(0)
    results: dict = {"rows": []}
    with tempfile.TemporaryDirectory() as tmp:
        tmpdir = Path(tmp)
        exe, compiler = build_c_bench(tmpdir)
        header = machine_description() + (
            f"\nC library greedygp_rt {c_version()}, compiled by {compiler} with "
            f"{' '.join(C_FLAGS)}\nmodel: {K} outputs, d = {D}; inputs cycle through 1024 "
            "random vectors; every call timed on its own"
        )
        print(header, flush=True)
        results["machine"] = header
        for m in args.m:
            contents = make_model(m, rng)
            path = tmpdir / f"model_m{m}.ggp"
            write_model(path, contents)
            X = rng.normal(size=(1024, D))
            inputs = tmpdir / "inputs.bin"
            X.astype("<f8").tofile(inputs)
            # the variance rows stop at --calls or at their time budget
            rows = []
            factor_run = run_c(exe, path, inputs, args.calls, args.calls, args.var_seconds,
                               solves=False)
            load_s = factor_run[0]["load_s"]
            rows.append(("C mean", factor_run[1]))
            rows.append(("C mean+var", factor_run[2]))
            n_var = factor_run[2]["calls"]
            if not args.skip_layouts:
                solve_run = run_c(exe, path, inputs, 10, args.calls, args.var_seconds / 2,
                                  solves=True)
                rows.append(("C mean+var (solves)", solve_run[2]))
                compact_run = run_c(exe, path, inputs, 10, args.calls, args.var_seconds,
                                    compact=True)
                rows.append(("C mean+var (compact)", compact_run[2]))
            n_thr = args.threads
            for spin in ((False, True) if n_thr >= 2 else ()):
                hand_off = "spin" if spin else "block"
                pooled = run_c(exe, path, inputs, args.calls, args.calls, args.var_seconds,
                               threads=n_thr, spin=spin)
                rows.append((f"C mean, {n_thr} thr {hand_off}", pooled[1]))
                rows.append((f"C mean+var, {n_thr} thr {hand_off}", pooled[2]))
            if args.rt:
                rt_run = run_c(exe, path, inputs, args.calls, args.calls,
                               min(args.var_seconds, 15.0), solves=False,
                               prefix=("chrt", "-f", "80"))
                rows.append(("C mean, SCHED_FIFO", rt_run[1]))
                rows.append(("C mean+var, SCHED_FIFO", rt_run[2]))
                for spin in ((False, True) if n_thr >= 2 else ()):
                    hand_off = "spin" if spin else "block"
                    rt_pooled = run_c(exe, path, inputs, args.calls, args.calls,
                                      min(args.var_seconds, 15.0), prefix=("chrt", "-f", "80"),
                                      threads=n_thr, spin=spin)
                    rows.append((f"C mean+var, {n_thr} thr {hand_off}, FIFO", rt_pooled[2]))
                rt_compact = run_c(exe, path, inputs, 10, args.calls,
                                   min(args.var_seconds, 15.0), compact=True,
                                   prefix=("chrt", "-f", "80"))
                rows.append(("C m+var compact, FIFO", rt_compact[2]))
                # a 1 kHz control loop: each call starts on the next millisecond
                n_loop = min(args.calls, 20_000)
                loop_run = run_c(exe, path, inputs, n_loop, n_loop, n_loop * 1e-3 / 2,
                                 solves=False, prefix=("chrt", "-f", "80"), period_us=1000.0)
                rows.append(("C mean, 1 kHz loop, FIFO", loop_run[1]))
                rows.append(("C m+var, 1 kHz loop, FIFO", loop_run[2]))
                if n_thr >= 2:
                    loop_pooled = run_c(exe, path, inputs, n_loop, n_loop, n_loop * 1e-3 / 2,
                                        prefix=("chrt", "-f", "80"), period_us=1000.0,
                                        threads=n_thr)
                    rows.append((f"C m+var, 1 kHz, {n_thr} thr block, FIFO", loop_pooled[2]))

            rt = RealtimePredictor.load(path)
            rows.append(("ctypes mean", time_python(rt.predict, X, min(args.calls, 20_000))))
            rows.append(("ctypes mean+var", time_python(
                lambda x, rt=rt: rt.predict(x, variance=True), X, min(n_var, 5000))))
            rt.close()
            est = greedygp.load(path)
            accuracy = compact_accuracy(path, est, X[:256])
            results.setdefault("compact_accuracy", []).append({"m": m, **accuracy})
            if n_thr >= 2:
                pooled_err = pooled_accuracy(path, est, X[:256], n_thr)
                results.setdefault("pooled_accuracy", []).append(
                    {"m": m, "threads": n_thr, **pooled_err})
                print(f"m = {m}: pooled ({n_thr} threads) latent variance, max relative error "
                      f"against Python {pooled_err['latent_rel_err']:.2e}")
            rows.append(("Python predict", time_python(
                lambda x, est=est: est.predict(x[None, :]), X, args.py_calls)))
            n_std = max(20, args.py_calls // (10 if m >= 1000 else 2))
            rows.append(("Python predict std", time_python(
                lambda x, est=est: est.predict(x[None, :], return_std=True), X, n_std)))

            print(f"\nm = {m}  (C load with variance factor: {load_s:.2f} s; compact layout: "
                  f"max relative error against Python, latent variance "
                  f"{accuracy['latent_rel_err']:.2e}, noisy {accuracy['noisy_rel_err']:.2e})")
            print(f"{'implementation':<36}{'calls':>8}{'min µs':>10}{'median µs':>11}"
                  f"{'p99 µs':>11}{'max µs':>11}")
            for name, r in rows:
                print(f"{name:<36}{r['calls']:>8}{r['min_us']:>10.1f}{r['median_us']:>11.1f}"
                      f"{r['p99_us']:>11.1f}{r['max_us']:>11.1f}")
                results["rows"].append({"m": m, "implementation": name, **{
                    key: r[key] for key in ("calls", "min_us", "median_us", "p99_us", "max_us")}})
            sys.stdout.flush()
        print(f"\nload average at end: {', '.join(f'{v:.2f}' for v in os.getloadavg())}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
