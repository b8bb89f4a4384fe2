"""The Dask-sharded DTC fit (greedygp.distributed) against the single-process fit."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest

pytest.importorskip("distributed", reason="the dask extra is not installed")
da = pytest.importorskip("dask.array")
import dask  # noqa: E402
from distributed import Client, LocalCluster  # noqa: E402

from greedygp.checkpoint import CheckpointError  # noqa: E402
from greedygp.criteria import Selector  # noqa: E402
from greedygp.distributed import (  # noqa: E402
    ShardLostError,
    fit_dtc_distributed,
)
from greedygp.dtc import DTCState, negative_log_likelihood  # noqa: E402
from greedygp.em import fit_dtc, grow  # noqa: E402
from greedygp.kernels import Hyperparameters  # noqa: E402
from greedygp.predictor import predict  # noqa: E402

N, D, M = 500, 3, 40


def _data(n: int = N, seed: int = 0):
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, D))
    y = np.sin(2 * X[:, 0]) * np.cos(X[:, 1]) + 0.3 * rng.standard_normal(n)
    X_test = rng.standard_normal((60, D))
    return X, y, X_test


HYP = Hyperparameters.from_values(1.0, 1.0, 0.1, D)


def _cluster(n_workers: int, processes: bool):
    cluster = LocalCluster(
        n_workers=n_workers,
        processes=processes,
        threads_per_worker=1,
        dashboard_address=":0",
        silence_logs=40,
    )
    return cluster, Client(cluster)


@pytest.fixture(scope="module", params=[1, 2, 4], ids=lambda k: f"{k}workers")
def thread_client(request):
    cluster, client = _cluster(request.param, processes=False)
    yield client
    client.close()
    cluster.close()


@pytest.fixture(scope="module")
def process_client():
    cluster, client = _cluster(2, processes=True)
    yield client
    client.close()
    cluster.close()


def _assert_same_model(ref_state, state, X_test, tol: float = 1e-10) -> None:
    np.testing.assert_array_equal(ref_state.active_set, state.active_set)
    mean_ref, var_ref = predict(ref_state.predictor(), X_test, return_var=True)
    mean, var = predict(state.predictor(), X_test, return_var=True)
    np.testing.assert_allclose(mean, mean_ref, rtol=0, atol=tol)
    np.testing.assert_allclose(var, var_ref, rtol=0, atol=tol)


@pytest.mark.parametrize(
    ("criterion", "batch_size"),
    [
        ("me", 1),
        ("me", 8),
        ("ig", 4),
        ("cs", 1),
        ("variance", 1),
        ("variance", 5),  # ties: all p = sf2 in the first block; lower rows first in both
        ("random", 1),
        ("random", 8),
        ("sb", 1),
        ("sb", 4),
    ],
)
def test_fixed_hyperparameters_equal_single_process(thread_client, criterion, batch_size):
    """Same seed: ``random`` and ``sb`` draw the single-process fit's candidates."""
    X, y, X_test = _data()

    def selector() -> Selector:
        return Selector(criterion, n_candidates=7, rng=np.random.default_rng(5))

    ref = fit_dtc(X, y, HYP, n_active=M, selector=selector(), batch_size=batch_size, n_em_iter=0)
    res = fit_dtc_distributed(
        thread_client,
        X,
        y,
        HYP,
        n_active=M,
        selector=selector(),
        batch_size=batch_size,
        n_em_iter=0,
    )
    _assert_same_model(ref.state, res.state, X_test)
    assert res.nll_trace[-1] == pytest.approx(ref.nll_trace[-1], rel=1e-12)


@pytest.mark.slow
def test_em_fit_equal_single_process_on_processes(process_client):
    """Generalized EM (two M-steps, rebuilds) on worker processes, dask-array input."""
    X, y, X_test = _data()
    kwargs = dict(n_active=24, batch_size=8, n_em_iter=2, m_step_iter=2)
    ref = fit_dtc(X, y, HYP, selector=Selector("me"), **kwargs)
    X_dask = da.from_array(X, chunks=(123, D))  # uneven chunks, grouped into 2 shards
    y_dask = da.from_array(y, chunks=123)
    res = fit_dtc_distributed(
        process_client, X_dask, y_dask, HYP, selector=Selector("me"), **kwargs
    )
    np.testing.assert_allclose(
        res.hyperparameters.to_vector(), ref.hyperparameters.to_vector(), rtol=0, atol=1e-10
    )
    np.testing.assert_allclose(res.nll_trace, ref.nll_trace, rtol=1e-12)
    _assert_same_model(ref.state, res.state, X_test)


