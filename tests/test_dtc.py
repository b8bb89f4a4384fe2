"""DTC state: incremental and block updates against dense references."""

import numpy as np
import pytest
from reference import DenseDTC, exact_gp, smooth_problem
from scipy.linalg import solve_triangular
from scipy.optimize import approx_fprime

from greedygp._linalg import gram_of_lower_inverse, lower_inverse, solve_lower
from greedygp.dtc import DTCState, RankOneContraction, negative_log_likelihood
from greedygp.kernels import Hyperparameters
from greedygp.predictor import predict

ELL = np.array([0.9, 1.3, 1.7])
SF2, SN2 = 1.4, 0.05


def hyp(d=3):
    return Hyperparameters.from_values(ELL[:d], SF2, SN2, d)


def assert_state_matches_dense(state, X, y):
    ref = DenseDTC(X, y, state.active_set, ELL, SF2, SN2)
    np.testing.assert_allclose(state.c, ref.c, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(np.maximum(state.p, 0), np.maximum(ref.p, 0), atol=1e-9)
    np.testing.assert_allclose(state.posterior_var, ref.s, rtol=1e-7, atol=1e-9)
    b = state.b[: state.m]
    np.testing.assert_allclose(b @ b, ref.b_norm_sq(), rtol=1e-9)
    np.testing.assert_allclose(state.negative_log_likelihood(), ref.nll(), rtol=1e-10)
    np.testing.assert_allclose(state.prediction_vector(), ref.a, rtol=1e-7, atol=1e-9)


def test_single_insertions_match_dense_at_every_step():
    X, y = smooth_problem(80)
    state = DTCState(X, y, hyp(), capacity=30)
    order = np.random.default_rng(1).permutation(80)[:30]
    for i in order:
        assert state.insert(np.array([i])).tolist() == [i]
        assert_state_matches_dense(state, X, y)


@pytest.mark.parametrize("block_sizes", [[5, 7, 1, 12], [24], [3] * 8])
def test_block_insertions_match_dense_and_singles(block_sizes):
    X, y = smooth_problem(90)
    order = np.random.default_rng(2).permutation(90)[: sum(block_sizes)]
    blocks = DTCState(X, y, hyp(), capacity=len(order))
    start = 0
    for size in block_sizes:
        blocks.insert(order[start : start + size])
        start += size
        assert_state_matches_dense(blocks, X, y)
    singles = DTCState(X, y, hyp(), capacity=len(order))
    for i in order:
        singles.insert(np.array([i]))
    m = singles.m
    np.testing.assert_array_equal(blocks.active_set, singles.active_set)
    for name in ("c", "p", "u2"):
        np.testing.assert_allclose(getattr(blocks, name), getattr(singles, name), atol=1e-10)
    np.testing.assert_allclose(blocks.L_M[:m, :m], singles.L_M[:m, :m], atol=1e-10)
    np.testing.assert_allclose(blocks.V[:m], singles.V[:m], atol=1e-9)
    np.testing.assert_allclose(blocks.b[:m], singles.b[:m], atol=1e-10)


def test_all_points_active_gives_exact_gp():
    X, y = smooth_problem(60)
    Xs = np.random.default_rng(3).standard_normal((25, 3))
    state = DTCState(X, y, hyp(), capacity=60)
    for start in range(0, 60, 16):
        state.insert(np.arange(start, min(start + 16, 60)))
    assert state.m == 60
    mean, var = predict(state.predictor(), Xs, return_var=True)
    ref_mean, ref_var, ref_nll = exact_gp(X, y, Xs, ELL, SF2, SN2)
    np.testing.assert_allclose(mean, ref_mean, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(var, ref_var, rtol=1e-6, atol=1e-10)
    np.testing.assert_allclose(state.negative_log_likelihood(), ref_nll, rtol=1e-10)


def test_prediction_matches_dense_dtc():
    X, y = smooth_problem(100)
    Xs = np.random.default_rng(4).standard_normal((30, 3))
    state = DTCState(X, y, hyp(), capacity=20)
    state.insert(np.arange(0, 100, 5))
    mean, var = predict(state.predictor(), Xs, return_var=True, chunk_size=7)
    ref_mean, ref_var = DenseDTC(X, y, state.active_set, ELL, SF2, SN2).predict(Xs)
    np.testing.assert_allclose(mean, ref_mean, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(var, ref_var, rtol=1e-7, atol=1e-10)


def test_duplicates_are_dropped_not_fatal():
    X, y = smooth_problem(40)
    X = np.vstack([X, X[:10]])  # exact duplicates of the first ten rows
    y = np.concatenate([y, y[:10]])
    state = DTCState(X, y, hyp(), capacity=50)
    accepted = state.insert(np.array([0, 40, 1, 41, 2]))
    assert accepted.tolist() == [0, 1, 2]
    assert not state.available[[40, 41]].any()
    # a duplicate of an already active point is dropped too
    assert state.insert(np.array([42, 3])).tolist() == [3]
    assert_state_matches_dense(state, X, y)


def test_nll_function_matches_dense_and_state():
    X, y = smooth_problem(70)
    active = np.arange(0, 70, 3)
    theta = hyp().to_vector()
    nll, _ = negative_log_likelihood(theta, X, y, active, chunk_size=16)
    np.testing.assert_allclose(nll, DenseDTC(X, y, active, ELL, SF2, SN2).nll(), rtol=1e-10)


@pytest.mark.parametrize("chunk_size", [13, 1000])
def test_nll_gradient_matches_finite_differences(chunk_size):
    X, y = smooth_problem(60)
    active = np.arange(0, 60, 4)
    theta = hyp().to_vector() + np.random.default_rng(5).normal(0, 0.1, 5)
    _, grad = negative_log_likelihood(theta, X, y, active, chunk_size=chunk_size)

    def f(t):
        return negative_log_likelihood(t, X, y, active)[0]

    fd = approx_fprime(theta, f, 1e-6)
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-5)


def test_rebuild_matches_dense_and_fresh_insertion():
    X, y = smooth_problem(90)
    order = np.random.default_rng(7).permutation(90)[:40]
    new = Hyperparameters.from_values(ELL * 1.3, SF2 * 0.8, SN2 * 2.0, 3)
    state = DTCState(X, y, hyp(), capacity=40)
    for start in range(0, 40, 8):
        state.insert(order[start : start + 8])
    state.rebuild(new, block_size=16)
    fresh = DTCState(X, y, new, capacity=40)
    for i in order:
        fresh.insert(np.array([i]))
    np.testing.assert_array_equal(state.active_set, fresh.active_set)
    ref = DenseDTC(X, y, state.active_set, ELL * 1.3, SF2 * 0.8, SN2 * 2.0)
    np.testing.assert_allclose(state.c, ref.c, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(state.posterior_var, ref.s, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(state.negative_log_likelihood(), ref.nll(), rtol=1e-10)
    np.testing.assert_allclose(state.prediction_vector(), ref.a, rtol=1e-7, atol=1e-9)
    m = state.m
    np.testing.assert_allclose(state.L_M[:m, :m], fresh.L_M[:m, :m], atol=1e-10)
    np.testing.assert_allclose(state.u2, fresh.u2, atol=1e-10)


def test_rebuild_drops_points_that_became_duplicates():
    X, y = smooth_problem(60)
    X[7] = X[3] + 1e-3  # a near-duplicate that a long length scale cannot tell apart
    state = DTCState(X, y, hyp(), capacity=20)
    state.insert(np.array([3, 7, 11, 20]))
    assert state.m == 4
    state.rebuild(Hyperparameters.from_values(ELL * 1e3, SF2, SN2, 3))
    assert 7 not in state.active_set.tolist() and state.m < 4
    ref = DenseDTC(X, y, state.active_set, ELL * 1e3, SF2, SN2)
    np.testing.assert_allclose(state.c, ref.c, rtol=1e-6, atol=1e-8)


def test_untracked_u2_gives_the_same_state_and_computes_u2_on_demand():
    X, y = smooth_problem(90)
    order = np.random.default_rng(8).permutation(90)[:36]
    tracked = DTCState(X, y, hyp(), capacity=36)
    lazy = DTCState(X, y, hyp(), capacity=36, track_u2=False)
    for start in range(0, 36, 6):
        tracked.insert(order[start : start + 6])
        lazy.insert(order[start : start + 6])
        np.testing.assert_allclose(lazy.c, tracked.c, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(lazy.u2, tracked.u2, rtol=1e-9, atol=1e-12)
    assert_state_matches_dense(lazy, X, y)


@pytest.mark.parametrize("kernel_name", ["matern52", "matern32"])
@pytest.mark.parametrize("cache_bytes", [2 << 30, 0])
def test_nll_gradient_of_other_kernels_matches_finite_differences(kernel_name, cache_bytes):
    # K' != K: the sf2 entry contracts W with K, the length scales with K'
    X, y = smooth_problem(60)
    active = np.arange(0, 60, 4)
    theta = hyp().to_vector() + np.random.default_rng(6).normal(0, 0.1, 5)

    def f(t):
        return negative_log_likelihood(
            t, X, y, active, chunk_size=17, cache_bytes=cache_bytes, kernel_name=kernel_name
        )

    _, grad = f(theta)
    fd = approx_fprime(theta, lambda t: f(t)[0], 1e-6)
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-5)


def test_nll_with_large_blocks_matches_small_chunks():
    # m >= 256 takes the blocked lower solve in _linalg; chunk sizes must not matter
    rng = np.random.default_rng(8)
    X = rng.standard_normal((700, 3))
    y = np.sin(X).sum(axis=1) + 0.1 * rng.standard_normal(700)
    active = rng.choice(700, 300, replace=False)
    # ell = 0.7: cond(K_I) ~ 4e7 (at ell = 2 it is 1e19, jittered, rounding-dominated)
    theta = Hyperparameters.from_values(np.full(3, 0.7), 1.0, 0.1, 3).to_vector()
    big = negative_log_likelihood(theta, X, y, active, chunk_size=700)
    small = negative_log_likelihood(theta, X, y, active, chunk_size=50, cache_bytes=0)
    np.testing.assert_allclose(big[0], small[0], rtol=1e-11)
    np.testing.assert_allclose(big[1], small[1], rtol=1e-8, atol=1e-8)


def test_contraction_with_whole_weights_equals_the_rank_one_form():
    rng = np.random.default_rng(9)
    m, c, d = 7, 11, 3
    K = rng.random((m, c))
    W0 = rng.standard_normal((m, c))
    u, v = rng.standard_normal(m), rng.standard_normal(c)
    Z = rng.standard_normal((c, d))
    Z_I = rng.standard_normal((m, d))
    rank_one = RankOneContraction(m, d)
    rank_one.add(W0 * K, K, u, v, K.T @ u, Z)
    whole = RankOneContraction(m, d)
    whole.add_weights(W0 - np.outer(u, v), K, K, Z)
    np.testing.assert_allclose(whole.hyper_gradient(Z_I), rank_one.hyper_gradient(Z_I))
    ell = np.array([0.5, 1.0, 2.0])
    np.testing.assert_allclose(
        whole.input_gradient(Z_I, ell), rank_one.input_gradient(Z_I, ell), atol=1e-12
    )
    # direct: sum_ij W_ij dK_ij/dlog ell_k = sum_ij E_ij (z_ik - z_jk)^2 (SE: K' = K)
    E = (W0 - np.outer(u, v)) * K
    direct = [np.sum(E * (Z_I[:, None, k] - Z[None, :, k]) ** 2) for k in range(d)]
    np.testing.assert_allclose(whole.hyper_gradient(Z_I)[:d], direct, rtol=1e-10)
    np.testing.assert_allclose(whole.hyper_gradient(Z_I)[d], E.sum(), rtol=1e-12)


@pytest.mark.parametrize("k, r", [(300, 200), (1000, 130), (257, 128)])
def test_lower_solves_and_inverses_match_dense(k, r):
    rng = np.random.default_rng(k)
    A = rng.standard_normal((k, k))
    L = np.linalg.cholesky(A @ A.T / k + np.eye(k))
    B = rng.standard_normal((k, r))
    X = solve_lower(L, B)  # k >= 256 and r >= 128: the blocked path
    np.testing.assert_allclose(L @ X, B, atol=1e-12)
    np.testing.assert_allclose(X, solve_triangular(L, B, lower=True), rtol=1e-10, atol=1e-12)
    L_inv = lower_inverse(L)
    np.testing.assert_allclose(L_inv @ L, np.eye(k), atol=1e-12)
    np.testing.assert_array_equal(np.triu(L_inv, 1), 0.0)
    np.testing.assert_allclose(gram_of_lower_inverse(L_inv), np.linalg.inv(L @ L.T), atol=1e-10)
    X32 = solve_lower(L.astype(np.float32), B.astype(np.float32))
    assert X32.dtype == np.float32
    np.testing.assert_allclose(X32, X, rtol=1e-3, atol=1e-4)


@pytest.mark.parametrize("B", [1, 2, 7, 32])
def test_blocks_of_b_match_singles_dense_and_central_differences(B):
    """Blocks of B against one-at-a-time insertion and the dense DTC (mean, variance, NLL),
    and the NLL gradient on that set against central differences of the dense NLL."""
    X, y = smooth_problem(100, seed=11)
    order = np.random.default_rng(11).permutation(100)[:64]
    blocks, singles = DTCState(X, y, hyp(), capacity=64), DTCState(X, y, hyp(), capacity=64)
    for start in range(0, 64, B):
        blocks.insert(order[start : start + B])
    for i in order:
        singles.insert(np.array([i]))
    np.testing.assert_array_equal(blocks.active_set, singles.active_set)
    for name in ("c", "p", "u2"):
        np.testing.assert_allclose(getattr(blocks, name), getattr(singles, name), atol=1e-10)
    ref = DenseDTC(X, y, blocks.active_set, ELL, SF2, SN2)
    np.testing.assert_allclose(blocks.c, ref.c, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(blocks.posterior_var, ref.s, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(blocks.negative_log_likelihood(), ref.nll(), rtol=1e-10)
    # a itself (entries up to 150 here) is as ill-determined as K_I (64 of 100 rows):
    # the predictions below are what it must get right
    Xs = np.random.default_rng(0).standard_normal((20, 3))
    mean, var = predict(blocks.predictor(), Xs, return_var=True)
    ref_mean, ref_var = DenseDTC(X, y, blocks.active_set, ELL, SF2, SN2).predict(Xs)
    np.testing.assert_allclose(mean, ref_mean, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(var, ref_var, rtol=1e-7, atol=1e-10)
    theta = hyp().to_vector()
    _, grad = negative_log_likelihood(theta, X, y, blocks.active_set, chunk_size=29)

    def dense_nll(t):
        h = Hyperparameters.from_vector(t)
        return DenseDTC(X, y, blocks.active_set, h.lengthscale, h.signal_var, h.noise_var).nll()

    step = 1e-5
    central = [(dense_nll(theta + e) - dense_nll(theta - e)) / (2 * step)
               for e in step * np.eye(theta.size)]
    np.testing.assert_allclose(grad, central, rtol=1e-6, atol=1e-6)


def test_nll_and_gradient_with_every_point_active_are_the_exact_gp():
    X, y = smooth_problem(50, seed=12)
    theta = hyp().to_vector()
    nll, grad = negative_log_likelihood(theta, X, y, np.arange(50), chunk_size=16)

    def exact_nll(t):
        h = Hyperparameters.from_vector(t)
        return exact_gp(X, y, X[:1], h.lengthscale, h.signal_var, h.noise_var)[2]

    np.testing.assert_allclose(nll, exact_nll(theta), rtol=1e-11)
    step = 1e-5
    central = [(exact_nll(theta + e) - exact_nll(theta - e)) / (2 * step)
               for e in step * np.eye(theta.size)]
    np.testing.assert_allclose(grad, central, rtol=1e-6, atol=1e-6)
