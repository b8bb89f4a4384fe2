"""partial_fit and greedygp.online against dense references (DESIGN §8)."""

from __future__ import annotations

import copy

import numpy as np
import pytest

import greedygp
from greedygp import SparseGPRegressor
from greedygp.online import GrowthRule, OnlineDTC, givens_update


def _data(n: int, seed: int, shift: float = 0.0, d: int = 3, k: int = 1):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-2.0, 2.0, size=(n, d)) + shift
    directions = np.random.default_rng(99).normal(size=(k, d))  # one function per output
    Y = np.column_stack(
        [np.sin(X @ directions[j]) + 0.3 * j + 0.05 * rng.normal(size=n) for j in range(k)]
    )
    return X, (Y[:, 0] if k == 1 else Y)


def _fitted(k: int = 1, n_active: int = 12, **params) -> tuple[SparseGPRegressor, np.ndarray]:
    X, y = _data(80, 0, k=k)
    model = SparseGPRegressor(n_active=n_active, n_em_iter=1, m_step_iter=3, random_state=0)
    model.set_params(**params)
    return model.fit(X, y), X


def _dense_dtc_mean(model: SparseGPRegressor, X_rows, Y_rows, weights, X_test) -> np.ndarray:
    """Batch DTC mean for every output: same active set and hyperparameters, dense solve.

    ``mu = K_*I (sn2 K_I + K_IX W K_XI)^-1 K_IX W y`` in standardised units.
    """
    Y_rows = np.asarray(Y_rows).reshape(len(X_rows), -1)
    Z = (X_rows - model.x_mean_) / model.x_scale_
    Z_test = (X_test - model.x_mean_) / model.x_scale_
    means = []
    for j, out in enumerate(model.predictors_):
        kernel = out.hyperparameters.kernel()
        sn2 = out.hyperparameters.noise_var
        y = (Y_rows[:, j] - out.y_mean) / out.y_scale
        X_I = out.active_inputs
        K_I = kernel.evaluate(X_I, X_I)
        K_IX = kernel.evaluate(X_I, Z)
        A = sn2 * K_I + (K_IX * weights) @ K_IX.T
        a = np.linalg.solve(A, K_IX @ (weights * y))
        means.append(out.y_mean + out.y_scale * kernel.evaluate(Z_test, X_I) @ a)
    return np.column_stack(means)


def _relative_error(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a).reshape(len(a), -1), np.asarray(b).reshape(len(b), -1)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@pytest.mark.parametrize("block", [1, 5, 40])
@pytest.mark.parametrize("k", [1, 2])
def test_fixed_set_update_equals_batch_dtc(block: int, k: int):
    model, X0 = _fitted(k=k)
    _, y0 = _data(80, 0, k=k)
    X1, y1 = _data(60, 1, shift=0.5, k=k)
    for start in range(0, len(X1), block):
        model.partial_fit(X1[start : start + block], y1[start : start + block])
    X_all = np.vstack([X0, X1])
    Y_all = np.concatenate([y0, y1])
    X_test, _ = _data(30, 2, shift=0.3)
    X_eval = np.vstack([X_all, X_test])
    reference = _dense_dtc_mean(model, X_all, Y_all, np.ones(len(X_all)), X_eval)
    assert _relative_error(model.predict(X_eval), reference) < 1e-8
    assert model.n_samples_seen_ == 140
    # the fixed active set is the fit's
    for active, out in zip(model.active_set_, model.predictors_, strict=True):
        assert len(active) == out.n_active


def test_row_by_row_equals_blocks_and_variance_matches_refit_factors():
    model_rows, _ = _fitted()
    model_block, _ = _fitted()
    X1, y1 = _data(30, 1, shift=0.5)
    for i in range(len(X1)):
        model_rows.partial_fit(X1[i : i + 1], y1[i : i + 1])
    model_block.partial_fit(X1, y1)
    X_test, _ = _data(20, 2)
    mean_r, std_r = model_rows.predict(X_test, return_std=True)
    mean_b, std_b = model_block.predict(X_test, return_std=True)
    assert _relative_error(mean_r, mean_b) < 1e-10
    assert _relative_error(std_r, std_b) < 1e-10


