"""L-BFGS-B driven through ``setulb`` with saved states: SciPy's run, bit for bit, resumable.

The reference is ``scipy.optimize.minimize(method="L-BFGS-B")`` itself, through
:func:`minimize_lbfgsb` without a state store: the driven run must evaluate the
same points and end with the same result, and a run interrupted after any
evaluation and resumed from its last saved state must end as the uninterrupted one.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from greedygp import _optimize
from greedygp._optimize import (
    Evaluation,
    MemoryEvaluationLog,
    MemoryStateStore,
    OptimizerState,
    argument_digest,
    lbfgsb_driver_matches_scipy,
    logged_evaluation,
    minimize_lbfgsb,
)

RESULT_FIELDS = ("x", "fun", "jac", "nit", "nfev", "njev", "status", "message", "success",
                 "n_failed", "start_value")


class Interrupted(Exception):
    """Stands in for the kill of a session."""


def make_problem(p=12, seed=0, fail_below=None):
    """A convex-plus-wiggle objective; with ``fail_below``, ``x_0 < fail_below`` fails
    (the unconstrained minimum has ``x_0 = -0.0497``)."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((p, p))
    A = A @ A.T / p + 0.1 * np.eye(p)
    b = 2.0 * rng.standard_normal(p)

    def objective(x):
        if fail_below is not None and x[0] < fail_below:
            raise np.linalg.LinAlgError("a degenerate trial point")
        value = 0.5 * x @ A @ x - b @ x + np.sum(np.log(np.cosh(2.0 * x)))
        return float(value), A @ x - b + 2.0 * np.tanh(2.0 * x)

    return objective


def recording(objective, points, stop_after=None):
    def fun(x):
        if stop_after is not None and len(points) >= stop_after:
            raise Interrupted(f"after {stop_after} evaluations")
        points.append(x.copy())
        return objective(x)

    return fun


def assert_same_result(a, b):
    for name in RESULT_FIELDS:
        va, vb = a[name], b[name]
        assert type(va) is type(vb) or np.isscalar(va), name
        assert np.array_equal(va, vb), (name, va, vb)
    sa, ya = a.hess_inv.sk, a.hess_inv.yk
    assert np.array_equal(sa, b.hess_inv.sk) and np.array_equal(ya, b.hess_inv.yk)


CASES = {
    "bounded": dict(bounds=[(-0.5, 0.5)] * 4 + [(None, None)] * 6 + [(0.0, None), (None, 0.0)],
                    max_iter=200),
    "start outside the bounds": dict(bounds=[(0.2, 0.6)] * 12, max_iter=200, shift=1.0),
    "iteration cap": dict(bounds=[(None, None)] * 12, max_iter=4),
    "evaluation cap": dict(bounds=[(-2.0, 2.0)] * 12, max_iter=200, max_fun=6),
    "failed evaluations": dict(bounds=[(-3.0, 3.0)] * 12, max_iter=200, fail_below=-0.03),
}


def run(case, store=None, stop_after=None, points=None, callback=None):
    spec = dict(CASES[case])
    objective = make_problem(fail_below=spec.pop("fail_below", None))
    theta0 = np.full(12, 0.1) + spec.pop("shift", 0.0)
    points = [] if points is None else points
    return minimize_lbfgsb(
        recording(objective, points, stop_after), theta0, state_store=store, callback=callback,
        **spec,
    )


def test_the_driver_matches_scipy_on_this_scipy():
    assert lbfgsb_driver_matches_scipy()


@pytest.mark.parametrize("case", sorted(CASES))
def test_driven_run_is_scipys_run(case):
    """Same points evaluated in the same order, same result, same inverse-Hessian pairs."""
    points_scipy, points_driven = [], []
    theirs, accepted_theirs = run(case, points=points_scipy)
    store = MemoryStateStore()
    ours, accepted_ours = run(case, store=store, points=points_driven)
    assert len(points_scipy) == len(points_driven) > 1
    for a, b in zip(points_scipy, points_driven, strict=True):
        assert np.array_equal(a, b)
    assert_same_result(theirs, ours)
    assert accepted_theirs == accepted_ours
    assert ours.restored_iteration == 0
    if case == "failed evaluations":
        assert ours.n_failed > 0
    if case in ("iteration cap", "evaluation cap"):
        assert ours.status == 1


