"""M-steps on a row subset (``m_step_max_samples``) never raise the NLL on all rows.

The subset is the active points plus random others; once ``m`` nears the subset size
it is mostly the criterion's own points, and a step that helps there can hurt on all
rows (docs/results.md, "IG/CS at m = 2000"). Such a step must be undone.
"""

import numpy as np
from reference import smooth_problem

from greedygp import em
from greedygp.criteria import Selector
from greedygp.dtc import negative_log_likelihood
from greedygp.kernels import Hyperparameters


def start(d: int = 3) -> Hyperparameters:
    return Hyperparameters.from_values(np.full(d, 1.5), 1.0, 0.05, d)


def test_a_subset_step_that_raises_the_all_rows_nll_is_undone(monkeypatch):
    X, y = smooth_problem(200, noise=0.05)
    hyp0 = start()
    bad = Hyperparameters.from_values(np.full(3, 0.05), 1.0, 1e-5, 3)  # far worse on all rows

    def subset_says_better(X, y, active, hyperparameters, **kwargs):
        assert kwargs["rows"] is not None  # the subset path is the one under test
        return bad, 0.0, -1.0, True

    monkeypatch.setattr(em, "m_step", subset_says_better)
    result = em.fit_dtc(X, y, hyp0, n_active=40, selector=Selector("ig"), n_em_iter=4,
                        m_step_max_samples=60, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(result.hyperparameters.to_vector(), hyp0.to_vector())
    assert result.n_m_step_accepted == 0
    assert result.state.hyperparameters.noise_var == hyp0.noise_var


def test_subset_m_steps_never_raise_the_all_rows_nll(monkeypatch):
    X, y = smooth_problem(240, noise=0.05, seed=2)
    real_m_step = em.m_step
    before: list[float] = []

    def recording_m_step(X, y, active, hyperparameters, **kwargs):
        before.append(negative_log_likelihood(hyperparameters.to_vector(), X, y, active)[0])
        return real_m_step(X, y, active, hyperparameters, **kwargs)

    after: list[float] = []

    def callback(progress: em.Progress) -> None:
        if progress.stage == "m_step":
            after.append(progress.nll)

    monkeypatch.setattr(em, "m_step", recording_m_step)
    for criterion in ("ig", "cs", "me"):
        before.clear()
        after.clear()
        em.fit_dtc(X, y, start(), n_active=60, selector=Selector(criterion), n_em_iter=6,
                   m_step_max_samples=70, rng=np.random.default_rng(1), callback=callback)
        assert len(before) == len(after) == 6
        np.testing.assert_array_less(np.array(after), np.array(before) + 1e-8 * np.abs(before))


def test_the_undone_step_restores_the_active_set_it_started_from(monkeypatch):
    # the rejected hyperparameters' rebuild drops points that they make duplicates; the
    # revert rebuilt the shrunk set under the old hyperparameters, so those points stayed
    # lost (m 70 -> 62 in an audit case); it must rebuild the set from before the step
    X, y = smooth_problem(200, noise=0.05)
    hyp0 = start()
    flat = Hyperparameters.from_values(np.full(3, 1e4), 1.0, 1e-5, 3)  # all points alike

    def subset_says_better(X, y, active, hyperparameters, **kwargs):
        return flat, 0.0, -1.0, True

    steps = []
    real_phase = em._EMRun.m_step_phase

    def recorded_phase(self, state):
        before = state.active_set.copy()
        state = real_phase(self, state)
        steps.append((before, state.active_set.copy()))
        return state

    monkeypatch.setattr(em, "m_step", subset_says_better)
    monkeypatch.setattr(em._EMRun, "m_step_phase", recorded_phase)
    result = em.fit_dtc(X, y, hyp0, n_active=40, selector=Selector("me"), n_em_iter=3,
                        m_step_max_samples=60, rng=np.random.default_rng(0))
    assert result.n_m_step_accepted == 0 and len(steps) == 3
    for before, after in steps:
        np.testing.assert_array_equal(after, before)


def test_subset_rows_are_the_active_points_plus_fresh_others(monkeypatch):
    """Each subset M-step sees every active point plus max_samples - m distinct others (the
    active points alone once m >= max_samples), drawn afresh per M-step."""
    X, y = smooth_problem(200, noise=0.05)
    seen: list[tuple[np.ndarray, np.ndarray]] = []
    real_m_step = em.m_step

    def recording(X, y, active, hyperparameters, **kwargs):
        seen.append((active.copy(), kwargs["rows"].copy()))
        return real_m_step(X, y, active, hyperparameters, **kwargs)

    monkeypatch.setattr(em, "m_step", recording)
    em.fit_dtc(X, y, start(), n_active=60, selector=Selector("me"), n_em_iter=4,
               m_step_iter=3, m_step_max_samples=45, rng=np.random.default_rng(3))
    assert [a.size for a, _ in seen] == [15, 30, 45, 60]
    for active, rows in seen:
        assert np.unique(rows).size == rows.size and np.all(np.diff(rows) > 0)
        assert np.isin(active, rows).all()
        assert rows.size == max(45, active.size)
    assert not np.array_equal(seen[0][1], seen[1][1])