def test_givens_update_matches_refactorisation():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(7, 7))
    M = A @ A.T + 0.5 * np.eye(7)
    L_M = np.linalg.cholesky(M)
    r = rng.normal(size=7)
    b = np.linalg.solve(L_M, r)
    v, y = rng.normal(size=7), 0.7
    givens_update(L_M, b, v, y)
    expected = np.linalg.cholesky(M + np.outer(v, v))
    np.testing.assert_allclose(L_M, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b, np.linalg.solve(expected, r + v * y), rtol=1e-12)


@pytest.mark.parametrize("block", [1, 7, 50])
def test_forgetting_equals_weighted_batch_posterior(block: int):
    lam = 0.97
    model, X0 = _fitted(forgetting=lam)
    _, y0 = _data(80, 0)
    X1, y1 = _data(50, 1, shift=0.8)
    for start in range(0, len(X1), block):
        model.partial_fit(X1[start : start + block], y1[start : start + block])
    # row i of the stream is followed by 49 - i newer rows; the fit's rows by all 50
    weights = np.concatenate([np.full(80, lam**50), lam ** np.arange(49, -1, -1.0)])
    X_all = np.vstack([X0, X1])
    X_test, _ = _data(30, 2, shift=0.5)
    X_eval = np.vstack([X_all, X_test])
    reference = _dense_dtc_mean(model, X_all, np.concatenate([y0, y1]), weights, X_eval)
    assert _relative_error(model.predict(X_eval), reference) < 1e-8
    unweighted = _dense_dtc_mean(model, X_all, np.concatenate([y0, y1]), np.ones(130), X_eval)
    assert _relative_error(model.predict(X_eval), unweighted) > 1e-4  # forgetting did act


def test_forgetting_keeps_the_prior():
    """After many rows only the prior ``sn2 I`` is left of old data: ``M`` stays regular."""
    model, _ = _fitted(forgetting=0.5)
    X1, y1 = _data(200, 4, shift=40.0)  # far from every active point: v ~ 0
    model.partial_fit(X1, y1)
    state = model._online[0]
    sn2 = state.noise_var
    np.testing.assert_allclose(state.L_M @ state.L_M.T, sn2 * np.eye(state.m), atol=1e-10 * sn2)


def _snapshot(model: SparseGPRegressor) -> list:
    items = [model.n_samples_seen_, model.x_mean_.copy(), model.x_scale_.copy()]
    for out in model.predictors_:
        items += [out.alpha.copy(), out.chol_active.copy(), out.chol_m.copy()]
        items += [out.active_inputs.copy(), out.y_mean, out.y_scale]
    if model._online is not None:
        for state in model._online:
            items += [a.copy() for a in state._arrays()]
    return items


def _assert_bitwise_equal(before: list, after: list) -> None:
    assert len(before) == len(after)
    for x, y in zip(before, after, strict=True):
        if isinstance(x, np.ndarray):
            assert x.tobytes() == y.tobytes()
        else:
            assert x == y


@pytest.mark.parametrize("warm", [False, True])
@pytest.mark.parametrize("max_active", [None, 14])
def test_bad_rows_rejected_and_model_unchanged(warm: bool, max_active):
    model, _ = _fitted(k=2, max_active=max_active)
    X1, Y1 = _data(10, 1, k=2)
    if warm:
        model.partial_fit(X1, Y1)
    before = _snapshot(model)
    bad_x = X1.copy()
    bad_x[3, 1] = np.nan
    bad_y = Y1.copy()
    bad_y[7, 1] = np.inf
    cases = [
        (bad_x, Y1, "NaN"),
        (X1, bad_y, "NaN or inf"),
        (X1[:, :2], Y1, "features"),
        (X1, Y1[:, 0], "shape"),
        (X1, Y1[:5], "shape"),
        (X1, Y1 + 1j, "real numbers"),  # was taken without its imaginary part
        (X1, Y1.astype(str), "real numbers"),
    ]
    for X_bad, Y_bad, message in cases:
        with pytest.raises(ValueError, match=message):
            model.partial_fit(X_bad, Y_bad)
        _assert_bitwise_equal(before, _snapshot(model))


