"""The Dask-sharded DTC fit (issue 14): wall time, per-block compute vs communication,
peak memory per worker, the single-process fit timed in the same run, and a cost
model projected to n = 1e8 rows on 64 workers.

The issue's scale run is n = 2,000,000, d = 21, m = 1000 on 2 local workers: ``V``
alone is m * n * 8 bytes = 16 GB, more than this shared machine may hold, so the
defaults are reduced; pass ``--n 2000000 --m 1000`` on a machine with the memory.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_distributed.py \
        --n 200000 --m 500 --batch-size 50 --workers 2
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import machine_description  # noqa: E402

from greedygp.criteria import Selector  # noqa: E402
from greedygp.dtc import predict  # noqa: E402
from greedygp.em import fit_dtc  # noqa: E402
from greedygp.kernels import Hyperparameters  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200_000)
    parser.add_argument("--d", type=int, default=21)
    parser.add_argument("--m", type=int, default=500)
    parser.add_argument("--batch-size", type=int, default=50)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--skip-single", action="store_true", help="no single-process baseline")
    parser.add_argument("--out", default=None, help="write the numbers as JSON here")
    args = parser.parse_args()

    import dask
    import dask.array
    import distributed
    from distributed import Client, LocalCluster

    from greedygp.distributed import fit_dtc_distributed

    print(machine_description())
    print(f"dask {dask.__version__}, distributed {distributed.__version__}")
    rng = np.random.default_rng(0)
    n, d, m, B = args.n, args.d, args.m, args.batch_size
    X = rng.standard_normal((n, d))
    y = np.sin(X[:, :3].sum(axis=1)) + 0.1 * rng.standard_normal(n)
    hyp = Hyperparameters.from_values(float(np.sqrt(d)), 1.0, 0.01, d)
    X_test = rng.standard_normal((1000, d))
    report: dict = {"n": n, "d": d, "m": m, "batch_size": B, "workers": args.workers}

    cluster = LocalCluster(
        n_workers=args.workers,
        processes=True,
        threads_per_worker=1,
        dashboard_address=":0",
        silence_logs=40,
    )
    client = Client(cluster)
    try:
        X_d = dask.array.from_array(X, chunks=(max(n // args.workers, 1), d))
        y_d = dask.array.from_array(y, chunks=(X_d.chunks[0],))
        phases: dict[str, list[float]] = {"select": [], "insert": [], "busy": []}

        def timer(phase: str, seconds: float) -> None:
            phases[phase].append(seconds)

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
            block_timer=timer,
        )
        wall = time.perf_counter() - start
        state = res.state
        t0 = time.perf_counter()
        state.distributed_nll(hyp.to_vector())
        nll_seconds = time.perf_counter() - t0
        peaks = [s.peak_memory().result() for s in state.shards]
        block_wall = np.add(phases["select"], phases["insert"])
        # busy: the slowest shard's cumulative compute, sampled after each block
        compute = np.diff(np.concatenate([[0.0], phases["busy"]]))
        comm = block_wall - compute
        report["distributed"] = {
            "wall_s": wall,
            "blocks": int(block_wall.size),
            "block_wall_s_median": float(np.median(block_wall)),
            "block_compute_s_median": float(np.median(compute)),
            "block_comm_s_median": float(np.median(comm)),
            "nll_and_gradient_s": nll_seconds,
            "peak_rss_per_worker_GB": [p / 2**30 for p in peaks],
            "bytes_moved_total": int(state.bytes_moved),
            "bytes_per_block": float(state.bytes_moved / max(block_wall.size, 1)),
        }
        mean_dist, _ = predict(state.predictor(), X_test)
        active_dist = state.active_set.copy()
    finally:
        client.close()
        cluster.close()

    if not args.skip_single:
        start = time.perf_counter()
        ref = fit_dtc(X, y, hyp, n_active=m, selector=Selector("me"), batch_size=B, n_em_iter=0)
        single = time.perf_counter() - start
        mean_ref, _ = predict(ref.state.predictor(), X_test)
        report["single_process"] = {
            "wall_s": single,
            "same_active_set": bool(np.array_equal(ref.state.active_set, active_dist)),
            "max_prediction_difference": float(np.abs(mean_ref - mean_dist).max()),
            "distributed_over_single": report["distributed"]["wall_s"] / single,
        }

    # cost model: compute per block ~ 6 m B n_s flops per shard at the measured rate,
    # communication ~ 3 round trips of latency plus O(m B) bytes
    dist = report["distributed"]
    n_s = n / args.workers
    m_mid = m / 2  # average active-set size over the growth
    rate = 6 * m_mid * B * n_s / max(dist["block_compute_s_median"], 1e-9)
    latency = dist["block_comm_s_median"] / 3
    n_big, workers_big, m_big = 10**8, 64, 1000
    n_s_big = n_big / workers_big
    blocks_big = m_big / B
    compute_big = 6 * (m_big / 2) * B * n_s_big / rate
    comm_big = 3 * latency + 4 * m_big * B * 8 * workers_big / 1.25e9
    report["projection"] = {
        "assumptions": (
            f"n = 1e8 on 64 workers (n_s = {n_s_big:.3g} rows each), m = {m_big}, B = {B}; "
            f"per-worker flop rate as measured here ({rate / 1e9:.2f} GFLOP/s per worker "
            "thread); per-round-trip latency as measured here; 10 Gb/s links; the client "
            "sends and receives O(m B) numbers per worker per block"
        ),
        "V_per_worker_GB": m_big * n_s_big * 8 / 2**30,
        "block_compute_s": compute_big,
        "block_comm_s": comm_big,
        "selection_wall_s": blocks_big * (compute_big + comm_big),
    }
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as handle:
            handle.write(text + "\n")


if __name__ == "__main__":
    main()