@pytest.mark.parametrize("kernel", ["se", "matern52"])
def test_sharded_nll_and_gradient_match_dtc(thread_client, kernel):
    X, y, X_test = _data()
    hyp = Hyperparameters.from_values(1.0, 1.0, 0.1, D, kernel_name=kernel)
    ref = fit_dtc(X, y, hyp, n_active=M, selector=Selector("me"), batch_size=8, n_em_iter=0)
    res = fit_dtc_distributed(
        thread_client, X, y, hyp, n_active=M, selector=Selector("me"), batch_size=8, n_em_iter=0
    )
    _assert_same_model(ref.state, res.state, X_test)
    theta = hyp.to_vector() + np.array([0.2, -0.1, 0.3, 0.1, 0.5])
    nll_ref, grad_ref = negative_log_likelihood(
        theta, X, y, res.state.active_set, kernel_name=kernel
    )
    nll, grad = res.state.distributed_nll(theta)
    assert nll == pytest.approx(nll_ref, rel=1e-12)
    np.testing.assert_allclose(grad, grad_ref, rtol=1e-9, atol=1e-9)
    # and the gradient is the NLL's: central differences in the first log-lengthscale
    h = 1e-5
    e = np.zeros_like(theta)
    e[0] = h
    fd = (res.state.distributed_nll(theta + e)[0] - res.state.distributed_nll(theta - e)[0]) / (
        2 * h
    )
    assert grad[0] == pytest.approx(fd, rel=1e-5)


class _Interrupt(Exception):
    pass


def test_interrupted_fit_resumes_from_last_em_step(thread_client, tmp_path):
    X, y, X_test = _data()
    kwargs = dict(n_active=M, batch_size=4, n_em_iter=3, m_step_iter=2)
    full = fit_dtc_distributed(thread_client, X, y, HYP, selector=Selector("me"), **kwargs)
    path = tmp_path / "fit.npz"

    def stop_after_second_m_step(progress):
        if progress.stage == "m_step" and progress.em_iteration == 2:
            raise _Interrupt

    with pytest.raises(_Interrupt):
        fit_dtc_distributed(
            thread_client,
            X,
            y,
            HYP,
            selector=Selector("me"),
            checkpoint=path,
            callback=stop_after_second_m_step,
            **kwargs,
        )
    assert path.exists()
    resumed = fit_dtc_distributed(
        thread_client, X, y, HYP, selector=Selector("me"), checkpoint=path, **kwargs
    )
    assert resumed.resumed_from == 2
    np.testing.assert_allclose(resumed.nll_trace, full.nll_trace, rtol=1e-10)
    _assert_same_model(full.state, resumed.state, X_test, tol=1e-8)
    with pytest.raises(ValueError, match="n_em_iter"):
        fit_dtc_distributed(
            thread_client,
            X,
            y,
            HYP,
            selector=Selector("me"),
            checkpoint=path,
            **{**kwargs, "n_em_iter": 4},
        )


def test_a_resumed_fit_records_the_optimiser_outcome_of_the_whole_fit(thread_client, tmp_path):
    from greedygp.distributed import _load_checkpoint, _save_checkpoint

    X, y, _ = _data()
    kwargs = dict(n_active=M, batch_size=4, n_em_iter=3, m_step_iter=2)
    full = fit_dtc_distributed(thread_client, X, y, HYP, selector=Selector("me"), **kwargs)
    assert full.optimizer.n_runs == 3
    path = tmp_path / "fit.npz"

    def stop_after_second_m_step(progress):
        if progress.stage == "m_step" and progress.em_iteration == 2:
            raise _Interrupt

    def interrupted() -> None:
        path.unlink(missing_ok=True)
        with pytest.raises(_Interrupt):
            fit_dtc_distributed(thread_client, X, y, HYP, selector=Selector("me"),
                                checkpoint=path, callback=stop_after_second_m_step, **kwargs)

    interrupted()
    resumed = fit_dtc_distributed(
        thread_client, X, y, HYP, selector=Selector("me"), checkpoint=path, **kwargs
    )
    assert resumed.resumed_from == 2
    assert resumed.optimizer == full.optimizer  # every M-step, not the last one only
    assert resumed.optimizer_unknown_runs == full.optimizer_unknown_runs == 0
    # a checkpoint written before the record was saved: it resumes, its two M-steps are
    # counted (runs, accepted) and marked unknown for status and failed evaluations
    interrupted()
    saved = _load_checkpoint(path)
    for key in ("optimizer_status", "optimizer_message", "optimizer_n_failed",
                "optimizer_unknown_runs"):
        del saved[key]
    _save_checkpoint(path, **saved)
    old = fit_dtc_distributed(
        thread_client, X, y, HYP, selector=Selector("me"), checkpoint=path, **kwargs
    )
    assert old.optimizer.n_runs == 3 and old.optimizer_unknown_runs == 2
    assert old.optimizer.n_accepted == full.optimizer.n_accepted
    assert old.optimizer.status >= 0  # the third M-step's, known
    # a checkpoint written after that resume keeps the unknown count
    assert int(_load_checkpoint(path)["optimizer_unknown_runs"]) == 2