@pytest.mark.parametrize("max_active", [None, 14])
def test_interrupted_update_leaves_the_model_unchanged(monkeypatch, max_active):
    # Ctrl-C (not an Exception) in the second output's update left the first output's
    # state updated: the retried rows then counted twice there
    model, _ = _fitted(k=2, max_active=max_active)
    X1, Y1 = _data(10, 1, k=2)
    model.partial_fit(X1[:3], Y1[:3])
    twin = copy.deepcopy(model)
    before = _snapshot(model)
    calls = []
    update = OnlineDTC.update

    def interrupted(state, Z, y):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        update(state, Z, y)

    monkeypatch.setattr(OnlineDTC, "update", interrupted)
    with pytest.raises(KeyboardInterrupt):
        model.partial_fit(X1[3:], Y1[3:])
    monkeypatch.setattr(OnlineDTC, "update", update)
    _assert_bitwise_equal(before, _snapshot(model))
    model.partial_fit(X1[3:], Y1[3:])
    twin.partial_fit(X1[3:], Y1[3:])
    _assert_bitwise_equal(_snapshot(twin), _snapshot(model))


def test_bad_online_parameters():
    model, _ = _fitted()
    X1, y1 = _data(5, 1)
    for params, message in [
        ({"forgetting": 0.0}, "forgetting"),
        ({"forgetting": 1.5}, "forgetting"),
        ({"max_active": 3}, "max_active"),
        ({"max_active": 20, "growth_variance": 1.0}, "growth_variance"),
    ]:
        before = _snapshot(model)
        model.set_params(**params)
        with pytest.raises(ValueError, match=message):
            model.partial_fit(X1, y1)
        _assert_bitwise_equal(before, _snapshot(model))
        model.set_params(forgetting=1.0, max_active=None, growth_variance=0.05)


def test_unfitted_partial_fit_is_fit():
    X, y = _data(60, 0)
    a = SparseGPRegressor(n_active=10, n_em_iter=1, random_state=0).partial_fit(X, y)
    b = SparseGPRegressor(n_active=10, n_em_iter=1, random_state=0).fit(X, y)
    np.testing.assert_array_equal(a.predict(X), b.predict(X))


def test_memory_does_not_grow_with_rows():
    model, _ = _fitted()
    X1, y1 = _data(300, 1)
    model.partial_fit(X1[:10], y1[:10])
    sizes = [a.nbytes for a in model._online[0]._arrays()]
    for start in range(10, 300, 50):
        model.partial_fit(X1[start : start + 50], y1[start : start + 50])
    assert [a.nbytes for a in model._online[0]._arrays()] == sizes


def test_saved_and_loaded_model_continues_the_same(tmp_path):
    model, _ = _fitted()
    X1, y1 = _data(40, 1, shift=0.5)
    model.partial_fit(X1[:20], y1[:20])
    path = tmp_path / "online.ggp"
    model.save(path)
    loaded = greedygp.load(path)
    model.partial_fit(X1[20:], y1[20:])
    loaded.partial_fit(X1[20:], y1[20:])  # b recovered from alpha, L and L_M
    X_test, _ = _data(20, 2)
    assert _relative_error(loaded.predict(X_test), model.predict(X_test)) < 1e-8
    # the rows seen before the save count too (a loaded model counted from the fit's 80)
    assert loaded.n_samples_seen_ == model.n_samples_seen_ == 120
    assert loaded.n_samples_ == 80


# ------------------------------------------------------------------ growth
def _state(model: SparseGPRegressor) -> OnlineDTC:
    return OnlineDTC.from_predictor(model.predictors_[0], model._online_b[0])


