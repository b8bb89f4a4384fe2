"""Shared-kernel multi-output DTC against dense per-output references."""

import numpy as np
import pytest
from reference import DenseDTC, exact_gp
from scipy.optimize import approx_fprime

from greedygp.dtc import negative_log_likelihood as single_nll
from greedygp.multi_output import (
    SharedDTCState,
    SharedHyperparameters,
    fit_shared,
    negative_log_likelihood,
    select_block,
)
from greedygp.predictor import predict

ELL = np.array([0.9, 1.3, 1.7])
SF2 = np.array([1.4, 0.6, 2.0])
SN2 = np.array([0.05, 0.2, 0.01])


def problem(n=150, d=3, k=3, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, d))
    W = rng.standard_normal((d, k))
    F = np.sin(X @ W) + 0.5 * np.cos(2 * X[:, :1])
    Y = F + 0.1 * rng.standard_normal((n, k))
    Y = (Y - Y.mean(0)) / Y.std(0)
    return X, Y


def shared_hyp(k=3):
    return SharedHyperparameters(np.log(ELL), np.log(SF2[:k]), np.log(SN2[:k]))


def grown_state(X, Y, m, batch_size, seed=0):
    state = SharedDTCState(X, Y, shared_hyp(Y.shape[1]), m)
    rng = np.random.default_rng(seed)
    while state.m < m:
        block = select_block(state, "me", min(batch_size, m - state.m), rng)
        if block.size == 0:
            break
        state.insert(block)
    return state


