"""Selection criteria against their brute-force definitions."""

import numpy as np
import pytest
from reference import DenseDTC, smooth_problem

from greedygp.criteria import Selector, choose_diverse_block, ig_score
from greedygp.dtc import DTCState
from greedygp.kernels import Hyperparameters

ELL = np.array([0.8, 1.2, 1.5])
SF2, SN2 = 1.3, 0.04


@pytest.fixture
def problem():
    X, y = smooth_problem(70, seed=3)
    state = DTCState(X, y, Hyperparameters.from_values(ELL, SF2, SN2, 3), capacity=30)
    state.insert(np.arange(0, 70, 7))
    ref = DenseDTC(X, y, state.active_set, ELL, SF2, SN2)
    remaining = np.flatnonzero(state.candidate_mask())
    return X, y, state, ref, remaining


def dense_ig(X, y, active, i):
    """KL(Q_new || Q) over (f_I, f_i) from the two (m+1)-dim Gaussians in natural form."""
    from reference import se_ard

    idx = np.append(active, i)
    K = se_ard(X[idx], X[idx], ELL, SF2)
    m = len(active)
    K_I, k_i = K[:m, :m], K[:m, m]
    K_In = se_ard(X[active], X, ELL, SF2)
    P = np.linalg.solve(K_I, K_In)  # projection, [m, n]
    # Q: prior over (f_I, f_i) times the projected likelihood prod_j N(y_j | P_j^T f_I, sn2)
    prec = np.linalg.inv(K)
    lin = np.zeros(m + 1)
    prec[:m, :m] += P @ P.T / SN2
    lin[:m] += P @ y / SN2
    # Q_new: point i's factor N(y_i | P_i^T f_I, sn2) replaced by N(y_i | f_i, sn2)
    e = np.zeros(m + 1)
    e[m] = 1.0
    pt = np.append(P[:, i], 0.0)
    prec_new = prec + (np.outer(e, e) - np.outer(pt, pt)) / SN2
    lin_new = lin + y[i] * (e - pt) / SN2
    cov_q, cov_n = np.linalg.inv(prec), np.linalg.inv(prec_new)
    mu_q, mu_n = cov_q @ lin, cov_n @ lin_new
    diff = mu_q - mu_n
    _, logdet_q = np.linalg.slogdet(cov_q)
    _, logdet_n = np.linalg.slogdet(cov_n)
    assert np.allclose(k_i, K[m, :m])
    return 0.5 * (np.trace(prec @ cov_n) + diff @ prec @ diff - (m + 1) + logdet_q - logdet_n)


def test_me_is_absolute_residual(problem):
    X, y, state, ref, remaining = problem
    score = Selector("me").scores(state, remaining)
    np.testing.assert_allclose(score, np.abs(y - ref.c)[remaining], rtol=1e-8, atol=1e-10)


def test_cs_and_variance_match_dense(problem):
    X, y, state, ref, remaining = problem
    c, p, s = ref.c[remaining], ref.p[remaining], ref.s[remaining]
    cs = Selector("cs").scores(state, remaining)
    np.testing.assert_allclose(cs, p * ((y[remaining] - c) / (SN2 + s)) ** 2, rtol=1e-6)
    np.testing.assert_allclose(Selector("variance").scores(state, remaining), p, rtol=1e-7)


def test_ig_matches_dense_kl(problem):
    X, y, state, ref, remaining = problem
    score = Selector("ig").scores(state, remaining)
    for pos in range(0, remaining.size, 9):
        i = remaining[pos]
        np.testing.assert_allclose(score[pos], dense_ig(X, y, state.active_set, i), rtol=1e-6)


def test_ig_is_zero_for_an_active_point():
    assert ig_score(np.array([0.7]), np.array([0.0]), np.array([0.5]), 0.1)[0] == 0.0


def test_sb_matches_refitting(problem):
    X, y, state, ref, remaining = problem
    score = Selector("sb").scores(state, remaining)
    base = ref.b_norm_sq()
    for pos in range(0, remaining.size, 6):
        i = remaining[pos]
        refit = DenseDTC(X, y, np.append(state.active_set, i), ELL, SF2, SN2)
        np.testing.assert_allclose(score[pos], 0.5 * (refit.b_norm_sq() - base), rtol=1e-6)


def test_sb_on_empty_active_set_matches_refitting():
    X, y = smooth_problem(40)
    state = DTCState(X, y, Hyperparameters.from_values(ELL, SF2, SN2, 3), capacity=5)
    cand = np.arange(40)
    score = Selector("sb").scores(state, cand)
    expect = [0.5 * DenseDTC(X, y, [i], ELL, SF2, SN2).b_norm_sq() for i in cand]
    np.testing.assert_allclose(score, expect, rtol=1e-8)


