"""n_jobs: outputs fitted in parallel give exactly the results of n_jobs=1; threads per phase."""

from __future__ import annotations

import numpy as np
import pytest
from reference import smooth_problem
from threadpoolctl import threadpool_info

from greedygp import SparseGPRegressor
from greedygp._parallel import (
    POOL_MIN_WORK,
    ThreadPlan,
    busy,
    map_outputs,
    output_generators,
    worker_count,
)


def rough_problem(n, seed=0, d=3):
    """Shorter length scales than smooth_problem, so that 40 active points are usable."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, d))
    f = np.sin(3 * X[:, 0]) * np.cos(2 * X[:, 1]) + 0.5 * np.sin(4 * X[:, 2])
    return X, f + 0.05 * rng.standard_normal(n)


def three_outputs(n=300):
    X, y = rough_problem(n, seed=11)
    return X, np.column_stack([y, np.cos(3 * X[:, 1]), np.sin(3 * X[:, 2]) + 0.1 * y])


def fitted_arrays(model):
    out = [np.concatenate(model.active_set_)]
    out += [np.asarray(t) for t in model.nll_trace_]
    for p in model.predictors_:
        out += [p.alpha, p.chol_m, p.hyperparameters.to_vector()]
    return out


@pytest.mark.parametrize(
    "params",
    [
        dict(criterion="me", batch_size=1, n_em_iter=2),
        dict(criterion="random", batch_size=8, n_em_iter=2, optimize_max_samples=150),
    ],
)
# blas_threads=1 only: with blas_threads=None on an idle machine, n_jobs=1 runs each
# output's BLAS-3 phases on every core and n_jobs=2 on one core each; OpenBLAS's threaded
# sums then round differently, and L-BFGS-B can amplify that into a different optimum
# (measured: NLL traces 0.07-17 % apart on this problem). Equality holds for equal BLAS
# threads per fit, which is what this test fixes.
@pytest.mark.parametrize("blas_threads", [1])
def test_parallel_outputs_equal_sequential_exactly(params, blas_threads):
    X, Y = three_outputs()
    common = dict(n_active=30, random_state=3, blas_threads=blas_threads, **params)
    one = SparseGPRegressor(n_jobs=1, **common).fit(X, Y)
    two = SparseGPRegressor(n_jobs=2, **common).fit(X, Y)
    every = SparseGPRegressor(n_jobs=-1, **common).fit(X, Y)
    for other in (two, every):
        for a, b in zip(fitted_arrays(one), fitted_arrays(other), strict=True):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(one.predict(X[:20]), other.predict(X[:20]))


def test_worker_count_follows_scikit_learn():
    assert worker_count(None, 7) == 1
    assert worker_count(3, 7) == 3
    assert worker_count(16, 7) == 7  # never more workers than outputs
    assert 1 <= worker_count(-1, 7) <= 7
    for bad in (0, 1.5, "2", True):
        with pytest.raises(ValueError, match="n_jobs"):
            worker_count(bad, 7)
    with pytest.raises(ValueError, match="n_jobs"):
        SparseGPRegressor(n_jobs=0).fit(*smooth_problem(40))


def test_output_generators_depend_on_seed_and_index_only():
    a = [g.random() for g in output_generators(5, 3)]
    b = [g.random() for g in output_generators(5, 4)]
    assert a == b[:3] and len(set(a)) == 3


def test_map_outputs_keeps_order_and_splits_threads():
    def blas_threads() -> int:
        return max(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")

    seen = []

    def fit_one(j, plan):
        seen.append((plan, blas_threads()))
        return j * j

    assert map_outputs(fit_one, 4, n_jobs=1, blas_threads=None) == [0, 1, 4, 9]
    if busy():  # one thread for the whole fit, set once
        assert all(plan == ThreadPlan(None, None) and threads == 1 for plan, threads in seen)
    else:
        assert all(plan == ThreadPlan(blas2=1, blas3=None, min_pool_work=POOL_MIN_WORK)
                   for plan, _ in seen)
    seen.clear()
    map_outputs(fit_one, 2, n_jobs=1, blas_threads=2)  # an explicit count: for every size
    assert all(plan == ThreadPlan(blas2=1, blas3=2, min_pool_work=0.0) for plan, _ in seen)
    seen.clear()
    assert map_outputs(fit_one, 4, n_jobs=2, blas_threads=2) == [0, 1, 4, 9]
    # two workers share two threads: one each, set once for the whole parallel section
    assert all(plan == ThreadPlan(None, None) and threads == 1 for plan, threads in seen)


def test_matrix_phases_get_the_pool_only_from_the_minimum_work():
    plan = ThreadPlan(blas2=1, blas3=None, min_pool_work=5e10)
    assert plan.matrix_threads(6000, 300) == 1  # 5e8: one thread (measured faster)
    assert plan.matrix_threads(100_000, 1000) is None  # 1e11: the whole pool
    assert plan.matrix_threads(50_000, 1000) is None  # the threshold itself
    assert ThreadPlan(blas2=1, blas3=2).matrix_threads(10, 2) == 2  # 0: always


@pytest.mark.parametrize("batch_size, min_work, expect_one",
                         [(1, 0.0, True), (32, 0.0, False), (32, None, True)])
def test_small_blocks_select_on_one_blas_thread(batch_size, min_work, expect_one, monkeypatch):
    """Insertions in small blocks are matrix-vector work: one thread (issue 11, item 4);
    large blocks get the pool, but by default only from ``POOL_MIN_WORK`` on."""
    if min_work is not None:
        monkeypatch.setattr("greedygp._parallel.POOL_MIN_WORK", min_work)
    threads = []

    def callback(progress):
        if progress.stage == "select":
            info = [i for i in threadpool_info() if i["user_api"] == "blas"]
            threads.append(max(i["num_threads"] for i in info))

    pool = max(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")
    if busy():
        pool = 1  # the default plan stays on one thread on an oversubscribed machine
    X, y = smooth_problem(200)
    SparseGPRegressor(n_active=64, batch_size=batch_size, n_em_iter=1, callback=callback).fit(X, y)
    assert threads
    assert set(threads) == ({1} if expect_one else {pool})


def test_busy_compares_the_load_with_the_cores(monkeypatch):
    monkeypatch.setattr("os.getloadavg", lambda: (9.0, 9.0, 9.0))
    assert busy(2) and not busy(16)
    monkeypatch.setattr("os.getloadavg", lambda: (2.4, 0.0, 0.0))
    assert not busy(2)  # a fit's own two threads