def test_an_unreadable_checkpoint_is_refused_by_name(thread_client, tmp_path):
    X, y, _ = _data()
    kwargs = dict(n_active=M, batch_size=4, n_em_iter=1, m_step_iter=1, selector=Selector("me"))
    path = tmp_path / "fit.npz"
    fit_dtc_distributed(thread_client, X, y, HYP, checkpoint=path, **kwargs)
    good = path.read_bytes()
    np.save(tmp_path / "array.npy", np.zeros(3))
    middle = len(good) // 2
    for content in (b"", good[:middle], b"hello world", (tmp_path / "array.npy").read_bytes(),
                    good[:middle] + bytes([good[middle] ^ 0xFF]) + good[middle + 1 :]):
        path.write_bytes(content)  # EOFError, BadZipFile, a pickle ValueError, ...
        with pytest.raises(CheckpointError, match="fit.npz' is unreadable .*remove it"):
            fit_dtc_distributed(thread_client, X, y, HYP, checkpoint=path, **kwargs)
    np.savez(path, n=len(X))
    with pytest.raises(CheckpointError, match="not one of fit_dtc_distributed .*theta"):
        fit_dtc_distributed(thread_client, X, y, HYP, checkpoint=path, **kwargs)
    # the estimators' checkpoint is a directory: IsADirectoryError from np.load
    with pytest.raises(CheckpointError, match="is a directory; .*pass a file path"):
        fit_dtc_distributed(thread_client, X, y, HYP, checkpoint=tmp_path, **kwargs)


def test_a_client_closed_mid_fit_gives_a_clear_error_and_resumes(tmp_path):
    # the actor handle raised distributed's RuntimeError("Worker holding Actor was
    # lost") on the method lookup, before any future: not ShardLostError
    X, y, X_test = _data()
    kwargs = dict(n_active=M, batch_size=4, n_em_iter=3, m_step_iter=2, selector=Selector("me"))
    path = tmp_path / "fit.npz"
    cluster, client = _cluster(1, processes=False)
    try:
        full = fit_dtc_distributed(client, X, y, HYP, **kwargs)

        def close_after_second_m_step(progress):
            if progress.stage == "m_step" and progress.em_iteration == 2:
                client.close()

        with pytest.raises(ShardLostError, match="same checkpoint= path to resume"):
            fit_dtc_distributed(
                client, X, y, HYP, checkpoint=path, callback=close_after_second_m_step, **kwargs
            )
    finally:
        client.close()
        cluster.close()
    cluster, client = _cluster(1, processes=False)
    try:
        resumed = fit_dtc_distributed(client, X, y, HYP, checkpoint=path, **kwargs)
    finally:
        client.close()
        cluster.close()
    assert resumed.resumed_from == 2
    np.testing.assert_allclose(resumed.nll_trace, full.nll_trace, rtol=1e-10)
    _assert_same_model(full.state, resumed.state, X_test, tol=1e-8)