def test_selected_point_is_the_argmax(problem):
    X, y, state, ref, remaining = problem
    for name in ("me", "ig", "cs", "variance"):
        selector = Selector(name)
        chosen = selector.select(state, 1)
        assert chosen[0] == remaining[np.argmax(selector.scores(state, remaining))]


def test_random_is_without_replacement_and_seeded(problem):
    X, y, state, ref, remaining = problem
    a = Selector("random", rng=np.random.default_rng(4)).select(state, 20)
    b = Selector("random", rng=np.random.default_rng(4)).select(state, 20)
    np.testing.assert_array_equal(a, b)
    assert np.unique(a).size == 20 and np.isin(a, remaining).all()


def test_sb_scores_r_candidates_per_point(problem):
    X, y, state, ref, remaining = problem
    rng = np.random.default_rng(0)
    chosen = Selector("sb", n_candidates=5, rng=rng).select(state, 1)
    # the choice is the best of 5 random remaining points
    pool = np.random.default_rng(0).choice(remaining, size=5, replace=False)
    score = Selector("sb").scores(state, pool)
    assert chosen[0] == pool[np.argmax(score)]


def test_unknown_criterion_is_rejected():
    with pytest.raises(ValueError, match="unknown criterion 'maxerr'"):
        Selector("maxerr")


def test_diverse_block_skips_explained_candidates():
    X, y = smooth_problem(30, seed=1)
    X = 4.0 * X  # base points far apart relative to the length scales
    X = np.vstack([X, X[:5] + 1e-3])  # near-duplicates of rows 0..4
    y = np.concatenate([y, y[:5]])
    state = DTCState(X, y, Hyperparameters.from_values(ELL, SF2, SN2, 3), capacity=20)
    ranked = np.array([0, 30, 1, 31, 2, 32, 3, 4])
    block = choose_diverse_block(state, ranked, 4, min_novelty=0.5)
    assert block.tolist() == [0, 1, 2, 3]
    assert choose_diverse_block(state, ranked, 4, min_novelty=0.0).tolist() == [0, 30, 1, 31]


@pytest.mark.parametrize("grown_by", ["ig", "cs"])
def test_ig_cs_scores_after_many_insertions_match_dense(grown_by):
    """After 200 rank-one updates with a small noise, the O(1) scores read from the
    state agree with the same formulas on the dense posterior (docs/results.md,
    "IG/CS at m = 2000", checks this at m = 2000 on SARCOS)."""
    from greedygp.criteria import cs_score
    from greedygp.em import grow

    X, y = smooth_problem(400, d=4, seed=5, noise=0.03)
    ell, sf2, sn2 = np.full(4, 0.7), 1.0, 1e-3
    state = DTCState(X, y, Hyperparameters.from_values(ell, sf2, sn2, 4), capacity=200)
    grow(state, Selector(grown_by), 200, 1)
    ref = DenseDTC(X, y, state.active_set, ell, sf2, sn2)
    cand = np.flatnonzero(state.candidate_mask())
    r, p, s = y[cand] - ref.c[cand], np.maximum(ref.p[cand], 0.0), ref.s[cand]
    dense = {"ig": ig_score(r, p, (s - p) / sn2, sn2), "cs": cs_score(r, p, s, sn2)}
    for name, expect in dense.items():
        score = Selector(name).scores(state, cand)
        np.testing.assert_allclose(score, expect, rtol=0, atol=1e-8 * np.max(expect))
        assert np.argmax(score) == np.argmax(expect)


def test_block_pool_breaks_ties_by_row_index():
    """Tied scores at the pool's cut: the lower rows, best first, as np.argmax and the Dask
    fit's merge of per-shard top lists choose (argpartition alone picks any tied subset)."""
    X, y = smooth_problem(300, seed=1)
    state = DTCState(X, y, Hyperparameters.from_values(ELL, SF2, SN2, 3), capacity=30)
    # empty active set: every conditional variance is sf2, so all 300 rows tie
    block = Selector("variance", min_novelty=0.0).select(state, 5)
    np.testing.assert_array_equal(block, np.arange(5))
    pool = Selector("variance").select(state, 3)  # the diverse pick from rows 0..11
    assert pool[0] == 0 and (pool < 12).all()
    y_const = np.zeros(300)  # me: every residual 0, tied everywhere
    flat = DTCState(X, y_const, Hyperparameters.from_values(ELL, SF2, SN2, 3), capacity=30)
    np.testing.assert_array_equal(Selector("me", min_novelty=0.0).select(flat, 4), np.arange(4))