@pytest.mark.parametrize("batch_size", [1, 7])
def test_state_equals_dense_per_output_dtc(batch_size):
    X, Y = problem()
    state = grown_state(X, Y, 40, batch_size)
    nlls = state.negative_log_likelihoods()
    Xs = np.random.default_rng(5).standard_normal((20, 3))
    shared = state.shared_predictor()
    mean_s, var_s = shared.predict(Xs, return_var=True)
    for j, out in enumerate(state.predictors()):
        ref = DenseDTC(X, Y[:, j], state.active_set, ELL, SF2[j], SN2[j])
        np.testing.assert_allclose(state.c[:, j], ref.c, rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(nlls[j], ref.nll(), rtol=1e-10)
        mean_ref, var_ref = ref.predict(Xs)
        mean, var = predict(out, Xs, return_var=True)
        np.testing.assert_allclose(mean, mean_ref, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(var, var_ref, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(mean_s[:, j], mean_ref, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(var_s[:, j], var_ref, rtol=1e-6, atol=1e-9)


def test_blocks_equal_one_at_a_time():
    X, Y = problem()
    one = grown_state(X, Y, 30, 1)
    blocks = SharedDTCState(X, Y, shared_hyp(), 30)
    order = one.active_set
    for start in range(0, 30, 8):
        blocks.insert(order[start : start + 8])
    np.testing.assert_array_equal(blocks.active_set, order)
    np.testing.assert_allclose(blocks.c, one.c, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(
        blocks.negative_log_likelihood(), one.negative_log_likelihood(), rtol=1e-11
    )


def test_rebuild_equals_insertion():
    X, Y = problem()
    state = grown_state(X, Y, 30, 4)
    other = shared_hyp().with_vector(shared_hyp().to_vector() + 0.1)
    fresh = SharedDTCState(X, Y, other, 30)
    fresh.insert(state.active_set.copy())
    state.rebuild(other)
    np.testing.assert_allclose(state.c, fresh.c, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(
        state.negative_log_likelihood(), fresh.negative_log_likelihood(), rtol=1e-11
    )


def test_me_picks_largest_residual_across_outputs():
    X, Y = problem()
    state = grown_state(X, Y, 10, 1)
    block = select_block(state, "me", 1, np.random.default_rng(0))
    residual = np.abs(state.residual)
    residual[~state.candidate_mask()] = -1.0
    assert block[0] == np.unravel_index(np.argmax(residual), residual.shape)[0]


def test_every_point_active_is_the_exact_gp():
    X, Y = problem(n=60)
    state = grown_state(X, Y, 60, 16)
    assert state.m == 60
    Xs = np.random.default_rng(3).standard_normal((15, 3))
    mean_s, var_s = state.shared_predictor().predict(Xs, return_var=True)
    for j in range(Y.shape[1]):
        mean, var, nll = exact_gp(X, Y[:, j], Xs, ELL, SF2[j], SN2[j])
        np.testing.assert_allclose(mean_s[:, j], mean, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(var_s[:, j], var, rtol=1e-5, atol=1e-8)
        np.testing.assert_allclose(state.negative_log_likelihoods()[j], nll, rtol=1e-9)


def test_summed_nll_equals_single_output_nlls_and_its_gradient():
    X, Y = problem()
    active = grown_state(X, Y, 25, 5).active_set
    theta = shared_hyp().to_vector()
    nll, grad = negative_log_likelihood(theta, X, Y, active, chunk_size=37)
    d, k = 3, 3
    total = 0.0
    g_ell = np.zeros(d)
    for j in range(k):
        theta_j = np.concatenate([theta[:d], [theta[d + j], theta[d + k + j]]])
        value, g = single_nll(theta_j, X, Y[:, j], active)
        total += value
        g_ell += g[:d]
        np.testing.assert_allclose(grad[d + j], g[d], rtol=1e-7, atol=1e-8)
        np.testing.assert_allclose(grad[d + k + j], g[d + 1], rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(nll, total, rtol=1e-11)
    np.testing.assert_allclose(grad[:d], g_ell, rtol=1e-7, atol=1e-8)


@pytest.mark.parametrize("cache_bytes", [2 << 30, 0])
def test_row_shards_give_the_single_output_nlls_and_the_same_bits_on_borrowed_cores(
    cache_bytes,
):
    """n = 4,600 rows: two row shards of 2,300 in 700-row chunks, with and without the
    kernel cache; on borrowed cores the result keeps its bits (n_jobs > 1)."""
    from greedygp._blocks import row_shards
    from greedygp._parallel import CoreBudget, ThreadPlan

    X, Y = problem(n=4600, seed=3)
    assert len(row_shards(X.shape[0])) == 2
    active = np.arange(0, 4600, 151)
    theta = shared_hyp().to_vector()
    nll, grad = negative_log_likelihood(theta, X, Y, active, chunk_size=700,
                                        cache_bytes=cache_bytes)
    plan = ThreadPlan(None, None, budget=CoreBudget(1))
    again = negative_log_likelihood(theta, X, Y, active, chunk_size=700,
                                    cache_bytes=cache_bytes, thread_plan=plan)
    assert again[0] == nll and plan.budget.idle == 1
    np.testing.assert_array_equal(again[1], grad)
    d, k = 3, 3
    total, g_ell = 0.0, np.zeros(d)
    for j in range(k):
        theta_j = np.concatenate([theta[:d], [theta[d + j], theta[d + k + j]]])
        value, g = single_nll(theta_j, X, Y[:, j], active)
        total += value
        g_ell += g[:d]
    np.testing.assert_allclose(nll, total, rtol=1e-11)
    np.testing.assert_allclose(grad[:d], g_ell, rtol=1e-7, atol=1e-7 * np.abs(g_ell).max())


@pytest.mark.parametrize("kernel_name", ["se", "matern52"])
def test_gradient_matches_finite_differences(kernel_name):
    X, Y = problem(n=90)
    active = np.arange(0, 90, 4)
    theta = shared_hyp().to_vector()

    def value(t):
        return negative_log_likelihood(t, X, Y, active, kernel_name=kernel_name)[0]

    _, grad = negative_log_likelihood(theta, X, Y, active, kernel_name=kernel_name, chunk_size=20)
    numeric = approx_fprime(theta, value, 1e-6)
    np.testing.assert_allclose(grad, numeric, rtol=1e-4, atol=1e-4)


def test_fit_lowers_summed_nll_and_predicts():
    X, Y = problem(n=200)
    hyp0 = SharedHyperparameters(np.zeros(3), np.zeros(3), np.log(np.full(3, 0.5)))
    result = fit_shared(
        X, Y, hyp0, n_active=40, batch_size=8, n_em_iter=3, m_step_iter=5,
        rng=np.random.default_rng(0),
    )  # fmt: skip
    trace = result.nll_trace
    assert trace[-1] < trace[0]
    assert result.n_m_step_accepted >= 1
    state = result.state
    mean, _ = state.shared_predictor().predict(X)
    nmse = np.mean((mean - Y) ** 2, axis=0) / np.var(Y, axis=0)
    assert np.all(nmse < 0.2)


def test_unknown_criterion_is_refused():
    X, Y = problem(n=30)
    with pytest.raises(ValueError, match="not available with multi_output='shared'"):
        fit_shared(X, Y, shared_hyp(), n_active=5, criterion="ig")
    with pytest.raises(ValueError, match="outputs' hyperparameters"):
        SharedDTCState(X, Y[:, :2], shared_hyp(), 5)


def test_estimator_shared_equals_its_per_output_dtc_and_round_trips(tmp_path):
    import greedygp
    from greedygp import SparseGPRegressor

    X, Y = problem(n=200)
    Y = Y * np.array([2.0, 0.5, 3.0]) + 1.0
    model = SparseGPRegressor(
        n_active=30, n_em_iter=2, m_step_iter=3, batch_size=4, multi_output="shared",
        random_state=0,
    ).fit(X, Y)  # fmt: skip
    assert len({tuple(a) for a in model.active_set_}) == 1
    scales = {tuple(np.round(h["lengthscale"], 12)) for h in model.hyperparameters_}
    assert len(scales) == 1
    Xs = X[:25] + 0.1
    mean, std = model.predict(Xs, return_std=True)
    # each output is the DTC of its own hyperparameters with the shared active set
    for j in range(3):
        h = model.hyperparameters_[j]
        xs = (X - model.x_mean_) / model.x_scale_
        ys = (Y[:, j] - model.predictors_[j].y_mean) / model.predictors_[j].y_scale
        s2 = model.predictors_[j].y_scale ** 2
        ref = DenseDTC(
            xs, ys, model.active_set_[j], h["lengthscale"] / model.x_scale_,
            h["signal_var"] / s2, h["noise_var"] / s2,
        )  # fmt: skip
        m_ref, v_ref = ref.predict((Xs - model.x_mean_) / model.x_scale_)
        y_scale = model.predictors_[j].y_scale
        np.testing.assert_allclose(mean[:, j], model.predictors_[j].y_mean + y_scale * m_ref,
                                   rtol=1e-7, atol=1e-8)  # fmt: skip
        np.testing.assert_allclose(std[:, j], y_scale * np.sqrt(v_ref), rtol=1e-6, atol=1e-8)
    path = tmp_path / "shared.ggp"
    model.save(path)
    loaded = greedygp.load(path)
    mean2, std2 = loaded.predict(Xs, return_std=True)
    np.testing.assert_allclose(mean2, mean, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(std2, std, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="'multi_output' parameter of SparseGPRegressor"):
        SparseGPRegressor(multi_output="joint").fit(X, Y)
    with pytest.raises(ValueError, match="not available with multi_output='shared'"):
        SparseGPRegressor(multi_output="shared", criterion="ig").fit(X, Y)
    # fit_shared has the incremental schedule only: "restart" ran it silently
    with pytest.raises(ValueError, match="em_schedule 'restart' is not available"):
        SparseGPRegressor(multi_output="shared", em_schedule="restart").fit(X, Y)


def _fitted_shared(n=200, m=30, kernel_name=None):
    from greedygp import SparseGPRegressor

    X, Y = problem(n=n)
    Y = Y * np.array([2.0, 0.5, 3.0]) + 1.0
    model = SparseGPRegressor(
        n_active=m, n_em_iter=2, m_step_iter=3, batch_size=4, multi_output="shared",
        random_state=1,
    ).fit(X, Y)  # fmt: skip
    return X, Y, model


def test_model_file_version_2_round_trip_and_old_files(tmp_path):
    from greedygp.model_file import (
        SHARED_FORMAT_VERSION,
        ModelFileError,
        decode_model,
        read_model,
    )

    X, Y, model = _fitted_shared()
    path = tmp_path / "shared.ggp"
    model.save(path)
    data = path.read_bytes()
    assert int.from_bytes(data[8:12], "little") == SHARED_FORMAT_VERSION
    contents = read_model(path)
    assert contents.shared is not None
    section, _ = model._shared_section
    np.testing.assert_array_equal(contents.shared.transform, section.transform)
    np.testing.assert_array_equal(contents.shared.var_weights, section.var_weights)
    # re-saving a loaded shared model keeps the section
    import greedygp

    again = tmp_path / "again.ggp"
    greedygp.load(path).save(again)
    assert again.read_bytes()[8:12] == data[8:12]
    # mean-only: version 2 without the arrays
    model.save(tmp_path / "mean.ggp", include_variance=False)
    assert read_model(tmp_path / "mean.ggp").shared.transform is None
    # a version-1 file (independent models) still reads, without a section
    from greedygp import SparseGPRegressor

    SparseGPRegressor(n_active=20, n_em_iter=1).fit(X, Y).save(tmp_path / "v1.ggp")
    v1 = read_model(tmp_path / "v1.ggp")
    assert v1.shared is None
    assert (tmp_path / "v1.ggp").read_bytes()[8:12] == (1).to_bytes(4, "little")
    # the shared flag without version 2 is refused
    bad = bytearray(data)
    bad[8:12] = (1).to_bytes(4, "little")
    with pytest.raises(
        ModelFileError, match="format version 1 cannot have the shared-section flag"
    ):
        decode_model(_with_crc(bad))


def _with_crc(data):
    import zlib

    data = bytearray(data)
    data[-8:-4] = zlib.crc32(bytes(data[:-8])).to_bytes(4, "little")
    return bytes(data)


def _file_version(path) -> int:
    return int.from_bytes(path.read_bytes()[8:12], "little")


def _assert_loads_as_in_memory(model, path, X):
    import greedygp

    loaded = greedygp.load(path)
    mean, std = model.predict(X, return_std=True)
    mean2, std2 = loaded.predict(X, return_std=True)
    np.testing.assert_array_equal(mean2, mean)
    np.testing.assert_array_equal(std2, std)
    return loaded


@pytest.mark.parametrize("forgetting", [1.0, 0.99])
def test_after_partial_fit_the_model_is_still_saved_shared_version_2(tmp_path, forgetting):
    # partial_fit with a fixed active set keeps one kernel and active set for every
    # output, but save() wrote the independent layout (version 1) that the C shared
    # predictor refuses, because its section was the fit's
    X, Y, model = _fitted_shared(m=40)
    model.set_params(forgetting=forgetting).partial_fit(X[:20] * 1.1, Y[:20])
    path = tmp_path / "online.ggp"
    model.save(path)
    assert _file_version(path) == 2
    Xs = X[:30] * 1.3 + 0.05
    loaded = _assert_loads_as_in_memory(model, path, Xs)
    loaded.save(tmp_path / "again.ggp")  # and the loaded model saves version 2 again
    assert _file_version(tmp_path / "again.ggp") == 2
    model.save(tmp_path / "mean.ggp", include_variance=False)
    assert _file_version(tmp_path / "mean.ggp") == 2
    # the section recomputed from the outputs is the fit's to rounding (G up to the
    # eigenvectors' signs: compare the variance's quadratic forms G^T diag(nu_j) G)
    from greedygp.multi_output import shared_section_arrays

    _, _, fitted = _fitted_shared(m=40)
    section, _ = fitted._shared_section
    G, nu = shared_section_arrays(fitted.predictors_)
    for j in range(nu.shape[1]):
        form = G.T @ (nu[:, j, None] * G)
        expected = section.transform.T @ (section.var_weights[:, j, None] * section.transform)
        np.testing.assert_allclose(form, expected, rtol=0, atol=1e-9 * np.abs(expected).max())
    realtime = pytest.importorskip("greedygp.realtime")
    if not realtime.is_available():
        pytest.skip("the C library is not built")
    rt = realtime.SharedRealtimePredictor(path)
    mean, std = model.predict(Xs, return_std=True)
    for i, x in enumerate(Xs):
        mu, latent, _ = rt.predict(x, variance=True)
        np.testing.assert_allclose(mu, mean[i], rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(latent, std[i] ** 2, rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("online", ["growth", "m_step"])
def test_outputs_that_no_longer_share_are_saved_as_version_1(tmp_path, online):
    X, Y, model = _fitted_shared()
    rng = np.random.default_rng(5)
    X_new = rng.uniform(-4, 4, (60, X.shape[1]))
    Y_new = rng.normal(size=(60, Y.shape[1])) * 3.0  # errors that make outputs grow
    if online == "growth":
        model.set_params(max_active=45).partial_fit(X_new, Y_new)
        inputs = [p.active_inputs for p in model.predictors_]
        assert any(not np.array_equal(a, inputs[0]) for a in inputs)
    else:
        model.set_params(buffer_size=100).partial_fit(X_new, Y_new)
        model.online_m_step(max_iter=3)
    path = tmp_path / "online.ggp"
    model.save(path)
    assert _file_version(path) == 1
    _assert_loads_as_in_memory(model, path, X[:20] * 1.2)


def test_a_shared_model_refitted_independent_is_saved_as_version_1(tmp_path):
    X, Y, model = _fitted_shared()
    model.set_params(multi_output="independent").fit(X, Y[:, 0])  # one output: trivially "shared"
    model.save(tmp_path / "one.ggp")
    assert _file_version(tmp_path / "one.ggp") == 1


def test_c_shared_predictor_equals_python(tmp_path):
    realtime = pytest.importorskip("greedygp.realtime")
    if not realtime.is_available():
        pytest.skip("the C library is not built")
    from greedygp.realtime import RealtimeError, RealtimePredictor, SharedRealtimePredictor

    X, Y, model = _fitted_shared(m=40)
    path = tmp_path / "shared.ggp"
    model.save(path)
    Xs = X[:30] * 1.3 + 0.05
    mean, std = model.predict(Xs, return_std=True)
    noise = np.array([h["noise_var"] for h in model.hyperparameters_])
    for float32, rtol in ((False, 1e-9), (True, 1e-4)):
        rt = SharedRealtimePredictor(path, float32=float32)
        assert (rt.n_features, rt.n_outputs, rt.n_active) == (3, 3, 40)
        for i, x in enumerate(Xs):
            mu, latent, noisy = rt.predict(x, variance=True)
            np.testing.assert_allclose(mu, mean[i], rtol=1e-11, atol=1e-11)
            np.testing.assert_allclose(latent, std[i] ** 2, rtol=rtol, atol=1e-10)
            np.testing.assert_allclose(noisy, std[i] ** 2 + noise, rtol=rtol, atol=1e-10)
            np.testing.assert_allclose(rt.predict(x), mu, rtol=0, atol=0)
        rt.close()
    # a corrupted byte is refused by the CRC; the main loader refuses version 2
    data = bytearray(path.read_bytes())
    data[200] ^= 1
    (tmp_path / "bad.ggp").write_bytes(bytes(data))
    with pytest.raises(RealtimeError, match="checksum"):
        SharedRealtimePredictor(tmp_path / "bad.ggp")
    with pytest.raises(RealtimeError, match="SharedRealtimePredictor"):
        RealtimePredictor.load(path)
    with pytest.raises(RealtimeError, match="SharedRealtimePredictor"):
        RealtimePredictor.from_bytes(path.read_bytes())
    model.save(tmp_path / "mean.ggp", include_variance=False)
    rt = SharedRealtimePredictor(tmp_path / "mean.ggp")
    assert not rt.has_variance
    np.testing.assert_allclose(rt.predict(Xs[0]), mean[0], rtol=1e-11)
    with pytest.raises(RealtimeError):
        rt.predict(Xs[0], variance=True)


def test_shared_refuses_float32():
    from greedygp import SparseGPRegressor

    X, Y = problem(n=30)
    with pytest.raises(ValueError, match="float64 only"):
        SparseGPRegressor(multi_output="shared", dtype="float32").fit(X, Y)


# ------------------------------------------------------ scikit-learn's estimator checks
from sklearn.utils.estimator_checks import parametrize_with_checks  # noqa: E402

from greedygp import SparseGPRegressor  # noqa: E402


@parametrize_with_checks(
    [SparseGPRegressor(n_active=15, n_em_iter=1, multi_output="shared", random_state=0)]
)
def test_shared_model_passes_the_sklearn_estimator_checks(estimator, check):
    # get_params/set_params/clone, fit on (n,), (n, 1) and (n, k), predict shapes
    check(estimator)


def test_selection_ties_and_nan_are_ranked_as_for_one_output():
    """Ties at the pool's cut go to the lower rows, a NaN score is chosen last.

    As :meth:`greedygp.criteria.Selector.select` (``top_ranked``, ``_nan_last``): the
    variance criterion's first block (every ``p`` is 1) took an arbitrary tied subset
    from ``np.argpartition`` (rows near 3000 of 3000, where one output takes rows 0, 3,
    4, ...), and a one-point ``me`` selection took a NaN-scored row first.
    """
    from greedygp.criteria import Selector
    from greedygp.dtc import DTCState
    from greedygp.kernels import Hyperparameters

    rng = np.random.default_rng(0)
    n, d = 3000, 2
    X = rng.standard_normal((n, d))
    Y = rng.standard_normal((n, 2))
    hyp = SharedHyperparameters(np.zeros(d), np.zeros(2), np.log([0.1, 0.1]))
    state = SharedDTCState(X, Y, hyp, 40)
    single = DTCState(X, Y[:, 0], Hyperparameters(np.zeros(d), 0.0, np.log(0.1)), 40)
    for count in (1, 16):
        np.testing.assert_array_equal(
            select_block(state, "variance", count, np.random.default_rng(0)),
            Selector("variance", rng=np.random.default_rng(0)).select(single, count),
        )
    state.insert(np.array([0, 1, 2]))
    residual = np.max(np.abs(state.Y - state.c), axis=1)
    state.c[5, 0] = np.nan
    finite = np.flatnonzero(state.candidate_mask() & (np.arange(n) != 5))
    best = finite[np.argmax(residual[finite])]
    assert select_block(state, "me", 1, rng).tolist() == [best]
    assert 5 not in select_block(state, "me", 8, rng)