def test_concurrent_checkpoint_writes_stay_whole(tmp_path):
    # both writers used the same PATH.tmp.npz: one's rename found it gone, or the file
    # renamed into place was the other's half-written one
    import threading

    from greedygp.distributed import _load_checkpoint, _save_checkpoint

    path = tmp_path / "fit.npz"
    state = {key: np.arange(2000.0) for key in (
        "theta", "active", "done_m_steps", "nll_trace", "n_m_step_accepted", "rng_state",
        "in_growth")}
    errors = []

    def write() -> None:
        try:
            for _ in range(40):
                _save_checkpoint(path, **state)
        except Exception as error:  # noqa: BLE001 (reported below)
            errors.append(error)

    threads = [threading.Thread(target=write) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert np.array_equal(_load_checkpoint(path)["theta"], state["theta"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fit.npz"]


@pytest.mark.slow
def test_killed_worker_gives_a_clear_error():
    """~30 s here: the scheduler's detection of the lost worker dominates."""
    X, y, _ = _data(n=600)
    cluster, client = _cluster(2, processes=True)
    # fail fast on the dead worker's address instead of the default 30 s connect retries
    timeouts = dask.config.set({"distributed.comm.timeouts.connect": "2s"})
    try:
        pids = client.run(os.getpid)
        victim = pids[sorted(pids)[1]]
        blocks = []

        def kill_midway(progress):
            blocks.append(progress)
            if len(blocks) == 4:
                os.kill(victim, signal.SIGKILL)

        with pytest.raises(ShardLostError, match="row shard"):
            fit_dtc_distributed(
                client,
                X,
                y,
                HYP,
                n_active=60,
                selector=Selector("me"),
                n_em_iter=1,
                m_step_iter=2,
                callback=kill_midway,
            )
    finally:
        timeouts.__exit__(None, None, None)
        client.close()
        cluster.close()


def test_bad_input_is_refused(thread_client):
    X, y, _ = _data()
    with pytest.raises(ValueError, match="same n"):
        fit_dtc_distributed(thread_client, X, y[:-1], HYP, n_active=M, selector=Selector("me"))
    with pytest.raises(ValueError, match="dtype"):
        fit_dtc_distributed(
            thread_client, X, y, HYP, n_active=M, selector=Selector("me"), dtype="float16"
        )
    X_d, y_d = da.from_array(X, chunks=(100, D)), da.from_array(y, chunks=100)
    with pytest.raises(ValueError, match="same n"):  # not dask's "Chunks do not add up"
        fit_dtc_distributed(thread_client, X_d, y[:-1], HYP, n_active=M, selector=Selector("me"))
    with pytest.raises(ValueError, match="y has unknown chunk sizes"):
        fit_dtc_distributed(
            thread_client, X_d, y_d[y_d > -100], HYP, n_active=M, selector=Selector("me")
        )
    with pytest.raises(ValueError, match="checkpoint_blocks must be an integer"):
        fit_dtc_distributed(
            thread_client, X, y, HYP, n_active=M, selector=Selector("me"), checkpoint_blocks=1.5
        )
    # lists are arrays, as for the in-memory fit
    res = fit_dtc_distributed(
        thread_client, X.tolist(), y.tolist(), HYP, n_active=5, selector=Selector("me"),
        n_em_iter=0,
    )
    assert res.state.m == 5


@pytest.mark.parametrize("criterion", ["me", "sb"])
def test_float32_shards_equal_single_process_float32_state(thread_client, criterion):
    """dtype="float32": the sharded V in float32 follows DTCState(dtype="float32")."""
    X, y, X_test = _data()

    def selector() -> Selector:
        return Selector(criterion, n_candidates=7, rng=np.random.default_rng(2))

    ref = DTCState(X, y, HYP, M, dtype="float32", track_u2=False)
    grow(ref, selector(), M, 4)
    res = fit_dtc_distributed(
        thread_client,
        X,
        y,
        HYP,
        n_active=M,
        selector=selector(),
        batch_size=4,
        n_em_iter=0,
        dtype="float32",
    )
    # float32 rounding of per-shard against whole-n products: keyed by float32's eps
    _assert_same_model(ref, res.state, X_test, tol=1e-4)
    theta = HYP.to_vector() + 0.1
    nll_ref, grad_ref = negative_log_likelihood(theta, X, y, ref.active_set, dtype="float32")
    nll, grad = res.state.distributed_nll(theta, dtype="float32")
    assert nll == pytest.approx(nll_ref, rel=1e-5)
    np.testing.assert_allclose(grad, grad_ref, rtol=1e-3, atol=1e-3 * np.abs(grad_ref).max())


def test_resume_in_the_middle_of_growth(thread_client, tmp_path):
    """checkpoint_blocks: a fit stopped between blocks resumes with the same random stream."""
    X, y, X_test = _data()
    kwargs = dict(n_active=M, batch_size=4, n_em_iter=0)
    full = fit_dtc_distributed(
        thread_client,
        X,
        y,
        HYP,
        selector=Selector("random", rng=np.random.default_rng(1)),
        **kwargs,
    )
    path = tmp_path / "growth.npz"

    def stop_at_20(progress):
        if progress.stage == "select" and progress.n_active == 20:
            raise _Interrupt

    with pytest.raises(_Interrupt):
        fit_dtc_distributed(
            thread_client,
            X,
            y,
            HYP,
            selector=Selector("random", rng=np.random.default_rng(1)),
            checkpoint=path,
            checkpoint_blocks=1,
            callback=stop_at_20,
            **kwargs,
        )
    resumed = fit_dtc_distributed(
        thread_client,
        X,
        y,
        HYP,
        selector=Selector("random", rng=np.random.default_rng(99)),
        checkpoint=path,
        checkpoint_blocks=1,
        **kwargs,
    )
    _assert_same_model(full.state, resumed.state, X_test, tol=1e-8)
    with pytest.raises(ValueError, match="criterion"):
        fit_dtc_distributed(
            thread_client, X, y, HYP, selector=Selector("me"), checkpoint=path, **kwargs
        )


# ------------------------------------------------------------------ estimator door
def _fitted_attributes(model) -> set[str]:
    return {name for name in vars(model) if name.endswith("_") and not name.startswith("__")}


def _assert_same_estimator(ref, model, X_test, tol: float = 1e-10) -> None:
    assert _fitted_attributes(model) == _fitted_attributes(ref)
    for active_ref, active in zip(ref.active_set_, model.active_set_, strict=True):
        np.testing.assert_array_equal(active, active_ref)
    np.testing.assert_allclose(model.x_mean_, ref.x_mean_, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(model.x_scale_, ref.x_scale_, rtol=1e-14)
    # L-BFGS-B amplifies the rounding of the per-shard sums (docs/distributed.md)
    np.testing.assert_allclose(model.theta_, ref.theta_, rtol=0, atol=1e-9)
    mean_ref, std_ref = ref.predict(X_test, return_std=True)
    mean, std = model.predict(X_test, return_std=True)
    np.testing.assert_allclose(mean, mean_ref, rtol=0, atol=tol)
    np.testing.assert_allclose(std, std_ref, rtol=0, atol=tol)
    np.testing.assert_array_equal(model.n_iter_, ref.n_iter_)
    np.testing.assert_allclose(
        model.log_marginal_likelihood_value_, ref.log_marginal_likelihood_value_, rtol=1e-10
    )


def test_estimator_on_dask_arrays_equals_in_memory_fit(thread_client, criterion="sb"):
    """SparseGPRegressor.fit(dask X, dask Y): same model as fit(X, Y), per output."""
    from greedygp import SparseGPRegressor

    X, y, X_test = _data()
    X = 3.0 * X + 1.0  # not standardised: the cluster's mean / std must do it
    Y = np.column_stack([y, np.cos(X[:, 2]) + 0.1 * y])
    params = dict(
        n_active=24,
        criterion=criterion,
        batch_size=4,
        n_em_iter=2,
        m_step_iter=2,
        n_candidates=5,
        random_state=3,
    )
    ref = SparseGPRegressor(**params).fit(X, Y)
    seen = []
    model = SparseGPRegressor(**params, callback=seen.append).fit(
        da.from_array(X, chunks=(130, 2)), da.from_array(Y, chunks=(70, 1))
    )
    _assert_same_estimator(ref, model, 3.0 * X_test + 1.0)
    assert {p.output for p in seen} == {0, 1} and seen[-1].stage == "done"
    # the M-steps' outcome is recorded on the cluster too
    assert model.n_optimizer_runs_.tolist() == ref.n_optimizer_runs_.tolist() == [2, 2]
    assert model.optimizer_status_.tolist() == ref.optimizer_status_.tolist()
    # prediction on a dask array maps over its row chunks, lazily
    X_test_dask = da.from_array(3.0 * X_test + 1.0, chunks=(25, D))
    mean, std = model.predict(X_test_dask, return_std=True)
    assert isinstance(mean, da.Array) and mean.shape == (60, 2)
    mean_np, std_np = model.predict(3.0 * X_test + 1.0, return_std=True)
    np.testing.assert_allclose(mean.compute(), mean_np, rtol=0, atol=1e-12)
    np.testing.assert_allclose(std.compute(), std_np, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        ref.predict(X_test_dask).compute(), ref.predict(3.0 * X_test + 1.0), atol=1e-12
    )


def test_predict_on_dask_array_with_an_empty_row_chunk(thread_client):
    """A chunk left empty by boolean indexing predicts as no rows, not as an error."""
    from greedygp import SparseGPRegressor

    X, y, X_test = _data(n=200)
    X_d = da.from_array(X, chunks=(50, D))
    for Y in (y, np.column_stack([y, -y])):
        model = SparseGPRegressor(n_active=8, n_em_iter=0).fit(X, Y)
        keep = np.ones(len(X), dtype=bool)
        keep[50:100] = False  # chunk 1 keeps no row
        X_kept = X_d[da.from_array(keep, chunks=50)]
        assert np.isnan(X_kept.chunks[0]).all()  # unknown chunk sizes, as after a filter
        expected_mean, expected_std = model.predict(X[keep], return_std=True)
        np.testing.assert_allclose(model.predict(X_kept).compute(), expected_mean, atol=1e-12)
        mean, std = model.predict(X_kept, return_std=True)
        np.testing.assert_allclose(mean.compute(), expected_mean, atol=1e-12)
        np.testing.assert_allclose(std.compute(), expected_std, atol=1e-12)


def test_no_workers_or_a_closed_client_is_a_clear_error():
    """No worker: refused at once (a Dask computation would wait forever); closed: said so."""
    import concurrent.futures

    from greedygp import SparseGPRegressor

    X, y, _ = _data(n=100)
    X_d, y_d = da.from_array(X, chunks=50), da.from_array(y, chunks=50)
    cluster, client = _cluster(0, processes=False)
    pool = concurrent.futures.ThreadPoolExecutor(1)
    try:
        fit = pool.submit(SparseGPRegressor(n_active=5, n_em_iter=0).fit, X_d, y_d)
        with pytest.raises(ValueError, match="no workers"):
            fit.result(timeout=60)  # without the check: waits for a worker forever
        with pytest.raises(ValueError, match="no workers"):
            fit_dtc_distributed(client, X, y, HYP, n_active=5, selector=Selector("me"))
    finally:
        pool.shutdown(wait=False)
        client.close()
        cluster.close()
    with pytest.raises(ValueError, match="client is closed"):
        fit_dtc_distributed(client, X, y, HYP, n_active=5, selector=Selector("me"))


def test_estimator_on_dask_arrays_refuses_what_it_cannot_do(thread_client, monkeypatch):
    import distributed

    from greedygp import SparseGPRegressor

    X, y, X_test = _data()
    X_d, y_d = da.from_array(X, chunks=100), da.from_array(y, chunks=100)
    with pytest.raises(ValueError, match="prior_mean"):
        SparseGPRegressor(n_active=10, prior_mean=lambda A: A[:, 0]).fit(X_d, y_d)
    with pytest.raises(ValueError, match="optimize_max_samples"):
        SparseGPRegressor(n_active=10, optimize_max_samples=100).fit(X_d, y_d)
    with pytest.raises(ValueError, match="shared"):
        SparseGPRegressor(n_active=10, multi_output="shared").fit(X_d, y_d)
    with pytest.raises(ValueError, match="rows"):
        SparseGPRegressor(n_active=10).fit(X_d, y_d[:-1])
    with pytest.raises(ValueError, match="X has unknown chunk sizes"):  # not "X has nan rows"
        SparseGPRegressor(n_active=10).fit(X_d[X_d[:, 0] > -100], y)
    bad = X.copy()
    bad[7, 1] = np.nan
    with pytest.raises(ValueError, match="X column 1 contains NaN"):
        SparseGPRegressor(n_active=10).fit(da.from_array(bad, chunks=100), y_d)
    model = SparseGPRegressor(n_active=10, n_em_iter=0).fit(X_d, y_d)
    with pytest.raises(ValueError, match="return_cov"):
        model.predict(da.from_array(X_test, chunks=20), return_cov=True)

    def no_client():
        raise ValueError("No clients found")

    monkeypatch.setattr(distributed, "default_client", no_client)
    with pytest.raises(ValueError, match="no Client is running"):
        SparseGPRegressor(n_active=10).fit(X_d, y_d)


@pytest.mark.slow
def test_estimator_on_worker_processes(process_client):
    """The estimator door on 2 worker processes (pickled actors, real transfers).

    ~60 s on this loaded 2-core machine (process start-up and actor round trips).
    """
    from greedygp import SparseGPRegressor

    X, y, X_test = _data(n=300)
    params = dict(n_active=16, batch_size=8, n_em_iter=1, m_step_iter=1, random_state=0)
    ref = SparseGPRegressor(**params).fit(X, y)
    model = SparseGPRegressor(**params).fit(
        da.from_array(X, chunks=(100, D)), da.from_array(y, chunks=100)
    )
    _assert_same_estimator(ref, model, X_test)


def test_a_resume_with_other_data_or_settings_is_refused(thread_client, tmp_path):
    # only n, n_active, n_em_iter, batch size, schedule and criterion were checked: a
    # resume with float32, another m_step_iter or the same-size data reversed went on
    # silently and mixed two fits (hyperparameters 2.6e-5, 9.8e-2 and 2.4 apart)
    X, y, _ = _data()
    kwargs = dict(n_active=M, batch_size=4, n_em_iter=2, m_step_iter=2)
    path = tmp_path / "fit.npz"
    fit_dtc_distributed(thread_client, X, y, HYP, selector=Selector("me"), checkpoint=path,
                        **kwargs)
    for change, match in (
        ({"dtype": "float32"}, "dtype"),
        ({"m_step_iter": 5}, "m_step_iter"),
        ({"X": X[::-1], "y": y[::-1]}, "other data"),
        ({"hyperparameters": HYP.with_vector(HYP.to_vector() + 0.1)}, "theta0"),
    ):
        call = {"X": X, "y": y, "hyperparameters": HYP, **kwargs, **change}
        with pytest.raises(ValueError, match=match):
            fit_dtc_distributed(thread_client, call.pop("X"), call.pop("y"),
                                call.pop("hyperparameters"), selector=Selector("me"),
                                checkpoint=path, **call)
    # the same call still resumes (the completed fit: nothing left to compute)
    again = fit_dtc_distributed(thread_client, X, y, HYP, selector=Selector("me"),
                                checkpoint=path, **kwargs)
    assert again.resumed_from == 2


@pytest.mark.parametrize(("criterion", "batch_size"), [("me", 1), ("me", 8), ("sb", 1), ("sb", 4)])
def test_nan_scores_are_ranked_last_as_in_the_single_process_fit(
    thread_client, monkeypatch, criterion, batch_size
):
    """A NaN score is chosen last (criteria._nan_last), by the shards' top lists and the SB pick.

    The score functions are patched alike on both paths: ``me`` makes every residual
    above 0.1 NaN (most rows, so a shard has fewer finite scores than its top list is
    long: its cut was NaN and it sent no candidate); ``sb`` makes the best score NaN
    (``np.argmax`` took it).
    """
    import greedygp.criteria as criteria
    import greedygp.distributed as distributed

    if criterion == "me":
        def patched(residual):
            score = np.abs(residual)
            return np.where(score > 0.1, np.nan, score)

        monkeypatch.setattr(criteria, "me_score", patched)
        monkeypatch.setattr(distributed, "me_score", patched)
    else:
        original = criteria.sb_scores

        def patched(*args):
            score = np.array(original(*args), dtype=np.float64)
            score[int(np.argmax(score))] = np.nan
            return score

        monkeypatch.setattr(criteria, "sb_scores", patched)
        monkeypatch.setattr(distributed, "sb_scores", patched)
    X, y, X_test = _data()

    def selector() -> Selector:
        return Selector(criterion, n_candidates=7, rng=np.random.default_rng(5))

    ref = fit_dtc(X, y, HYP, n_active=M, selector=selector(), batch_size=batch_size, n_em_iter=0)
    res = fit_dtc_distributed(
        thread_client, X, y, HYP, n_active=M, selector=selector(), batch_size=batch_size,
        n_em_iter=0,
    )  # fmt: skip
    _assert_same_model(ref.state, res.state, X_test)
