"""n_jobs: outputs fitted in parallel give exactly the results of n_jobs=1; threads per phase."""

from __future__ import annotations

import numpy as np
import pytest
from reference import smooth_problem
from threadpoolctl import threadpool_info

from greedygp import SparseGPRegressor
from greedygp._blocks import MAX_SHARDS, SHARD_MIN_ROWS, row_shards, shard_chunks
from greedygp._parallel import (
    POOL_MIN_WORK,
    CoreBudget,
    ThreadPlan,
    busy,
    job_count,
    map_outputs,
    map_shards,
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


def threads_of(plan):
    """A plan's thread fields, without its budget (compared by identity)."""
    return (plan.blas2, plan.blas3, plan.min_pool_work, plan.shard_blas)


# busy() reads the 1-minute load, which other jobs on a CI machine move across cores +
# 0.5 at any time: asked by a test and again inside map_outputs, it can answer differently,
# and the test then checks the other branch's plan. The tests of the default plan fix its
# answer instead; test_busy_compares_the_load_with_the_cores tests busy itself.
@pytest.mark.parametrize("machine_busy", [False, True], ids=["idle", "busy"])
def test_map_outputs_keeps_order_and_splits_threads(machine_busy, monkeypatch):
    def blas_threads() -> int:
        return max(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")

    seen = []

    def fit_one(j, plan):
        seen.append((plan, blas_threads()))
        return j * j

    monkeypatch.setattr("greedygp._parallel.busy", lambda cores=None: machine_busy)
    assert map_outputs(fit_one, 4, n_jobs=1, blas_threads=None) == [0, 1, 4, 9]
    assert all(plan.budget is None for plan, _ in seen)  # n_jobs=1 lends no core
    if machine_busy:  # one thread for the whole fit, set once
        assert all(threads_of(plan) == (None, None, 0.0, None) and threads == 1
                   for plan, threads in seen)
    else:
        assert all(threads_of(plan) == (1, None, POOL_MIN_WORK, 1) for plan, _ in seen)
    seen.clear()
    map_outputs(fit_one, 2, n_jobs=1, blas_threads=2)  # an explicit count: for every size
    assert all(threads_of(plan) == (1, 2, 0.0, 1) for plan, _ in seen)
    seen.clear()
    assert map_outputs(fit_one, 4, n_jobs=2, blas_threads=2) == [0, 1, 4, 9]
    # two workers share two threads: one each, set once for the whole parallel section
    assert all(threads_of(plan) == (None, None, 0.0, None) and threads == 1
               for plan, threads in seen)
    assert len({id(plan.budget) for plan, _ in seen}) == 1  # one budget for the workers


def test_cores_beyond_the_outputs_and_idle_workers_go_to_the_budget():
    budgets = []

    def fit_one(j, plan):
        budgets.append(plan.budget.idle)
        return j

    assert map_outputs(fit_one, 1, n_jobs=3, blas_threads=1) == [0]
    assert budgets == [2]  # one output, three cores: two to lend
    # two workers, three outputs: each worker lends its core once no output is left
    plans = []
    map_outputs(lambda j, plan: plans.append(plan), 3, n_jobs=2, blas_threads=2)
    assert plans[0].budget.idle == 2  # both workers' cores, once all were done


def test_map_outputs_raises_the_first_outputs_error():
    def fit_one(j, plan):
        if j in (1, 2):
            raise RuntimeError(f"output {j}")
        return j

    with pytest.raises(RuntimeError, match="output 1"):
        map_outputs(fit_one, 4, n_jobs=2, blas_threads=2)


def test_map_shards_borrows_idle_cores_keeps_order_and_gives_them_back():
    import threading

    budget = CoreBudget(3)
    plan = ThreadPlan(None, None, budget=budget)
    threads = set()
    barrier = threading.Barrier(4, timeout=10)

    def square(x):
        threads.add(threading.get_ident())
        barrier.wait()  # only passes if four shards run at once
        return x * x

    assert list(map_shards(square, range(4), plan)) == [0, 1, 4, 9]
    assert len(threads) == 4 and budget.idle == 3
    assert list(map_shards(lambda x: -x, range(5), None)) == [0, -1, -2, -3, -4]
    taken = budget.borrow(3)
    assert taken == 3 and budget.idle == 0 and budget.borrow(1) == 0  # never waits
    budget.give(taken)

    def fail(x):
        raise ValueError("shard")

    with pytest.raises(ValueError, match="shard"):
        list(map_shards(fail, range(3), plan))
    assert budget.idle == 3  # given back after an error too
    with pytest.raises(ValueError, match="idle"):
        CoreBudget(-1)


def test_row_shards_depend_on_the_row_count_only():
    assert row_shards(100) == [slice(0, 100)]
    assert row_shards(2 * SHARD_MIN_ROWS - 1) == [slice(0, 2 * SHARD_MIN_ROWS - 1)]
    for n in (2 * SHARD_MIN_ROWS, 13_922, 517_783):
        shards = row_shards(n)
        assert 2 <= len(shards) <= MAX_SHARDS
        assert shards[0].start == 0 and shards[-1].stop == n
        assert all(a.stop == b.start for a, b in zip(shards[:-1], shards[1:], strict=True))
        sizes = [s.stop - s.start for s in shards]
        assert max(sizes) - min(sizes) <= 1 and min(sizes) >= SHARD_MIN_ROWS
    # each shard is swept in chunks that tile it exactly, the last one shorter
    assert shard_chunks(slice(100, 350), 100) == [slice(100, 200), slice(200, 300),
                                                  slice(300, 350)]
    assert shard_chunks(slice(5, 5), 100) == []


def test_job_count_is_the_uncapped_worker_count():
    assert job_count(None) == 1 and job_count(5) == 5
    assert job_count(-1) >= 1
    assert worker_count(5, 2) == 2


def sharded_problem(n=2 * SHARD_MIN_ROWS + 500, k=1):
    X, y = rough_problem(n, seed=5)
    Y = np.column_stack([y, np.cos(3 * X[:, 1]), np.sin(2 * X[:, 0])][:k])
    return X, (Y[:, 0] if k == 1 else Y)


def test_sharded_nll_is_the_one_shard_nll_and_bitwise_the_same_on_borrowed_cores():
    from greedygp.dtc import negative_log_likelihood

    X, y = sharded_problem()
    assert len(row_shards(X.shape[0])) == 2
    active = np.arange(0, X.shape[0], 97)
    theta = np.array([np.log(0.7)] * 3 + [0.1, np.log(0.01)])
    # chunks of 600 rows: pass 1 and 2 sum 8 chunks in one shard, or 4 + 4 in two
    alone = negative_log_likelihood(theta, X, y, active, chunk_size=600)
    for idle in (1, 3):
        plan = ThreadPlan(None, None, budget=CoreBudget(idle))
        shared = negative_log_likelihood(theta, X, y, active, chunk_size=600, thread_plan=plan)
        assert shared[0] == alone[0]
        np.testing.assert_array_equal(shared[1], alone[1])
    # against one pass over all the rows in one shard, the sums only regroup
    from greedygp import _blocks

    one_shard = [slice(0, X.shape[0])]
    original = _blocks.row_shards
    try:
        import greedygp.dtc as dtc

        dtc.row_shards = lambda n: one_shard
        whole = negative_log_likelihood(theta, X, y, active, chunk_size=600)
    finally:
        dtc.row_shards = original
    np.testing.assert_allclose(whole[0], alone[0], rtol=1e-12)
    np.testing.assert_allclose(whole[1], alone[1], rtol=1e-9, atol=1e-9 * np.abs(alone[1]).max())


@pytest.mark.parametrize("k, multi_output", [(1, "independent"), (3, "independent"),
                                             (3, "shared")])
def test_fits_on_borrowed_cores_equal_n_jobs_1_exactly(k, multi_output, monkeypatch):
    """One output with n_jobs=2 lends the second core to the M-step's row shards, and so
    does the shared model's one fit; three independent outputs on two workers lend it
    once one worker runs out of outputs."""
    import greedygp.dtc as dtc
    import greedygp.multi_output as shared

    borrowed = []
    original = dtc.map_shards

    def watched(function, shards, plan):
        borrowed.append(plan is not None and plan.budget is not None and plan.budget.idle > 0)
        return original(function, shards, plan)

    monkeypatch.setattr(dtc, "map_shards", watched)
    monkeypatch.setattr(shared, "map_shards", watched)
    X, Y = sharded_problem(k=k)
    common = dict(n_active=25, random_state=2, blas_threads=1, n_em_iter=2, batch_size=8,
                  multi_output=multi_output)
    one = SparseGPRegressor(n_jobs=1, **common).fit(X, Y)
    assert borrowed and not any(borrowed)
    two = SparseGPRegressor(n_jobs=2, **common).fit(X, Y)
    if k == 1 or multi_output == "shared":  # from the start (else: which worker ends first)
        assert any(borrowed)
    for a, b in zip(fitted_arrays(one), fitted_arrays(two), strict=True):
        np.testing.assert_array_equal(a, b)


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

    # an idle machine, whatever the load is now (the busy plan: the [busy] case of
    # test_map_outputs_keeps_order_and_splits_threads)
    monkeypatch.setattr("greedygp._parallel.busy", lambda cores=None: False)
    pool = max(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")
    X, y = smooth_problem(200)
    SparseGPRegressor(n_active=64, batch_size=batch_size, n_em_iter=1, callback=callback).fit(X, y)
    assert threads
    assert set(threads) == ({1} if expect_one else {pool})


def test_busy_compares_the_load_with_the_cores(monkeypatch):
    monkeypatch.setattr("os.getloadavg", lambda: (9.0, 9.0, 9.0))
    assert busy(2) and not busy(16)
    monkeypatch.setattr("os.getloadavg", lambda: (2.4, 0.0, 0.0))
    assert not busy(2)  # a fit's own two threads


def test_an_interrupt_starts_no_further_output(monkeypatch):
    """Ctrl-C while the workers run: the outputs already started finish, no other starts."""
    import threading

    started = []
    release = threading.Event()

    def fit_one(j, plan):
        started.append(j)
        release.wait(10)
        return j

    real_result = __import__("concurrent.futures").futures.Future.result
    calls = []

    def interrupted(self, timeout=None):
        if not calls:
            calls.append(1)
            threading.Timer(0.3, release.set).start()  # the running outputs end after it
            raise KeyboardInterrupt
        return real_result(self, timeout)

    monkeypatch.setattr("concurrent.futures.Future.result", interrupted)
    with pytest.raises(KeyboardInterrupt):
        map_outputs(fit_one, 6, n_jobs=2, blas_threads=2)
    assert sorted(started) == [0, 1]  # the two that were running, and no other


def test_map_shards_yields_lazily_and_returns_the_cores_when_closed():
    """Serially, shard i + 1 starts only once result i was taken (a running sum holds one
    partial); a generator closed early gives its borrowed cores back."""
    calls = []

    def record(x):
        calls.append(x)
        return x

    results = map_shards(record, range(3), None)
    assert calls == []  # nothing runs before the first result is asked for
    assert next(results) == 0 and calls == [0]
    assert next(results) == 1 and calls == [0, 1]
    budget = CoreBudget(1)
    early = map_shards(record, range(4), ThreadPlan(None, None, budget=budget))
    next(early)
    assert budget.idle == 0  # borrowed while the shards run
    early.close()
    assert budget.idle == 1


def test_sum_in_order_adds_into_the_first_shards_arrays():
    from greedygp._parallel import sum_in_order

    a, b = np.array([1.0, 2.0]), np.array([10.0, 20.0])
    (total, count), caches = sum_in_order(iter([(a, 1, "c0"), (b, 2, "c1")]), collect_last=True)
    assert total is a and list(total) == [11.0, 22.0] and count == 3 and caches == ["c0", "c1"]
    (only,), none = sum_in_order(iter([(5.0,)]))
    assert only == 5.0 and none == []


def test_a_sum_that_stops_early_gives_the_cores_back_at_once():
    """A shard result the sum cannot add (or an interrupt while it adds) used to leave
    map_shards' generator open, its borrowed cores held until the traceback was freed."""
    from greedygp._parallel import sum_in_order

    budget = CoreBudget(1)
    plan = ThreadPlan(None, None, budget=budget)
    parts = [(np.zeros(2),), (np.zeros(3),), (np.zeros(2),)]  # the second cannot be added
    with pytest.raises(ValueError, match="broadcast") as info:
        sum_in_order(map_shards(lambda i: parts[i], range(3), plan))
    assert info.traceback is not None  # the frames are still alive here
    assert budget.idle == 1
