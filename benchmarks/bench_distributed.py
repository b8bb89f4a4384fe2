"""The Dask-sharded DTC fit (issue 14): wall time, per-block compute vs communication,
peak memory per worker, a cost model projected to n = 1e8 rows on 64 workers, and
the single-machine path timed against a baseline source tree in the same run.

The issue's scale run (n = 2,000,000, d = 21, m = 1000, float32, 2 local workers;
``V`` is 4 GB per worker in float32) writes one JSON line per block to ``--log`` as
it goes and a checkpoint every ``--checkpoint-blocks`` blocks, so an interrupted
run resumes with the same command and a partial run still has its measurements:

    OPENBLAS_NUM_THREADS=1 nohup nice -n 10 .venv/bin/python benchmarks/bench_distributed.py \\
        --n 2000000 --m 1000 --batch-size 50 --workers 2 --dtype float32 \\
        --log results/G_scale_blocks.jsonl --checkpoint results/G_scale_ckpt.npz \\
        --baseline-src /tmp/g_head/src --out docs/distributed_bench.json

The data are drawn on the workers (``dask.array.random``), so nothing n-sized is
ever on the client. ``--single`` also runs the single-process ``fit_dtc`` on the
same data (small ``n`` only) and compares active sets and predictions.
``--baseline-src DIR`` times ``fit_dtc`` (n = 20,000, m = 300, B = 50, float64, CPU
seconds with one BLAS thread, alternating, median of 3) from this tree and from DIR
(e.g. a worktree of the commit before the Dask changes) to show the single-machine
path did not get slower.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import machine_description  # noqa: E402

from greedygp.criteria import Selector  # noqa: E402
from greedygp.em import fit_dtc  # noqa: E402
from greedygp.kernels import Hyperparameters  # noqa: E402
from greedygp.predictor import predict  # noqa: E402

SRC = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "src")

# one single-process fit_dtc, timed in CPU seconds; run with PYTHONPATH=<a src tree>
_SINGLE_SNIPPET = """
import time, numpy as np
from greedygp.criteria import Selector
from greedygp.em import fit_dtc
from greedygp.kernels import Hyperparameters
rng = np.random.default_rng(0)
n, d = {n}, 21
X = rng.standard_normal((n, d))
y = np.sin(X[:, :3].sum(axis=1)) + 0.1 * rng.standard_normal(n)
hyp = Hyperparameters.from_values(float(np.sqrt(d)), 1.0, 0.01, d)
start = time.process_time()
fit_dtc(X, y, hyp, n_active={m}, selector=Selector("me"), batch_size={B}, n_em_iter=0)
print(time.process_time() - start)
"""


def single_machine_ratio(baseline_src: str, n: int = 20_000, m: int = 300, B: int = 50) -> dict:
    """CPU seconds of ``fit_dtc`` from this tree and from ``baseline_src``, alternated."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    code = _SINGLE_SNIPPET.format(n=n, m=m, B=B)
    times: dict[str, list[float]] = {"current": [], "baseline": []}
    for _ in range(3):
        for name, src in (("current", SRC), ("baseline", baseline_src)):
            out = subprocess.run(
                [sys.executable, "-c", code],
                env={**env, "PYTHONPATH": src},
                capture_output=True,
                text=True,
                check=True,
            )
            times[name].append(float(out.stdout.strip().splitlines()[-1]))
    current, baseline = float(np.median(times["current"])), float(np.median(times["baseline"]))
    return {
        "what": f"fit_dtc, n = {n}, d = 21, m = {m}, B = {B}, me, float64, n_em_iter = 0",
        "baseline_src": baseline_src,
        "cpu_s_current": times["current"],
        "cpu_s_baseline": times["baseline"],
        "current_over_baseline": current / baseline,
    }


def block_flops(m: int, B: int, n_s: float, d: int) -> float:
    """Flops of one block on one shard (DESIGN §2 steps 2-7, ``me``: no ``u2``).

    ``L_JI V_I`` and ``V_I V_J^T``: ``2 m B n_s`` each; the triangular solve and
    ``V_J V_J^T``: ``B^2 n_s`` each; the mean update ``2 (m + B) n_s``; the kernel
    rows ``(2 d + 10) B n_s``.
    """
    return n_s * (4.0 * m * B + 2.0 * B * B + 2.0 * (m + B) + (2 * d + 10) * B)


