"""Generalized EM: M-steps lower the NLL, schedules, consistency of the final state."""

import numpy as np
import pytest
from reference import DenseDTC, smooth_problem

from greedygp.criteria import Selector
from greedygp.dtc import negative_log_likelihood
from greedygp.em import fit_dtc, m_step
from greedygp.kernels import Hyperparameters


def start(d=3):
    return Hyperparameters.from_values(np.full(d, 2.0), 1.0, 0.3, d)


def test_m_step_lowers_nll_or_keeps_hyperparameters():
    X, y = smooth_problem(150, noise=0.05)
    active = np.arange(0, 150, 5)
    hyp0 = start()
    new, before, after, accepted = m_step(X, y, active, hyp0, max_iter=10, chunk_size=64)
    assert accepted and after < before
    np.testing.assert_allclose(
        negative_log_likelihood(new.to_vector(), X, y, active)[0], after, rtol=1e-10
    )
    # at an optimum no further step is taken unless it helps
    again, before2, after2, _ = m_step(X, y, active, new, max_iter=10, chunk_size=64)
    assert after2 <= before2


def test_m_step_never_evaluates_the_same_point_twice_in_a_row(monkeypatch):
    import greedygp.em as em

    X, y = smooth_problem(120, noise=0.05)
    active = np.arange(0, 120, 6)
    points = []

    def counted(theta, *args, **kwargs):
        points.append(np.array(theta, dtype=float))
        return negative_log_likelihood(theta, *args, **kwargs)

    monkeypatch.setattr(em, "negative_log_likelihood", counted)
    _, before, after, accepted = m_step(X, y, active, start(), max_iter=4, chunk_size=64)
    assert accepted and after < before
    np.testing.assert_array_equal(points[0], start().to_vector())
    assert all(not np.array_equal(a, b) for a, b in zip(points, points[1:], strict=False))


def test_m_step_on_a_row_subset_uses_only_those_rows():
    X, y = smooth_problem(150)
    active = np.arange(0, 150, 10)
    rows = np.union1d(active, np.arange(0, 150, 3))
    new, before, _, _ = m_step(X, y, active, start(), max_iter=0, chunk_size=64, rows=rows)
    position = np.searchsorted(rows, active)
    expect = negative_log_likelihood(start().to_vector(), X[rows], y[rows], position)[0]
    np.testing.assert_allclose(before, expect, rtol=1e-12)


@pytest.mark.parametrize("schedule", ["incremental", "restart"])
def test_fit_gives_a_consistent_final_state(schedule):
    X, y = smooth_problem(120, noise=0.05)
    result = fit_dtc(
        X,
        y,
        start(),
        n_active=30,
        selector=Selector("me"),
        batch_size=4,
        n_em_iter=3,
        schedule=schedule,
        m_step_iter=5,
    )
    state = result.state
    assert state.m == 30
    hyp = result.hyperparameters
    assert hyp is state.hyperparameters
    ref = DenseDTC(X, y, state.active_set, hyp.lengthscale, hyp.signal_var, hyp.noise_var)
    np.testing.assert_allclose(state.c, ref.c, rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(result.nll_trace[-1], ref.nll(), rtol=1e-9)
    assert result.nll_trace[-1] < result.nll_trace[0]
    assert result.n_m_step_accepted >= 1


def test_no_em_iterations_keeps_initial_hyperparameters():
    X, y = smooth_problem(80)
    hyp0 = start()
    result = fit_dtc(X, y, hyp0, n_active=20, selector=Selector("me"), n_em_iter=0)
    assert result.hyperparameters is hyp0
    assert len(result.nll_trace) == 1


def test_bad_schedule_is_rejected():
    X, y = smooth_problem(20)
    with pytest.raises(ValueError, match="unknown EM schedule"):
        fit_dtc(X, y, start(), n_active=5, selector=Selector("me"), schedule="batch")


def _recorded_m_steps(monkeypatch):
    """Record (m, active set, NLL) before and after every M-step of a fit."""
    import greedygp.em as em

    steps = []
    real = em._EMRun.m_step_phase

    def phase(self, state):
        before = (state.active_set.copy(), state.negative_log_likelihood())
        state = real(self, state)
        steps.append((before, (state.active_set.copy(), state.negative_log_likelihood())))
        return state

    monkeypatch.setattr(em._EMRun, "m_step_phase", phase)
    return steps


@pytest.mark.parametrize("batch_size", [1, 3])
def test_incremental_schedule_bookkeeping_and_monotone_m_steps(monkeypatch, batch_size):
    """M-step t runs on ceil(t m / n_em_iter) points, which grow by extension (earlier points
    stay, in order); no M-step raises the all-rows NLL; the trace is the first E-step's NLL,
    then the NLL after every M-step."""
    steps = _recorded_m_steps(monkeypatch)
    X, y = smooth_problem(150, noise=0.05, seed=4)
    result = fit_dtc(X, y, start(), n_active=25, selector=Selector("me"),
                     batch_size=batch_size, n_em_iter=4, m_step_iter=5)
    assert [before[0].size for before, _ in steps] == [7, 13, 19, 25]
    for (before, after), (next_before, _) in zip(steps, steps[1:], strict=False):
        np.testing.assert_array_equal(after[0], before[0])  # no point lost at these scales
        np.testing.assert_array_equal(next_before[0][: after[0].size], after[0])
    for before, after in steps:
        assert after[1] <= before[1]
    np.testing.assert_allclose(result.nll_trace[1:], [after[1] for _, after in steps],
                               rtol=0, atol=0)
    np.testing.assert_array_equal(result.state.active_set, steps[-1][1][0])


@pytest.mark.parametrize("criterion", ["random", "sb", "me"])
def test_a_fit_is_reproducible_from_its_generators(criterion):
    X, y = smooth_problem(160, noise=0.05, seed=6)

    def fit():
        rng = np.random.default_rng(42)
        return fit_dtc(X, y, start(), n_active=30, selector=Selector(criterion, rng=rng),
                       batch_size=4, n_em_iter=3, m_step_iter=4, m_step_max_samples=60, rng=rng)

    first, second = fit(), fit()
    np.testing.assert_array_equal(first.state.active_set, second.state.active_set)
    np.testing.assert_array_equal(first.hyperparameters.to_vector(),
                                  second.hyperparameters.to_vector())
    assert first.nll_trace == second.nll_trace