def test_insertion_leaves_the_mean_unchanged_and_removal_is_exact():
    model, X0 = _fitted(n_active=10)
    _, y0 = _data(80, 0)
    state = _state(model)
    Z0 = (X0 - model.x_mean_) / model.x_scale_
    a_before = state.kernel.evaluate(Z0, state.active_inputs) @ state.prediction_vector()
    z = np.array([0.1, -0.2, 0.3])
    k = state.kernel.evaluate(state.active_inputs, z[None, :])[:, 0]
    from greedygp._linalg import solve_lower

    v = solve_lower(state.L, k)
    state._insert(z, v, state.kernel.signal_var - v @ v)
    a_after = state.kernel.evaluate(Z0, state.active_inputs) @ state.prediction_vector()
    np.testing.assert_allclose(a_after, a_before, rtol=1e-10, atol=1e-12)

    # removing a fitted active point equals the batch DTC without it (exact, given S)
    state = _state(model)
    state._remove(3)
    out = model.predictors_[0]
    reduced = model.__class__()
    reduced.x_mean_, reduced.x_scale_ = model.x_mean_, model.x_scale_
    reduced.predictors_ = [state.predictor(out.y_mean, out.y_scale)]
    X_test, _ = _data(25, 2)
    reference = _dense_dtc_mean(reduced, X0, y0, np.ones(80), X_test)
    mean = out.y_mean + out.y_scale * (
        state.kernel.evaluate((X_test - model.x_mean_) / model.x_scale_, state.active_inputs)
        @ state.prediction_vector()
    )
    assert _relative_error(mean, reference) < 1e-8


def test_growth_respects_budget_and_follows_new_region():
    X0, y0 = _data(150, 0)
    X1, y1 = _data(150, 5, shift=25.0)  # a region the fit never saw
    X_test, y_test = _data(200, 6, shift=25.0)
    fixed = SparseGPRegressor(n_active=10, n_em_iter=1, random_state=0).fit(X0, y0)
    growing = SparseGPRegressor(
        n_active=10, n_em_iter=1, random_state=0, max_active=13, growth_error=1.0
    ).fit(X0, y0)
    fixed.partial_fit(X1, y1)
    sizes = []
    for i in range(len(X1)):
        growing.partial_fit(X1[i : i + 1], y1[i : i + 1])
        sizes.append(growing.predictors_[0].n_active)
    assert max(sizes) == 13 and sizes[-1] == 13  # grew to the budget, then replaced
    new_region = growing.predictors_[0].active_inputs * growing.x_scale_ + growing.x_mean_
    assert np.sum(new_region.min(axis=1) > 20.0) >= 3  # new points replaced old ones
    err_fixed = np.sqrt(np.mean((fixed.predict(X_test) - y_test) ** 2))
    err_growing = np.sqrt(np.mean((growing.predict(X_test) - y_test) ** 2))
    assert err_growing < 0.5 * err_fixed


def test_growth_rule_validation():
    with pytest.raises(ValueError, match="max_active"):
        GrowthRule(0)
    with pytest.raises(ValueError, match="growth_error"):
        GrowthRule(5, error=-1.0)