def summarize_blocks(records: list[dict], n: int, d: int, workers: int) -> dict:
    """Per-block medians, the communication share and the flop rate, from the block log.

    The first block of a resumed call is left out (its shards' compute counters also
    hold the rebuild of the checkpointed active set).
    """
    kept, m_before = [], []
    previous_m, previous_busy = 0, None
    for record in records:
        busy = np.asarray(record["busy_cumulative"])
        # a resumed call starts new shards, whose counters start again from zero
        resumed = previous_busy is not None and bool(np.any(busy[:, 0] < previous_busy[:, 0]))
        if not resumed:
            kept.append(record)
            m_before.append(previous_m)
        previous_m, previous_busy = record["m"], busy
    if not kept:
        return {}
    block_wall = np.array([r["block_wall_s"] for r in kept])
    compute = np.array([max(r["shard_compute_wall_s"]) for r in kept])
    cpu = np.array([max(r["shard_compute_cpu_s"]) for r in kept])
    comm = block_wall - compute
    n_s = n / workers
    flops = sum(block_flops(m0, r["m"] - m0, n_s, d) for m0, r in zip(m_before, kept, strict=True))
    return {
        "blocks_measured": len(kept),
        "m_reached": int(records[-1]["m"]),
        "block_wall_s_median": float(np.median(block_wall)),
        "block_compute_wall_s_median": float(np.median(compute)),
        "block_compute_cpu_s_median": float(np.median(cpu)),
        "block_comm_and_client_s_median": float(np.median(comm)),
        "block_comm_fraction": float(comm.sum() / block_wall.sum()),
        "selection_wall_s_measured_blocks": float(block_wall.sum()),
        # flop rate per worker from the measured blocks (block_flops per shard)
        "flop_rate_per_worker_GFLOPs_wall": flops / compute.sum() / 1e9,
        "flop_rate_per_worker_GFLOPs_cpu": flops / max(cpu.sum(), 1e-9) / 1e9,
    }


def project(dist: dict, B: int, d: int, dtype: str) -> dict:
    """The cost model of docs/distributed.md at n = 1e8 rows on 64 workers, m = 1000."""
    # per block and shard: block_flops / the measured rate, plus three round trips of
    # latency (measured, with the client's own m^2 B work) and the messages over the links
    rate = dist["flop_rate_per_worker_GFLOPs_wall"] * 1e9
    latency = dist["block_comm_and_client_s_median"] / 3
    n_big, workers_big, m_big = 10**8, 64, 1000
    n_s_big = n_big / workers_big
    itemsize = 4 if dtype == "float32" else 8
    compute_big = [block_flops(mm, B, n_s_big, d) / rate for mm in range(0, m_big, B)]
    # per worker and block: the 4B-column pool, L_JI and Q (m x B each), V_I V_J^T back
    bytes_per_worker = (4 * B + 3 * B) * m_big * 8 + 4 * B * d * 8
    comm_big = 3 * latency + bytes_per_worker * workers_big / 1.25e9
    projection = {
        "assumptions": (
            f"n = 1e8 on 64 workers (n_s = {n_s_big:.3g} rows each), m = {m_big}, "
            f"B = {B}, {dtype}; each worker computes at the rate measured here "
            f"({rate / 1e9:.2f} GFLOP/s per worker, 1 thread, wall); per block three round "
            f"trips at the latency measured here ({latency:.3f} s each, which includes "
            "the client's own work) plus the messages over 10 Gb/s links "
            f"({bytes_per_worker / 1e6:.1f} MB per worker per block, all through the "
            "one client)"
        ),
        "V_per_worker_GB": m_big * n_s_big * itemsize / 2**30,
        "block_compute_s_mean": float(np.mean(compute_big)),
        "block_comm_s": comm_big,
        "selection_wall_s": float(np.sum(compute_big) + len(compute_big) * comm_big),
        "selection_wall_s_16_threads_per_worker": float(
            np.sum(compute_big) / 16 + len(compute_big) * comm_big
        ),
    }
    # the same at the CPU-second rate: what an unloaded worker core would do
    rate_cpu = dist["flop_rate_per_worker_GFLOPs_cpu"] * 1e9
    compute_cpu = [block_flops(mm, B, n_s_big, d) / rate_cpu for mm in range(0, m_big, B)]
    projection["at_cpu_rate"] = {
        "rate_GFLOPs_per_worker": rate_cpu / 1e9,
        "block_compute_s_mean": float(np.mean(compute_cpu)),
        "selection_wall_s": float(np.sum(compute_cpu) + len(compute_cpu) * comm_big),
        "selection_wall_s_16_threads_per_worker": float(
            np.sum(compute_cpu) / 16 + len(compute_cpu) * comm_big
        ),
    }
    return projection