def test_a_state_is_saved_at_every_iteration_that_goes_on():
    store = MemoryStateStore()
    result, _ = run("bounded", store=store)
    assert result.status == 0 and store.saves == result.nit >= 5
    assert store.state.meta["n_iterations"] == result.nit
    # an iteration at the cap ends the run: no state after it
    store = MemoryStateStore()
    result, _ = run("iteration cap", store=store)
    assert result.status == 1 and store.saves == result.nit - 1 == 3


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_run_interrupted_anywhere_resumes_bitwise(case):
    whole_points = []
    whole, accepted = run(case, points=whole_points)
    # evaluations: nfev, and one more at theta0 when the start lies outside the bounds
    total = len(whole_points)
    assert total == whole.nfev + (case in ("bounded", "start outside the bounds"))
    # every evaluation where the run is short, about 20 spread over it where it is long
    for stop_after in sorted(set(np.linspace(1, total - 1, min(total - 1, 20)).astype(int))):
        store = MemoryStateStore()
        with pytest.raises(Interrupted):
            run(case, store=store, stop_after=stop_after)
        # another run in between: nothing of L-BFGS-B may live outside the state
        run("bounded" if case != "bounded" else "iteration cap")
        saved = None if store.state is None else store.state.meta["n_evaluations"]
        points = []
        resumed, resumed_accepted = run(case, store=store, points=points)
        assert_same_result(whole, resumed)
        assert resumed_accepted == accepted
        assert store.loads == (saved is not None)
        if saved is not None:
            assert resumed.restored_iteration > 0
            # only the evaluations after the state are made again
            assert len(points) == total - saved
        else:  # interrupted before the first iteration ended: started afresh
            assert resumed.restored_iteration == 0 and len(points) == total


def test_a_state_of_another_run_is_not_used():
    store = MemoryStateStore()
    with pytest.raises(Interrupted):
        run("bounded", store=store, stop_after=8)
    points = []
    other, _ = run("iteration cap", store=store, points=points)  # other bounds and caps
    assert other.restored_iteration == 0 and store.loads == 0
    reference, _ = run("iteration cap")
    assert_same_result(reference, other)


def test_a_state_that_does_not_fit_is_refused():
    store = MemoryStateStore()
    with pytest.raises(Interrupted):
        run("bounded", store=store, stop_after=8)
    store.state.arrays["wa"] = store.state.arrays["wa"][:-1]
    with pytest.raises(ValueError, match="'wa' does not fit this run"):
        run("bounded", store=store)


def test_states_are_json_serialisable_apart_from_the_arrays():
    import json

    store = MemoryStateStore()
    run("failed evaluations", store=store)
    state = store.state
    assert isinstance(state, OptimizerState)
    json.dumps(state.meta)
    assert all(isinstance(v, np.ndarray) for v in state.arrays.values())


def test_callback_stop_iteration_ends_the_run_as_scipy_does():
    def stop_at_third(x, count=[0]):  # noqa: B006 (a counter)
        count[0] += 1
        if count[0] == 3:
            raise StopIteration

    theirs, _ = run("bounded", callback=stop_at_third)
    stop_at_third.__defaults__[0][0] = 0
    ours, _ = run("bounded", store=MemoryStateStore(), callback=stop_at_third)
    assert theirs.status == 99 and theirs.nit == 3
    assert_same_result(theirs, ours)