def test_growth_with_forgetting_and_two_outputs_saves_and_loads(tmp_path):
    X0, Y0 = _data(100, 0, k=2)
    X1, Y1 = _data(60, 5, shift=25.0, k=2)
    model = SparseGPRegressor(
        n_active=8, n_em_iter=1, random_state=0, max_active=11, forgetting=0.98, growth_error=1.0
    ).fit(X0, Y0)
    for i in range(len(X1)):
        model.partial_fit(X1[i : i + 1], Y1[i : i + 1])
    assert all(8 < out.n_active <= 11 for out in model.predictors_)
    for state in model._online:  # S, r and L_M stay consistent through growth and removal
        M = state.S + state.noise_var * np.eye(state.m)
        np.testing.assert_allclose(state.L_M @ state.L_M.T, M, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(state.L_M @ state.b, state.r, rtol=1e-9, atol=1e-12)
    path = tmp_path / "grown.ggp"
    model.save(path)
    loaded = greedygp.load(path)
    np.testing.assert_allclose(loaded.predict(X1), model.predict(X1), rtol=1e-12)


# ------------------------------------------------ online M-step on a row buffer
def test_buffer_m_step_equals_batch_refit_with_new_hyperparameters():
    model, X0 = _fitted(k=2, buffer_size=1000)
    _, y0 = _data(80, 0, k=2)
    X1, y1 = _data(60, 1, shift=0.5, k=2)
    model.partial_fit(X1[:25], y1[:25])
    before = [out.hyperparameters.to_vector() for out in model.predictors_]
    accepted = model.online_m_step(max_iter=10)
    after = [out.hyperparameters.to_vector() for out in model.predictors_]
    assert any(accepted)
    assert any(not np.allclose(a, b) for a, b in zip(before, after, strict=True))
    model.partial_fit(X1[25:], y1[25:])  # online updates go on under the new hyperparameters
    X_all, Y_all = np.vstack([X0, X1]), np.concatenate([y0, y1])
    X_eval = np.vstack([X_all, _data(30, 2, shift=0.3)[0]])
    reference = _dense_dtc_mean(model, X_all, Y_all, np.ones(len(X_all)), X_eval)
    assert _relative_error(model.predict(X_eval), reference) < 1e-8


def test_buffer_m_step_lowers_the_buffer_nll_and_drops_older_rows():
    from greedygp.dtc import negative_log_likelihood

    model, _ = _fitted(buffer_size=50, forgetting=0.99)
    X1, y1 = _data(120, 3, shift=1.0)
    model.partial_fit(X1, y1)
    buffer = model._online_buffer
    assert len(buffer) == 50 and buffer.total == 200
    Z, Y = buffer.rows()
    np.testing.assert_allclose(Z, (X1[-50:] - model.x_mean_) / model.x_scale_)
    state = model._online[0]
    X_I = state.active_inputs.copy()
    dummy = np.arange(X_I.shape[0])

    def buffer_nll(hyp) -> float:
        return negative_log_likelihood(hyp.to_vector(), Z, Y[:, 0], dummy, active_inputs=X_I)[0]

    nll_before = buffer_nll(state.hyperparameters)
    assert model.online_m_step(max_iter=15) == [True]
    assert buffer_nll(model._online[0].hyperparameters) < nll_before
    # the posterior is the forgetting-weighted batch DTC of the buffer rows alone
    weights = 0.99 ** np.arange(49, -1, -1)
    X_test = _data(20, 4, shift=0.5)[0]
    reference = _dense_dtc_mean(model, X1[-50:], y1[-50:], weights, X_test)
    assert _relative_error(model.predict(X_test), reference) < 1e-8


def test_buffer_nll_with_active_inputs_equals_the_row_form():
    from greedygp.dtc import negative_log_likelihood

    rng = np.random.default_rng(5)
    X = rng.normal(size=(40, 3))
    y = rng.normal(size=40)
    theta = np.array([0.1, -0.2, 0.3, 0.2, -1.0])
    active = np.array([3, 7, 11, 20])
    row_form = negative_log_likelihood(theta, X, y, active)
    input_form = negative_log_likelihood(theta, X, y, np.arange(4), active_inputs=X[active].copy())
    np.testing.assert_allclose(input_form[0], row_form[0], rtol=1e-12)
    np.testing.assert_allclose(input_form[1], row_form[1], rtol=1e-10, atol=1e-12)


def test_online_m_step_swap_is_atomic_and_predictions_stay_valid():
    import threading

    model, _ = _fitted(buffer_size=400)
    X1, y1 = _data(200, 1, shift=0.5)
    model.partial_fit(X1[:100], y1[:100])
    X_test = _data(15, 2)[0]
    old = model.predict(X_test)
    seen: list[np.ndarray] = []
    worker = threading.Thread(target=model.online_m_step, kwargs={"max_iter": 10})
    worker.start()
    while worker.is_alive():
        seen.append(model.predict(X_test))
    worker.join()
    new = model.predict(X_test)
    assert not np.array_equal(old, new)
    # every prediction made during the M-step is the old model's or the new one's
    for mean in seen:
        assert np.array_equal(mean, old) or np.array_equal(mean, new)


def test_online_m_step_with_concurrent_updates_loses_no_row():
    import threading

    model, X0 = _fitted(buffer_size=1000)
    _, y0 = _data(80, 0)
    X1, y1 = _data(300, 1, shift=0.5)
    model.partial_fit(X1[:20], y1[:20])
    worker = threading.Thread(target=model.online_m_step, kwargs={"max_iter": 10})
    worker.start()
    for row in range(20, 300):  # the control loop goes on: one row at a time
        model.partial_fit(X1[row : row + 1], y1[row : row + 1])
        assert np.all(np.isfinite(model.predict(X1[row : row + 1])))
    worker.join()
    X_all, Y_all = np.vstack([X0, X1]), np.concatenate([y0, y1])
    reference = _dense_dtc_mean(model, X_all, Y_all, np.ones(len(X_all)), X_all)
    # The M-step's length scales (about 17 and 32 on unit-scale inputs) and noise (3e-3)
    # leave K_I poorly conditioned, so round-off alone reaches 4e-9 to 1.2e-8 depending on
    # the BLAS; one lost row moves the mean by 1.5e-3. 1e-6 separates the two. The 1e-8
    # exactness bound is tested with fixed hyperparameters above.
    assert _relative_error(model.predict(X_all), reference) < 1e-6
    assert model._online_buffer.total == 380


def test_online_m_step_errors():
    model, _ = _fitted()
    with pytest.raises(ValueError, match="buffer_size"):
        model.online_m_step()
    model.set_params(buffer_size=0)
    with pytest.raises(ValueError, match="buffer_size"):
        model.partial_fit(*_data(3, 1))
    model.set_params(buffer_size=10)
    with pytest.raises(ValueError, match="max_iter"):
        model.online_m_step(max_iter=0)
    with pytest.raises(ValueError, match="fitted|not fitted"):
        SparseGPRegressor(buffer_size=10).online_m_step()


class _NamedTable:
    """The two things of a DataFrame (or Series, ``name=``) that the estimators read:
    column names and ``__array__`` (pandas itself is not a test dependency)."""

    def __init__(self, values, columns=None, name=None):
        self._values = np.asarray(values, dtype=np.float64)
        self.ndim = self._values.ndim
        self.shape = self._values.shape
        if columns is not None:
            self.columns = list(columns)
        self.name = name

    def __len__(self):
        return self.shape[0]

    def __array__(self, dtype=None, copy=None):
        return self._values if dtype is None else self._values.astype(dtype)


def _tables():
    yield lambda values, columns: _NamedTable(values, columns=columns)
    try:
        import pandas as pd
    except ImportError:
        return
    yield lambda values, columns: pd.DataFrame(values, columns=columns)


@pytest.mark.parametrize("table", list(_tables()))
def test_partial_fit_refuses_targets_named_in_another_order(table):
    # partial_fit took np.asarray(y): a DataFrame with the target columns reordered
    # updated each output with another output's rows, silently
    X, Y = _two_outputs()
    model = SparseGPRegressor(n_active=15, n_em_iter=0, random_state=0)
    model.fit(X, table(Y, ["tau1", "tau2"]))
    assert list(model.target_names_) == ["tau1", "tau2"]
    before = model.predict(X[:5])
    with pytest.raises(ValueError, match=r"\['tau2', 'tau1'\] are not the targets"):
        model.partial_fit(X[:10], table(Y[:10, ::-1], ["tau2", "tau1"]))
    with pytest.raises(ValueError, match="are not the targets"):
        model.partial_fit(X[:10], table(Y[:10], ["tau1", "other"]))
    np.testing.assert_array_equal(model.predict(X[:5]), before)  # unchanged
    model.partial_fit(X[:10], table(Y[:10], ["tau1", "tau2"]))  # the same names
    model.partial_fit(X[10:20], Y[10:20])  # a plain array: no names to compare
    single = SparseGPRegressor(n_active=15, n_em_iter=0, random_state=0)
    single.fit(X, _NamedTable(Y[:, 0], name="tau1"))
    with pytest.raises(ValueError, match="are not the targets"):
        single.partial_fit(X[:10], _NamedTable(Y[:10, 1], name="tau2"))


def _two_outputs():
    rng = np.random.default_rng(4)
    X = rng.uniform(-3, 3, (120, 2))
    return X, np.column_stack([np.sin(X[:, 0]), 3.0 * np.cos(X[:, 1])])


def test_a_wrong_target_shape_is_reported_as_given():
    # the message showed the (t, 1) that a 1-D y becomes, not the shape the caller passed
    X, Y = _two_outputs()
    model = SparseGPRegressor(n_active=15, n_em_iter=0, random_state=0).fit(X, Y[:, 0])
    with pytest.raises(ValueError, match=r"expected targets of shape \(10,\) .* got shape \(5,\)$"):
        model.partial_fit(X[:10], Y[:5, 0])