def test_a_nan_score_is_never_preferred(problem, monkeypatch):
    """np.argmax returns the first NaN, so a one-point selection inserted a NaN-scored
    row while a block (partition and sort put NaN last) never did; both rank NaN last."""
    X, y, state, ref, remaining = problem
    selector = Selector("me", min_novelty=0.0)
    real = selector.scores(state, remaining)
    best = int(np.argmax(real))
    poisoned = real.copy()
    poisoned[[0, 3]] = np.nan  # rows ranked before the best in index order
    monkeypatch.setattr(selector, "scores", lambda state, candidates: poisoned)
    assert selector.select(state, 1).tolist() == [remaining[best]]
    block = selector.select(state, 3)
    assert remaining[0] not in block and remaining[3] not in block
    assert block[0] == remaining[best]
    everything_nan = np.full(remaining.size, np.nan)
    monkeypatch.setattr(selector, "scores", lambda state, candidates: everything_nan)
    assert selector.select(state, 1).tolist() == [remaining[0]]  # no number: lowest row


def test_sb_score_never_exceeds_its_exact_bound():
    """l^2 = sn2 + v^T v - q^T q >= sn2 exactly; where the subtraction cancels, rounding
    put it below sn2 (here by half) and the floor of 1e-12 sn2 let the score double."""
    from greedygp._blocks import sb_scores

    sn2 = 1e-6
    L_M, b = np.array([[1.0]]), np.array([0.3])
    Vv = np.array([[1e4, 2e4]])  # q = Vv, q^T q = 1e8 and 4e8
    vv = np.array([1e8 - 0.5 * sn2, 4e8])  # the first rounded below q^T q
    vy = np.array([3e3 + 1e-3, 6e3 + 2e-3])
    score = sb_scores(Vv, vv, vy, L_M, b, sn2)
    bound = 0.5 * (vy - Vv[0] * b[0]) ** 2 / sn2
    assert np.all(score <= bound * (1 + 1e-12))
    np.testing.assert_allclose(score, bound, rtol=1e-12)


def _dense_scores(X, y, active, cand, ell, sf2, sn2):
    ref = DenseDTC(X, y, active, ell, sf2, sn2)
    r, p, s = y[cand] - ref.c[cand], np.maximum(ref.p[cand], 0.0), ref.s[cand]
    base = ref.b_norm_sq()
    return {
        "me": np.abs(r),
        "cs": p * (r / (sn2 + s)) ** 2,
        "variance": p,
        "ig": np.array([dense_ig(X, y, active, i) for i in cand]),
        "sb": np.array(
            [0.5 * (DenseDTC(X, y, np.append(active, i), ell, sf2, sn2).b_norm_sq() - base)
             for i in cand]
        ),
    }


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("m", [1, 8, 37])
def test_every_score_matches_the_dense_formula(m, dtype):
    """Every criterion, every candidate, at m = 1, small m and m = n - 3, in both dtypes;
    tolerance 10 sqrt(eps) of the largest score (audit: float64 <= 4e-9 against a long-double
    reference, float32 <= 2e-4)."""
    X, y = smooth_problem(40, seed=3)
    state = DTCState(X, y, Hyperparameters.from_values(ELL, SF2, SN2, 3), capacity=40, dtype=dtype)
    state.insert(np.random.default_rng(m).permutation(40)[:m])
    assert state.m == m
    cand = np.flatnonzero(state.candidate_mask())
    dense = _dense_scores(X, y, state.active_set, cand, ELL, SF2, SN2)
    tol = 10.0 * np.sqrt(np.finfo(np.dtype(dtype)).eps)
    for name, expect in dense.items():
        score = Selector(name).scores(state, cand)
        np.testing.assert_allclose(score, expect, rtol=0, atol=tol * np.max(np.abs(expect)),
                                   err_msg=name)


@pytest.mark.parametrize("criterion", ["me", "ig", "cs", "sb", "variance", "random"])
@pytest.mark.parametrize("count", [1, 4])
def test_duplicates_of_active_points_are_never_selected(criterion, count):
    X, y = smooth_problem(50, seed=2)
    X = np.vstack([X, X[:10]])
    y = np.concatenate([y, y[:10] + 0.5])  # large residuals: ME would want them
    state = DTCState(X, y, Hyperparameters.from_values(ELL, SF2, SN2, 3), capacity=40)
    state.insert(np.arange(10))
    assert not state.candidate_mask()[50:].any()
    assert np.all(ig_score(y[50:] - state.c[50:], np.maximum(state.p[50:], 0.0),
                           state.u2[50:], SN2) < 1e-6)
    selector = Selector(criterion, rng=np.random.default_rng(0))
    for _ in range(5):
        block = selector.select(state, count)
        assert block.size and np.all(block < 50)
        state.insert(block)