def test_with_a_driver_that_does_not_match_scipy_runs_fall_back(monkeypatch):
    lbfgsb_driver_matches_scipy.cache_clear()
    real = _optimize._lbfgsb_defaults
    monkeypatch.setattr(_optimize, "_lbfgsb_defaults", lambda: {**real(), "maxcor": 4})
    try:
        with pytest.warns(RuntimeWarning, match="does not match SciPy"):
            assert not lbfgsb_driver_matches_scipy()
        store = MemoryStateStore()
        result, _ = run("bounded", store=store)
        assert store.saves == 0  # SciPy's minimize ran, without states
        reference, _ = run("bounded")
        assert_same_result(reference, result)
    finally:
        monkeypatch.undo()
        lbfgsb_driver_matches_scipy.cache_clear()
    assert lbfgsb_driver_matches_scipy()


# --- the state together with an evaluation log -------------------------------------------


def logged_run(log, store, stop_after=None, counter=None):
    objective = make_problem(fail_below=-0.03)
    theta0 = np.full(12, 0.1)

    def fun(x):
        def compute():
            if counter is not None:
                counter.append(1)
                if stop_after is not None and len(counter) > stop_after:
                    raise Interrupted
            value, grad = objective(x)
            return Evaluation(value, grad)

        done = logged_evaluation(log, argument_digest(x), compute)
        return done.value, done.gradient

    return minimize_lbfgsb(fun, theta0, max_iter=200, bounds=[(-3.0, 3.0)] * 12,
                           state_store=store)


def test_resume_from_a_state_with_a_compacted_log():
    whole, _ = logged_run(None, None)
    log = MemoryEvaluationLog()
    store = MemoryStateStore(log)
    with pytest.raises(Interrupted):
        logged_run(log, store, stop_after=9, counter=[])
    position = store.state.meta["log_position"]
    assert 0 < position <= 9 == len(log.records)
    log.compact(position)
    assert log.base == position and len(log.records) == 9 - position
    log.rewind()
    computed = []
    resumed, _ = logged_run(log, store, counter=computed)
    assert_same_result(whole, resumed)
    # the records after the state were replayed, the rest computed; none before it
    assert log.skipped == position and log.replayed == 9 - position
    assert len(computed) == whole.nfev - 9


def test_a_log_read_from_its_start_past_a_compaction_restarts():
    """Without the state, positions before ``base`` cannot be answered: all is dropped."""
    log = MemoryEvaluationLog()
    store = MemoryStateStore(log)
    with pytest.raises(Interrupted):
        logged_run(log, store, stop_after=9, counter=[])
    log.compact(store.state.meta["log_position"])
    log.rewind()
    computed = []
    whole, _ = logged_run(None, None)
    again, _ = logged_run(log, None, counter=computed)  # no store: from the start
    assert_same_result(whole, again)
    assert len(computed) == whole.nfev and log.base == 0 and log.dropped > 0


def test_seek_outside_the_records_starts_the_log_there():
    log = MemoryEvaluationLog()
    for i in range(3):
        log.append(bytes([i]) * 32, Evaluation(float(i), np.zeros(1)))
    log.rewind()
    log.seek(2)
    assert log.cursor == 2 and log.next(bytes([2]) * 32).value == 2.0
    log.seek(7)  # beyond the end: nothing there belongs to position 7
    assert (log.base, log.cursor, log.records, log.skipped) == (7, 7, [], 6)
    log.append(b"x" * 32, Evaluation(math.inf, np.zeros(1)))
    assert log.base + len(log.records) == 8


def test_a_store_never_changes_a_run_without_an_interruption_warning_free():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        a, _ = run("failed evaluations", store=MemoryStateStore(interval=1e9))
    b, _ = run("failed evaluations")
    assert_same_result(a, b)


# --- a state with the right shapes but damaged contents -----------------------------------


def interrupted_state(stop_after=4):
    store = MemoryStateStore()
    with pytest.raises(Interrupted):
        run("bounded", store=store, stop_after=stop_after)
    assert store.state is not None
    return store