def summarize_log(args: argparse.Namespace) -> dict:
    """``--summarize-log``: the report of a (possibly unfinished) run from its block log."""
    with open(args.summarize_log) as handle:
        records = [json.loads(line) for line in handle if line.strip()]
    dist = summarize_blocks(records, args.n, args.d, args.workers)
    report = {
        "command": " ".join(sys.argv),
        "from_log": args.summarize_log,
        "finished": bool(records) and records[-1]["m"] >= args.m,
        "n": args.n,
        "d": args.d,
        "m": args.m,
        "batch_size": args.batch_size,
        "workers": args.workers,
        "dtype": args.dtype,
        "distributed": dist,
        "blocks": [{key: r[key] for key in r if key != "busy_cumulative"} for r in records],
    }
    if dist:
        report["projection"] = project(dist, args.batch_size, args.d, args.dtype)
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200_000)
    parser.add_argument("--d", type=int, default=21)
    parser.add_argument("--m", type=int, default=500)
    parser.add_argument("--batch-size", type=int, default=50)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    parser.add_argument("--memory-limit", default="6GiB", help="per worker (Dask's nanny)")
    parser.add_argument("--single", action="store_true", help="also the single-process fit")
    parser.add_argument("--nll", action="store_true", help="time one sharded NLL + gradient")
    parser.add_argument("--baseline-src", default=None, help="src tree for the no-slowdown check")
    parser.add_argument("--log", default=None, help="one JSON line per block (appended)")
    parser.add_argument("--checkpoint", default=None, help="resume file (.npz)")
    parser.add_argument("--checkpoint-blocks", type=int, default=2)
    parser.add_argument("--out", default=None, help="write the numbers as JSON here")
    parser.add_argument(
        "--summarize-log", default=None, help="only summarise this block log (no run)"
    )
    parser.add_argument(
        "--merge", default=None, help="with --summarize-log: keys of this report to keep"
    )
    args = parser.parse_args()
    if args.summarize_log:
        report = summarize_log(args)
        if args.merge:
            with open(args.merge) as handle:
                run = json.load(handle)
            # the run's own numbers (wall time, peak memory) beside the log's summary
            report = {
                **run,
                **report,
                "distributed": {**run.get("distributed", {}), **report["distributed"]},
            }
        text = json.dumps(report, indent=2)
        print(text)
        if args.out:
            with open(args.out, "w") as handle:
                handle.write(text + "\n")
        return

    import dask
    import dask.array
    import distributed
    from distributed import Client, LocalCluster

    from greedygp.distributed import fit_dtc_distributed

    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False
    ).stdout.strip()
    print(machine_description())
    print(f"dask {dask.__version__}, distributed {distributed.__version__}, commit {commit}")
    n, d, m, B = args.n, args.d, args.m, args.batch_size
    hyp = Hyperparameters.from_values(float(np.sqrt(d)), 1.0, 0.01, d)
    X_test = np.random.default_rng(1).standard_normal((1000, d))
    report: dict = {
        "command": " ".join(sys.argv),
        "commit": commit,
        "machine": machine_description(),
        "load_average_at_start": os.getloadavg(),
        "n": n,
        "d": d,
        "m": m,
        "batch_size": B,
        "workers": args.workers,
        "dtype": args.dtype,
    }

    cluster = LocalCluster(
        n_workers=args.workers,
        processes=True,
        threads_per_worker=1,
        memory_limit=args.memory_limit,
        dashboard_address=":0",
        silence_logs=40,
    )
    client = Client(cluster)
    try:
        rows = max(n // args.workers, 1)
        rng = dask.array.random.default_rng(0)
        X_d = rng.standard_normal((n, d), chunks=(rows, d))
        y_d = dask.array.sin(X_d[:, :3].sum(axis=1)) + 0.1 * rng.standard_normal(n, chunks=(rows,))
        records: list[dict] = []
        last: dict = {}
        log = open(args.log, "a") if args.log else None  # noqa: SIM115 - appended per block

        def timer(phase: str, value) -> None:
            last[phase] = value
            if phase != "m":
                return
            busy = np.asarray(last["busy"])  # [shards, (wall, cpu)] cumulative
            previous = records[-1]["busy_cumulative"] if records else np.zeros_like(busy)
            delta = busy - np.asarray(previous)
            wall = last["select"] + last["insert"]
            record = {
                "time": time.time(),
                "m": int(value),
                "block_wall_s": wall,
                "select_s": last["select"],
                "insert_s": last["insert"],
                "shard_compute_wall_s": delta[:, 0].tolist(),
                "shard_compute_cpu_s": delta[:, 1].tolist(),
                "comm_and_client_s": wall - float(delta[:, 0].max()),
                "busy_cumulative": busy.tolist(),
            }
            records.append(record)
            if log is not None:
                log.write(json.dumps(record) + "\n")
                log.flush()
            print(
                f"m = {record['m']:5d}  block {wall:7.2f} s  compute {delta[:, 0].max():7.2f} s"
                f"  comm+client {record['comm_and_client_s']:6.2f} s",
                flush=True,
            )

        start = time.perf_counter()
        res = fit_dtc_distributed(
            client,
            X_d,
            y_d,
            hyp,
            n_active=m,
            selector=Selector("me"),
            batch_size=B,
            n_em_iter=0,
            dtype=args.dtype,
            checkpoint=args.checkpoint,
            checkpoint_blocks=args.checkpoint_blocks if args.checkpoint else None,
            block_timer=timer,
        )
        wall = time.perf_counter() - start
        if log is not None:
            log.close()
        state = res.state
        dist: dict = {
            "wall_s_this_call": wall,
            "resumed": res.resumed_from is not None,
            "blocks_this_call": len(records),
            "final_m": int(state.m),
            "peak_rss_per_worker_GB": [s.peak_memory().result() / 2**30 for s in state.shards],
            "bytes_moved_this_call": int(state.bytes_moved),
        }
        dist.update(summarize_blocks(records, n, d, args.workers))
        if args.nll:
            t0 = time.perf_counter()
            state.distributed_nll(hyp.to_vector(), dtype=args.dtype)
            dist["nll_and_gradient_s"] = time.perf_counter() - t0
        report["distributed"] = dist
        mean_dist, _ = predict(state.predictor(), X_test)
        active_dist = state.active_set.copy()
        if args.single:
            X, y = dask.compute(X_d, y_d)
    finally:
        client.close()
        cluster.close()

    if args.single:
        start = time.perf_counter()
        ref = fit_dtc(X, y, hyp, n_active=m, selector=Selector("me"), batch_size=B, n_em_iter=0)
        single = time.perf_counter() - start
        mean_ref, _ = predict(ref.state.predictor(), X_test)
        report["single_process"] = {
            "wall_s": single,
            "same_active_set": bool(np.array_equal(ref.state.active_set, active_dist)),
            "max_prediction_difference": float(np.abs(mean_ref - mean_dist).max()),
            "distributed_over_single": report["distributed"]["wall_s_this_call"] / single,
        }
    if args.baseline_src:
        report["single_machine_path"] = single_machine_ratio(args.baseline_src)

    if "block_compute_wall_s_median" in report["distributed"]:
        report["projection"] = project(report["distributed"], B, d, args.dtype)
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as handle:
            handle.write(text + "\n")


if __name__ == "__main__":
    main()