DAMAGES = {
    "nan in wa": lambda a: a["wa"].__setitem__(slice(None), np.nan),
    "nan in x": lambda a: a["x"].__setitem__(0, np.nan),
    "inf in last_g": lambda a: a["last_g"].__setitem__(3, np.inf),
    "task START": lambda a: a["task"].__setitem__(slice(None), 0),
    "lsave": lambda a: a["lsave"].__setitem__(0, 7),
    "isave's layout": lambda a: a["isave"].__setitem__(slice(0, 16), 10**8),
    "isave's head": lambda a: a["isave"].__setitem__(26, 10),
    "isave's nfree": lambda a: a["isave"].__setitem__(37, 13),
    "iwa's index": lambda a: a["iwa"].__setitem__(slice(None), 10**8),
    "iwa's bound status": lambda a: a["iwa"].__setitem__(12, 9),
}
# what setulb made of them: a segfault (an offset or index outside its arrays), or
# another result, reported as converged
SEGFAULTS = ("isave's layout", "iwa's index")


@pytest.mark.parametrize("damage", sorted(set(DAMAGES) - set(SEGFAULTS)))
def test_a_state_with_damaged_contents_is_refused(damage):
    store = interrupted_state()
    DAMAGES[damage](store.state.arrays)
    with pytest.raises(ValueError, match="it is damaged"):
        run("bounded", store=store)
    assert store.loads == 0


REFUSED_IN_A_CHILD = """
import sys
sys.path.insert(0, sys.argv[1])
from test_optimizer_state import DAMAGES, SEGFAULTS, interrupted_state, run
for damage in SEGFAULTS:
    store = interrupted_state()
    DAMAGES[damage](store.state.arrays)
    try:
        run("bounded", store=store)
    except ValueError as exc:
        assert "it is damaged" in str(exc), exc
        print("refused", damage, flush=True)
"""


def test_a_state_whose_offsets_or_indices_are_damaged_is_refused_not_a_segfault():
    """Before setulb reads them: it takes its arrays' offsets from isave and indexes
    them with iwa, so these crashed the process (in a child here, so as to see it)."""
    import subprocess
    import sys
    from pathlib import Path

    done = subprocess.run(
        [sys.executable, "-c", REFUSED_IN_A_CHILD, str(Path(__file__).parent)],
        capture_output=True, text=True, timeout=120,
    )
    assert done.returncode == 0, (done.returncode, done.stderr[-2000:])
    assert done.stdout.splitlines() == [f"refused {damage}" for damage in SEGFAULTS]


def test_a_refused_state_leaves_its_log_as_it_was():
    """The check comes before the seek: a state past the log's records (its tail lost)
    would otherwise have the log drop every record before the state is refused."""
    log = MemoryEvaluationLog()
    store = MemoryStateStore(log)
    with pytest.raises(Interrupted):
        logged_run(log, store, stop_after=9, counter=[])
    position = store.state.meta["log_position"]
    del log.records[position - 1:]  # the tail, lost
    kept = list(log.records)
    store.state.arrays["wa"][0] = np.nan
    log.rewind()
    with pytest.raises(ValueError, match="it is damaged"):
        logged_run(log, store)
    assert log.records == kept and log.base == 0 and log.dropped == 0


def test_a_nan_bound_is_no_bound_as_in_scipy():
    """minimize reads a NaN bound as None (new_bounds_to_old): the driven run too."""
    objective = make_problem()
    bounds = [(np.nan, 0.5), (-0.5, np.nan)] + [(None, None)] * 10
    points = [[], []]
    theirs, _ = minimize_lbfgsb(recording(objective, points[0]), np.full(12, 0.1),
                                max_iter=200, bounds=bounds)
    ours, _ = minimize_lbfgsb(recording(objective, points[1]), np.full(12, 0.1),
                              max_iter=200, bounds=bounds, state_store=MemoryStateStore())
    assert len(points[0]) == len(points[1])
    assert all(np.array_equal(a, b) for a, b in zip(*points, strict=True))
    assert_same_result(theirs, ours)
